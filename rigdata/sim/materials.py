"""Glossy surfaces for ``rigdata simulate --realism specular`` (issue 26).

The clean simulator's surfaces are Lambertian: a point has the same colour from every view, as
multi-view stereo assumes. Real scenes have glossy paint, plastic, glass and metal, whose
highlights move with the viewpoint; the views then disagree on the colour of the same point,
and a matcher can lock on to the highlight (it lies at another depth, a virtual image).

:func:`draw` makes some of the scene's boxes and spheres, and sometimes the ground, glossy: a
Phong lobe (Phong, "Illumination for computer generated pictures", CACM 1975; the lobe is
evaluated in :meth:`rigdata.sim.scene.Scene.trace`) of weight 0.3-1.0 and exponent 5-100,
from broad satin to sharp highlights: every sphere, and 40 % of the boxes and the ground.
:func:`glossy_scene` applies it. The truth depth is the surface's: a highlight changes colour,
not geometry. ``truth/masks/specular_<view>.png`` marks the pixels whose highlight exceeds
:data:`MASK_RADIANCE`.

``--realism mirror`` (:func:`draw_mirror`, :func:`mirror_scene`) gives one box or sphere of the
scene (the nearer ones preferred) a mirror-like finish of reflectance 0.6-0.95: it shows the
reflected scene, a virtual image at another depth than its surface, so the views disagree on
its depth. The truth depth is the mirror's surface; ``truth/masks/mirror_<view>.png`` marks
the pixels where it is the visible surface.

``--realism transparent`` (:func:`draw_transparent`, :func:`transparent_scene`) makes another
of the nearer boxes or spheres thin glass of transparency 0.5-0.9: it shows what is behind it
through a faint image of its own texture, so the views agree on the depth behind it, not on its
surface. The truth depth is the glass surface; ``truth/masks/transparent_<view>.png`` marks the
pixels where it is the visible surface. Not modelled: refraction.

Layer: ``sim``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rigdata.sim.scene import Scene, pick_near_object, with_object

__all__ = [
    "MASK_RADIANCE",
    "draw",
    "draw_mirror",
    "draw_transparent",
    "glossy_scene",
    "mirror_scene",
    "transparent_scene",
]

#: a highlight above this (linear radiance, about 8 grey levels at mid grey) counts as specular
MASK_RADIANCE = 0.03
#: the share of the boxes (and the chance of the ground) made glossy; spheres always are
GLOSSY_SHARE = 0.4


def draw(rng: np.random.Generator, scene: Scene) -> dict[str, tuple[float, float]]:
    """object name -> (specular weight, shininess) for the glossy objects of ``scene``."""
    out: dict[str, tuple[float, float]] = {}
    for o in scene.objects:
        # every sphere (its curvature shows a highlight from any viewpoint) and a share of the
        # boxes and the ground (whose flat faces show one only near the mirror direction)
        p = 1.0 if o.name.startswith("sphere") else GLOSSY_SHARE
        if not o.name.startswith(("box", "sphere", "near_box", "ground")):
            p = 0.0
        u = rng.uniform()  # one draw per object, whatever it is: the others' stay the same
        ks, n = float(rng.uniform(0.3, 1.0)), float(np.exp(rng.uniform(np.log(5), np.log(100))))
        if u < p:
            out[o.name] = (ks, n)
    return out


def glossy_scene(scene: Scene, gloss: dict[str, tuple[float, float]]) -> Scene:
    """``scene`` with the objects named in ``gloss`` given their specular lobe."""
    objs = [
        replace(o, specular=gloss[o.name][0], shininess=gloss[o.name][1]) if o.name in gloss else o
        for o in scene.objects
    ]
    return replace(scene, objects=objs)  # a new Scene: its ray caster is built anew


#: a mirror's reflectance (the share of the radiance reflected)
MIRROR_REFLECTANCE = (0.6, 0.95)


def draw_mirror(rng: np.random.Generator, scene: Scene) -> tuple[str, float]:
    """(object name, reflectance): one box or sphere of ``scene`` made mirror-like, the ones
    nearer than 8 m preferred (where a rig resolves depth best, and where a mirror would most
    mislead it)."""
    obj = pick_near_object(rng, scene, "to make a mirror of")
    return obj.name, float(rng.uniform(*MIRROR_REFLECTANCE))


def mirror_scene(scene: Scene, name: str, reflectance: float) -> Scene:
    """``scene`` with the object ``name`` given a mirror-like finish of ``reflectance``."""
    return with_object(scene, name, mirror=reflectance)


#: a glass object's transparency (the share of the radiance from behind it)
TRANSPARENCY = (0.5, 0.9)


def draw_transparent(
    rng: np.random.Generator, scene: Scene, exclude: tuple[str, ...] = ()
) -> tuple[str, float]:
    """(object name, transparency): one box or sphere of ``scene`` (not one in ``exclude``, e.g.
    the mirror) made thin glass, the ones nearer than 8 m preferred."""
    obj = pick_near_object(rng, scene, "to make glass of", exclude)
    return obj.name, float(rng.uniform(*TRANSPARENCY))


def transparent_scene(scene: Scene, name: str, transparency: float) -> Scene:
    """``scene`` with the object ``name`` made thin glass of ``transparency``."""
    return with_object(scene, name, transparency=transparency)
