"""A moving object and unsynchronised shutters for ``rigdata simulate --realism motion``
(issue 26).

A rig of phones is triggered over a radio link: the exposures of its five phones start a few
milliseconds apart, and whatever moves in the scene during that time is in a different place
in each phone's images. Multi-view stereo assumes a static scene; where it is not, the views
disagree, and the ground truth must say "unknown" there rather than a depth that no view saw.

What this module does:

- :func:`draw`: one of the scene's boxes or spheres (the nearer ones preferred: a person, a car
  passing) moves at a constant velocity of 0.2-2 m/s in a random direction (mostly sideways,
  as things move past a rig); every phone gets a trigger offset, uniform in
  ``[-max_offset_ms, max_offset_ms]`` (3 ms by default, ``trigger_ms``), the two cameras of a
  phone shooting together;
- :func:`scene_at`: the scene at a time ``t`` (seconds after the rig's reference instant): the
  moving object translated by ``velocity * t``, everything else where it was;
- :func:`moving_mask`: the pixels of a view the motion touched: where the moving object is
  visible at the view's own time or at the reference instant (what it covers and what it
  uncovers).

- :func:`draw_exposures` and :func:`subframe_times` (``--realism blur``): each phone's
  exposure time, uniform in :data:`EXPOSURE_MS` (2-16 ms: daylight to indoor light), and the
  :data:`BLUR_SAMPLES` instants within it at which a blurred view is rendered; the image (and
  its dual-pixel halves) is their mean, as a sensor integrates light over the exposure
  (motion blur by temporal supersampling, Cook, Porter & Carpenter 1984).

The truth stays exact: every view is rendered, and its truth depth ray cast, in the scene at
its own phone's time (with blur: the middle of its exposure; ``truth/masks/blurred_<view>.png``
marks where the moving object is at any instant of it). The rig's calibration does not
change. Rolling-shutter readout and handheld shake are :mod:`rigdata.sim.shutter`'s; not
modelled: several moving objects, a moving object changing place from row to row.

Layer: ``sim``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from rigdata.geometry.camera import Camera, Pose
from rigdata.sim.render import object_names_at_pixels
from rigdata.sim.scene import Scene, pick_near_object

__all__ = [
    "BLUR_SAMPLES",
    "EXPOSURE_MS",
    "MotionPlan",
    "draw",
    "draw_exposures",
    "moving_mask",
    "scene_at",
    "subframe_times",
]

#: the moving object's speed, m/s (a walking person to a slow cyclist)
SPEED_MPS = (0.2, 2.0)
#: a phone's exposure time with --realism blur, ms (daylight to indoor light)
EXPOSURE_MS = (2.0, 16.0)
#: instants a blurred view is rendered at within its exposure (odd: the middle one is the truth's)
BLUR_SAMPLES = 5


@dataclass(frozen=True)
class MotionPlan:
    """What moves and when each phone shoots.

    ``object_name``: the moving :class:`~rigdata.sim.scene.SceneObject`; ``velocity_mps`` (3,)
    world frame, m/s; ``trigger_offset_s``: phone -> the start of its exposure, seconds after
    the rig's reference instant (the scene's own pose of the object)."""

    object_name: str
    velocity_mps: tuple[float, float, float]
    trigger_offset_s: dict[str, float]

    def displacement_m(self, phone: str) -> np.ndarray:
        """(3,) the object's displacement in ``phone``'s images, m."""
        return np.asarray(self.velocity_mps) * self.trigger_offset_s[phone]

    def to_json(self) -> dict:
        return {
            "object": self.object_name,
            "velocity_mps": [float(v) for v in self.velocity_mps],
            "speed_mps": float(np.linalg.norm(self.velocity_mps)),
            "trigger_offset_ms": {p: 1000 * t for p, t in self.trigger_offset_s.items()},
        }


def draw(
    rng: np.random.Generator, scene: Scene, phones: list[str], max_offset_ms: float = 3.0
) -> MotionPlan:
    """A moving object of ``scene`` and the phones' trigger offsets (module docstring)."""
    obj = pick_near_object(rng, scene, "to move")
    a = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(a), rng.uniform(-0.3, 0.3), np.sin(a) * 0.5])
    d /= np.linalg.norm(d)
    v = d * rng.uniform(*SPEED_MPS)
    offsets = {p: float(rng.uniform(-max_offset_ms, max_offset_ms)) / 1000 for p in phones}
    return MotionPlan(obj.name, (float(v[0]), float(v[1]), float(v[2])), offsets)


def scene_at(scene: Scene, plan: MotionPlan, t: float) -> Scene:
    """``scene`` at time ``t`` (s): the moving object translated by ``velocity * t``."""
    shift = np.asarray(plan.velocity_mps) * float(t)
    objs = [
        replace(o, vertices=o.vertices + shift) if o.name == plan.object_name else o
        for o in scene.objects
    ]
    return replace(scene, objects=objs)  # a new Scene: its ray caster is built anew


def moving_mask(
    scene_t: Scene, scene_0: Scene, plan: MotionPlan, cam: Camera, pose: Pose
) -> np.ndarray:
    """(H, W) bool: the pixels (at their centres) where the moving object is the visible
    surface at the view's own time (``scene_t``) or at the reference instant (``scene_0``)."""
    hit_t = object_names_at_pixels(scene_t, cam, pose) == plan.object_name
    hit_0 = object_names_at_pixels(scene_0, cam, pose) == plan.object_name
    return hit_t | hit_0


def draw_exposures(rng: np.random.Generator, phones: list[str]) -> dict[str, float]:
    """Each phone's exposure time, seconds, uniform in :data:`EXPOSURE_MS` (both cameras of a
    phone expose together)."""
    return {p: float(rng.uniform(*EXPOSURE_MS)) / 1000 for p in phones}


def subframe_times(start_s: float, exposure_s: float, n: int = BLUR_SAMPLES) -> list[float]:
    """The ``n`` instants (s) at the centres of ``n`` equal slices of the exposure
    ``[start_s, start_s + exposure_s]``; with ``n`` odd the middle one is its midpoint."""
    return [start_s + exposure_s * (k + 0.5) / n for k in range(n)]
