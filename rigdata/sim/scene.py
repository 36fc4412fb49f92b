"""Textured triangle scenes, ray cast with open3d's ``RaycastingScene``.

A :class:`Scene` is a list of :class:`SceneObject` (triangle meshes with
per-vertex texture coordinates and one texture tile each) plus a texture
atlas and a directional light. :meth:`Scene.trace` returns, for world-space
rays, the hit distance and the shaded linear RGB radiance. World units are
metres; the world frame is the OpenCV-style frame of the rig (y down).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import numpy as np
import open3d as o3d
import open3d.core as o3c

from rigdata.sim.textures import TextureKind, make_atlas, sample_atlas

__all__ = [
    "SceneObject",
    "Scene",
    "grid_surface",
    "box",
    "cylinder",
    "sphere",
    "quad",
    "pick_near_object",
    "random_scene",
    "with_object",
]


@dataclass
class SceneObject:
    """A textured triangle mesh. vertices (V, 3) m; triangles (F, 3); uv (V, 2) tile units."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    tile: int
    kind: str = "surface"
    # a Phong specular lobe (Phong 1975) on top of the diffuse shading: ``specular`` its
    # weight (linear radiance of a white highlight), ``shininess`` its exponent; 0 = Lambertian
    specular: float = 0.0
    shininess: float = 0.0
    # a mirror-like finish (polished metal, a window at night): the share of the radiance
    # reflected about the normal, the rest the surface's own shading; 0 = none
    mirror: float = 0.0
    # thin glass (a window pane, a glass case): the share of the radiance that comes straight
    # through the surface from behind it (no refraction), the rest the surface's own; 0 = opaque
    transparency: float = 0.0


def grid_surface(
    fn, nu: int, nv: int, uv_scale: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate a parametric surface ``fn(u, v) -> (..., 3)`` over u, v in [0, 1].

    Returns vertices ((nu+1)(nv+1), 3), triangles (2 nu nv, 3), uv (in tile units).
    """
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1))
    P = fn(u, v).reshape(-1, 3)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nv + 1, nu + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate(
        [np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)]
    )
    uv = np.stack([u.ravel() * uv_scale[0], v.ravel() * uv_scale[1]], axis=-1)
    return P, tris, uv


def quad(origin, e_u, e_v, texel_m: float, tile: int, name: str) -> SceneObject:
    """Planar rectangle ``origin + s e_u + t e_v`` (s, t in [0, 1]); one tile per ``texel_m`` metres."""
    origin, e_u, e_v = (np.asarray(x, float) for x in (origin, e_u, e_v))
    P, T, uv = grid_surface(
        lambda s, t: origin + s[..., None] * e_u + t[..., None] * e_v,
        1,
        1,
        (np.linalg.norm(e_u) / texel_m, np.linalg.norm(e_v) / texel_m),
    )
    return SceneObject(name, P, T, uv, tile, "plane")


def box(center, size, yaw: float, texel_m: float, tile: int, name: str) -> SceneObject:
    """Axis-aligned (then yawed about world y) box; size (3,) m."""
    c = np.asarray(center, float)
    sx, sy, sz = (np.asarray(size, float) / 2).tolist()
    cy, sn = np.cos(yaw), np.sin(yaw)
    Ry = np.array([[cy, 0, sn], [0, 1, 0], [-sn, 0, cy]])
    faces = [  # (origin, e_u, e_v) in box coordinates, outward-consistent enough for shading
        ((-sx, -sy, -sz), (2 * sx, 0, 0), (0, 2 * sy, 0)),
        ((sx, -sy, sz), (-2 * sx, 0, 0), (0, 2 * sy, 0)),
        ((-sx, -sy, sz), (0, 0, -2 * sz), (0, 2 * sy, 0)),
        ((sx, -sy, -sz), (0, 0, 2 * sz), (0, 2 * sy, 0)),
        ((-sx, -sy, sz), (2 * sx, 0, 0), (0, 0, -2 * sz)),
        ((-sx, sy, -sz), (2 * sx, 0, 0), (0, 0, 2 * sz)),
    ]
    Vs, Ts, UVs = [], [], []
    for o, eu, ev in faces:
        o, eu, ev = Ry @ np.array(o) + c, Ry @ np.array(eu), Ry @ np.array(ev)
        P, T, uv = grid_surface(
            lambda s, t, o=o, eu=eu, ev=ev: o + s[..., None] * eu + t[..., None] * ev,
            1,
            1,
            (np.linalg.norm(eu) / texel_m, np.linalg.norm(ev) / texel_m),
        )
        Ts.append(T + sum(len(v) for v in Vs))
        Vs.append(P)
        UVs.append(uv)
    return SceneObject(
        name, np.concatenate(Vs), np.concatenate(Ts), np.concatenate(UVs), tile, "box"
    )


def cylinder(
    p0, p1, radius: float, texel_m: float, tile: int, name: str, segments: int = 24
) -> SceneObject:
    """Capless cylinder from p0 to p1 (m); thin ones model poles, wires, branches."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    L = np.linalg.norm(axis)
    a = axis / L
    ref = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 0, 1.0])
    e1 = np.cross(a, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)

    def fn(u, v):
        th = 2 * np.pi * u
        return (
            p0
            + v[..., None] * axis
            + radius * (np.cos(th)[..., None] * e1 + np.sin(th)[..., None] * e2)
        )

    circ = 2 * np.pi * radius
    P, T, uv = grid_surface(
        fn, segments, max(1, int(L / 0.5)), (max(1.0, round(circ / texel_m)), L / texel_m)
    )
    return SceneObject(name, P, T, uv, tile, "cylinder")


def sphere(
    center, radius: float, texel_m: float, tile: int, name: str, nu: int = 48, nv: int = 24
) -> SceneObject:
    c = np.asarray(center, float)

    def fn(u, v):
        th, ph = 2 * np.pi * u, np.pi * v
        return c + radius * np.stack(
            [np.sin(ph) * np.cos(th), -np.cos(ph), np.sin(ph) * np.sin(th)], -1
        )

    circ = 2 * np.pi * radius
    P, T, uv = grid_surface(
        fn, nu, nv, (max(1.0, round(circ / texel_m)), max(1.0, round(circ / 2 / texel_m)))
    )
    return SceneObject(name, P, T, uv, tile, "sphere")


@dataclass
class Scene:
    """Objects + texture atlas (K, T, T, 3) + light direction (3,) (towards the light)."""

    objects: list[SceneObject]
    atlas: np.ndarray
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, -0.8, -0.5]))
    ambient: float = 0.45
    sky: tuple[float, float, float] = (0.55, 0.65, 0.8)
    # tiles shown at a random offset per cell (see sample_atlas)
    aperiodic_tiles: tuple[int, ...] = ()
    # each atlas tile's TextureKind value ("noise", "checker", ...; empty: not recorded)
    tile_kinds: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self._rc = o3d.t.geometry.RaycastingScene()
        tri_uv, tiles, offsets, spec = [], [], [], []
        n = 0
        for obj in self.objects:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3c.Tensor(obj.vertices.astype(np.float32))
            mesh.triangle.indices = o3c.Tensor(obj.triangles.astype(np.int32))
            self._rc.add_triangles(mesh)
            offsets.append(n)
            tri_uv.append(obj.uv[obj.triangles].astype(np.float32))  # (F, 3, 2)
            tiles.append(np.full(len(obj.triangles), obj.tile, np.int32))
            spec.append(
                np.tile(
                    [[obj.specular, obj.shininess, obj.mirror, obj.transparency]],
                    (len(obj.triangles), 1),
                )
            )
            n += len(obj.triangles)
        self._offsets = np.asarray(offsets, np.int64)
        self._tri_uv = np.concatenate(tri_uv)
        self._tiles = np.concatenate(tiles)
        # (F, 4): specular weight, exponent, mirror reflectance, transparency
        self._spec = np.concatenate(spec).astype(np.float32)
        self._aperiodic = np.zeros(len(self.atlas), bool)
        self._aperiodic[list(self.aperiodic_tiles)] = True
        ld = np.asarray(self.light_dir, float)
        self._light = (ld / np.linalg.norm(ld)).astype(np.float32)

    def object_index(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """(N,) int64: the index in ``objects`` of the object each ray hits first, -1 on a
        miss. origins, dirs (N, 3) world, dirs unit length."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        res = self._rc.cast_rays(o3c.Tensor(rays))
        hit = np.isfinite(res["t_hit"].numpy())
        gid = res["geometry_ids"].numpy().astype(np.int64)
        return np.where(hit, gid, -1)

    def trace(
        self,
        origins: np.ndarray,
        dirs: np.ndarray,
        specular_out: np.ndarray | None = None,
        *,
        bounces: int = 1,
        crossings: int = 4,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays. origins, dirs (N, 3) world, dirs unit length.

        Returns ``t`` (N,) hit distance in metres (inf on a miss) and ``rgb``
        (N, 3) float32 linear radiance: the texture's albedo under ambient + diffuse light,
        plus, on objects with a ``specular`` weight, a white Phong highlight
        ``specular * max(0, r . v)^shininess`` (``r`` the light reflected about the normal
        facing the ray, ``v`` towards the camera): it moves with the viewpoint, as on glossy
        surfaces. ``specular_out`` (N,) float32, if given, receives that highlight. On an
        object with a ``mirror`` reflectance m the radiance is ``(1 - m)`` its own plus ``m``
        times that of the ray reflected about the normal (Whitted, "An improved illumination
        model for shaded display", CACM 1980), for up to ``bounces`` reflections (then the
        surface's own). On an object with a ``transparency`` τ it is ``(1 - τ)`` its own plus
        ``τ`` times that of the ray continuing straight on behind the surface (thin glass, no
        refraction), through up to ``crossings`` such surfaces (a glass box is two); ``t``
        stays the first surface's, the truth of what is in front.
        """
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        res = self._rc.cast_rays(o3c.Tensor(rays))
        t = res["t_hit"].numpy()
        hit = np.isfinite(t)
        rgb = np.empty((len(t), 3), np.float32)
        rgb[~hit] = self.sky
        if specular_out is not None:
            specular_out[:] = 0
        if hit.any():
            gid = res["geometry_ids"].numpy()[hit].astype(np.int64)
            pid = res["primitive_ids"].numpy()[hit].astype(np.int64) + self._offsets[gid]
            bary = res["primitive_uvs"].numpy()[hit]
            nrm = res["primitive_normals"].numpy()[hit]
            tuv = self._tri_uv[pid]  # (n, 3, 2)
            b1, b2 = bary[:, 0:1], bary[:, 1:2]
            uv = tuv[:, 0] * (1 - b1 - b2) + tuv[:, 1] * b1 + tuv[:, 2] * b2
            albedo = sample_atlas(self.atlas, self._tiles[pid], uv, self._aperiodic)
            shade = self.ambient + (1 - self.ambient) * np.abs(nrm @ self._light)
            rgb[hit] = albedo * shade[:, None]
            ks, n_exp = self._spec[pid, 0], self._spec[pid, 1]
            glossy = ks > 0
            if glossy.any():
                d = dirs[hit][glossy].astype(np.float32)
                n = nrm[glossy]
                n = n * np.where(np.sum(n * d, 1) > 0, -1.0, 1.0)[:, None]  # facing the ray
                ndl = n @ self._light
                r = 2 * ndl[:, None] * n - self._light[None]
                rv = np.clip(np.sum(r * -d, 1), 0, 1)
                h = np.where(ndl > 0, ks[glossy] * rv ** n_exp[glossy], 0).astype(np.float32)
                idx = np.flatnonzero(hit)[glossy]
                rgb[idx] += h[:, None]
                if specular_out is not None:
                    specular_out[idx] = h
            m = self._spec[pid, 2]
            shiny = m > 0
            if bounces > 0 and shiny.any():
                idx = np.flatnonzero(hit)[shiny]
                d = dirs[idx].astype(np.float64)
                n = nrm[shiny].astype(np.float64)
                n = n * np.where(np.sum(n * d, 1) > 0, -1.0, 1.0)[:, None]  # facing the ray
                r = d - 2 * np.sum(d * n, 1)[:, None] * n
                p = origins[idx] + t[idx, None] * d + 1e-4 * n  # just off the surface
                _, rc = self.trace(p, r, bounces=bounces - 1)
                mm = m[shiny][:, None]
                rgb[idx] = (1 - mm) * rgb[idx] + mm * rc
            tau = self._spec[pid, 3]
            clear = tau > 0
            if crossings > 0 and clear.any():
                idx = np.flatnonzero(hit)[clear]
                d = dirs[idx].astype(np.float64)
                p = origins[idx] + (t[idx, None] + 1e-4) * d  # just behind the surface
                _, tc = self.trace(p, d, bounces=bounces, crossings=crossings - 1)
                tt = tau[clear][:, None]
                rgb[idx] = (1 - tt) * rgb[idx] + tt * tc
        return t, rgb


def pick_near_object(
    rng: np.random.Generator, scene: Scene, purpose: str, exclude: tuple[str, ...] = ()
) -> SceneObject:
    """One of ``scene``'s boxes and spheres (none named in ``exclude``), drawn from ``rng``
    (one ``integers`` draw) among those nearer than 8 m (the mean z of their vertices; among
    all of them if none is): where a rig resolves depth best, the object a realism effect
    changes. Raises ValueError naming ``purpose`` ("to move", ...) when there is none."""
    cands = [
        o for o in scene.objects if o.name.startswith(("box", "sphere")) and o.name not in exclude
    ]
    if not cands:
        raise ValueError(f"the scene has no box or sphere {purpose}")
    near = [o for o in cands if o.vertices[:, 2].mean() < 8.0] or cands
    return near[int(rng.integers(len(near)))]


def with_object(scene: Scene, name: str, **fields) -> Scene:
    """``scene`` with the object ``name``'s ``fields`` replaced (a new Scene: its ray caster is
    built anew)."""
    objs = [replace(o, **fields) if o.name == name else o for o in scene.objects]
    return replace(scene, objects=objs)


def _in_view(rng, z: float, half_fov: float, frac: float = 0.8) -> np.ndarray:
    """Random point at z-depth ``z`` inside a cone of ``frac * half_fov`` (radians)."""
    tx = np.tan(half_fov * frac)
    ty = tx * 0.75
    return np.array([rng.uniform(-tx, tx) * z, rng.uniform(-ty, ty) * z, z])


def _backdrop(rng, objs: list, noise_tiles: list[int], half_fov: float) -> None:
    """The background wall at 50-90 m, the ground plane and a mid-distance wall covering one side
    of the view, appended to ``objs``."""

    z_bg = float(rng.uniform(50.0, 90.0))
    w = 3.0 * z_bg
    objs.append(
        quad(
            [-w / 2, -w / 2, z_bg],
            [w, 0, 0],
            [0, w, 0],
            texel_m=z_bg * 0.25,
            tile=noise_tiles[0],
            name="background",
        )
    )
    y_ground = float(rng.uniform(1.2, 2.0))
    objs.append(
        quad(
            [-60, y_ground, 0.3],
            [120, 0, 0],
            [0, 0, z_bg - 0.5],
            texel_m=4.0,
            tile=noise_tiles[1],
            name="ground",
        )
    )
    # a textured mid-distance wall covering one side of the view (a building, a hedge),
    # leaving the far background visible on the other: gives SfM parallax at all ranges
    z_mid = float(rng.uniform(4.0, 10.0))
    side = float(rng.choice([-1.0, 1.0]))
    x_edge = side * np.tan(half_fov) * z_mid * rng.uniform(-0.1, 0.3)
    span = 3 * z_mid
    x0 = x_edge if side < 0 else x_edge - span
    x0, x1 = (x_edge - span, x_edge) if side < 0 else (x_edge, x_edge + span)
    objs.append(
        quad(
            [x0, -span / 2, z_mid],
            [x1 - x0, 0, 0],
            [0, span / 2 + y_ground, 0],
            texel_m=z_mid * 0.3,
            tile=noise_tiles[2],
            name="mid_wall",
        )
    )


def _objects(
    rng, objs: list, n_objects: int, half_fov: float, special, flat_tiles, noise_tiles
) -> None:
    """The scene's objects appended to ``objs``: boxes and spheres at 0.7-20 m (the first ones
    wearing the repeated, stripe and flat textures) and thin structures at 0.6-3 m."""
    specials = [
        special[TextureKind.CHECKER],
        special[TextureKind.DOTS],
        special[TextureKind.HSTRIPES],
        special[TextureKind.VSTRIPES],
        flat_tiles[0],
        flat_tiles[1],
    ]
    for i in range(n_objects):
        z = float(np.exp(rng.uniform(np.log(0.7), np.log(20.0))))
        p = _in_view(rng, z, half_fov)
        s = z * rng.uniform(0.08, 0.3)
        tile = specials[i] if i < len(specials) else int(rng.choice(noise_tiles))
        if rng.uniform() < 0.65:
            size = s * rng.uniform(0.5, 1.5, size=3)
            objs.append(
                box(p, size, rng.uniform(-0.7, 0.7), texel_m=s * 1.2, tile=tile, name=f"box{i}")
            )
        else:
            objs.append(sphere(p, s / 2, texel_m=s * 0.8, tile=tile, name=f"sphere{i}"))

    # thin structures: vertical poles / wires and slanted branches, 1.5 - 8 mm radius
    for j in range(max(2, n_objects // 3)):
        z = float(rng.uniform(0.6, 3.0))
        p = _in_view(rng, z, half_fov, 0.6)
        L = z * rng.uniform(0.4, 0.9)
        d = np.array([rng.uniform(-0.5, 0.5), 1.0, rng.uniform(-0.3, 0.3)])
        d /= np.linalg.norm(d)
        r = float(rng.uniform(0.0015, 0.008))
        objs.append(
            cylinder(
                p - d * L / 2,
                p + d * L / 2,
                r,
                texel_m=0.02,
                tile=int(rng.choice(noise_tiles)),
                name=f"thin{j}",
            )
        )


def random_scene(
    rng: np.random.Generator,
    tile_size: int,
    half_fov: float,
    n_objects: int,
    textures: str = "noise",
) -> Scene:
    """A random scene exercising what the paper cares about.

    * depths from ~0.3 m (a near object) to a background wall at 50-90 m, with a
      ground plane in between for every depth;
    * thin structures (cylinders of a few millimetres radius) and occlusion
      boundaries (boxes and spheres in front of each other);
    * stripes parallel to the horizontal and vertical baselines (aperture problem);
    * repeated textures (checker, dots) and textureless (flat) surfaces; the noise
      textures everywhere else do not repeat (``aperiodic_tiles``).

    ``textures = "natural"``: photographs (:func:`~rigdata.sim.textures.photo_tile`) take the
    place of the six noise tiles, so that matching is measured on natural image statistics;
    the flat, stripe and repeated surfaces stay.
    """
    if textures not in ("noise", "natural"):
        raise ValueError(f"textures must be noise or natural, not {textures!r}")
    kinds = [TextureKind.NOISE] * 6 + [
        TextureKind.CHECKER,
        TextureKind.DOTS,
        TextureKind.HSTRIPES,
        TextureKind.VSTRIPES,
        TextureKind.FLAT,
        TextureKind.FLAT,
    ]
    atlas = make_atlas(kinds, tile_size, rng)
    noise_tiles = [i for i, k in enumerate(kinds) if k == TextureKind.NOISE]
    special = {k: i for i, k in enumerate(kinds) if k != TextureKind.NOISE}
    if textures == "natural":
        # photographs in the noise tiles' place, drawn from a generator of their own (seeded by
        # the scene's noise atlas), so that the geometry below is the noise scene's exactly
        photo_rng = np.random.default_rng(
            int.from_bytes(hashlib.sha256(atlas.tobytes()).digest()[:8], "little")
        )
        photos = make_atlas([TextureKind.PHOTO] * len(noise_tiles), tile_size, photo_rng)
        atlas[noise_tiles] = photos
    flat_tiles = [i for i, k in enumerate(kinds) if k == TextureKind.FLAT]
    objs: list[SceneObject] = []
    _backdrop(rng, objs, noise_tiles, half_fov)
    # a near object (0.3 - 0.5 m) in the centre phone's view
    zn = float(rng.uniform(0.3, 0.45))
    pn = _in_view(rng, zn + 0.03, half_fov, 0.5)
    objs.append(
        box(
            pn,
            [0.06, 0.06, 0.06],
            rng.uniform(-0.5, 0.5),
            0.05,
            int(rng.choice(noise_tiles)),
            "near_box",
        )
    )

    _objects(rng, objs, n_objects, half_fov, special, flat_tiles, noise_tiles)
    # noise tiles are aperiodic: only the checker / dots / stripes objects repeat on purpose
    return Scene(
        objects=objs,
        atlas=atlas,
        light_dir=np.array([rng.uniform(-0.5, 0.5), -0.8, -0.5]),
        aperiodic_tiles=tuple(noise_tiles),
        tile_kinds=tuple(k.value for k in kinds),
    )
