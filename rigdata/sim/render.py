"""Camera rendering for the simulator: pinhole and thin-lens dual-pixel cameras.

Thin-lens model (as in pbrt): a pixel at (x, y) (pixel-centre coordinates)
looks along the chief ray d = K^-1 [x, y, 1]; its in-focus point is
P_f = focus_m * d (z = focus_m). A ray through lens point L = (lx, ly, 0) of
the aperture disc (diameter ``aperture_m``) goes from L towards P_f. A point at
depth z is blurred into a disc of diameter ``f_px * aperture_m * |1/z - 1/focus_m|``
pixels.

Dual pixels: each pixel is split along ``split_axis``; half image ``a``
integrates the rays through the aperture half with negative coordinate along
that axis (camera frame), ``b`` the positive half. Each half is the mean of its
rays times 1/2, so ``a + b`` is exactly the full-aperture (defocused) image.
The DP disparity (shift of b relative to a along the split axis) is zero at the
focus distance and changes sign across it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigdata.geometry.camera import Camera, Pose
from rigdata.sim.scene import Scene
from rigdata.sim.shutter import RowPoses

__all__ = ["half_aperture_samples", "render_pinhole", "render_thin_lens", "DPRender"]

_CHUNK_RAYS = 2_000_000


def half_aperture_samples(n: int, radius: float, split_axis: str) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic, well spread lens points in the two aperture halves.

    Returns (n, 2) arrays ``(lx, ly)`` in metres for half ``a`` (negative along
    ``split_axis``) and half ``b`` (its mirror image). Each half is also mirror-
    symmetric across the split axis (points in pairs ``(+across, along)``,
    ``(-across, along)``; for odd ``n`` one point on the axis), so the full
    aperture's centroid is exactly the lens centre. A set whose centroid is off the
    centre moves the defocused image's centre of projection off the lens centre:
    with 4 points a half it was 0.17 radius (about 0.2 mm) across, which shortened
    the effective 1.3 cm wide<->tele baseline by 1.5 % and biased SfM's metric scale
    by as much.
    """
    m = n // 2
    k = np.arange(m) + 0.5
    # a quarter disc (across > 0, along < 0) filled by equal-area radii and a golden-ratio angle
    r = radius * np.sqrt(k / max(m, 1))
    golden = (np.sqrt(5.0) - 1.0) / 2.0
    th = 0.5 * np.pi * ((np.arange(m) * golden + 0.5 / max(m, 1)) % 1.0)
    across = np.concatenate([r * np.cos(th), -r * np.cos(th)])
    along = np.concatenate([-r * np.sin(th), -r * np.sin(th)])
    if n % 2:
        across = np.append(across, 0.0)
        along = np.append(along, -radius * np.sqrt(0.5))
    a = np.stack([across, along], -1) if split_axis == "y" else np.stack([along, across], -1)
    b = a.copy()
    b[:, 1 if split_axis == "y" else 0] *= -1
    return a, b


def _chief_dirs(cam: Camera, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Camera-frame directions with z = 1 for pixel coordinates (N,) -> (N, 3); through the
    lens's distortion for a :class:`LensCamera` (the rays of the distorted pixel grid)."""
    if cam.is_distorted:
        uv = cam.undistort_pixels(np.stack([xs, ys], -1))
        xs, ys = uv[..., 0], uv[..., 1]
    p = cam.pinhole
    return np.stack([(xs - p.cx) / p.fx, (ys - p.cy) / p.fy, np.ones_like(xs)], -1)


def _to_world(
    pose: Pose | RowPoses, origins_c: np.ndarray, dirs_c: np.ndarray, r0: int = 0, r1: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray origins and directions (N, 3) -> world frame (directions unit).
    ``pose``: one ``cam_from_world``, or one per image row (:class:`~rigdata.sim.shutter.
    RowPoses`, a rolling shutter): then the rays are those of rows ``r0..r1``, row by row,
    the same number for every row."""
    if isinstance(pose, RowPoses):
        n = r1 - r0
        R, t = pose.R[r0:r1], pose.t[r0:r1, None, :]
        # R_y^T x for every ray x of row y, as row vectors: x^T R_y
        o = np.matmul(origins_c.reshape(n, -1, 3) - t, R).reshape(-1, 3)
        d = np.matmul(dirs_c.reshape(n, -1, 3), R).reshape(-1, 3)
    else:
        Rt = pose.R.T
        o = (origins_c - pose.t) @ Rt.T
        d = dirs_c @ Rt.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def _row_chunks(height: int, width: int, rays_per_px: int):
    rows = max(1, _CHUNK_RAYS // max(1, width * rays_per_px))
    for r0 in range(0, height, rows):
        yield r0, min(height, r0 + rows)


def _depth_rows(scene: Scene, cam: Camera, pose: Pose | RowPoses, r0: int, r1: int) -> np.ndarray:
    ys, xs = np.mgrid[r0:r1, 0 : cam.width]
    d = _chief_dirs(cam, xs.ravel().astype(np.float64), ys.ravel().astype(np.float64))
    o, dw = _to_world(pose, np.zeros_like(d), d, r0, r1)
    t, _ = scene.trace(o, dw)
    z = t / np.linalg.norm(d, axis=1)  # z-depth = range * cos = t / |d| for d with z = 1
    z[~np.isfinite(z)] = 0.0
    return z.reshape(r1 - r0, cam.width).astype(np.float32)


def _jittered_chunks(H: int, W: int, n: int, rng: np.random.Generator, rows=None):
    """The chunks of rows a render traces, each with its rays' jitter (npx, n, 2): drawn from
    ``rng`` for every chunk as a full render draws them, and cut to the row range ``rows``
    (r0, r1; None = all), so that the rows traced get the rays a full render gives them.
    Yields (r0, r1, jitter)."""
    for r0, r1 in _row_chunks(H, W, n + 1):
        jit = rng.uniform(-0.5, 0.5, size=((r1 - r0) * W, n, 2))
        a, b = (r0, r1) if rows is None else (max(r0, rows[0]), min(r1, rows[1]))
        if b > a:
            yield a, b, jit[(a - r0) * W : (b - r0) * W]


def render_pinhole(
    scene: Scene,
    cam: Camera,
    pose: Pose | RowPoses,
    supersample: int,
    rng: np.random.Generator,
    rows: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole render with ``supersample`` jittered rays a pixel.

    Returns linear RGB (H, W, 3) float32 and z-depth (H, W) float32 metres
    (0 where the ray escapes) at pixel centres. ``rows`` (r0, r1): only those rows are
    traced, the others are NaN; ``rng`` is drawn from as for a full render, so the traced
    rows get the rays a full render gives them.
    """
    H, W = cam.height, cam.width
    rgb = np.full((H, W, 3), np.nan, np.float32)
    depth = np.full((H, W), np.nan, np.float32)
    n = supersample
    for r0, r1, jit in _jittered_chunks(H, W, n, rng, rows):
        ys, xs = np.mgrid[r0:r1, 0:W]
        px = xs.ravel()[:, None] + jit[..., 0]
        py = ys.ravel()[:, None] + jit[..., 1]
        d = _chief_dirs(cam, px.ravel(), py.ravel())
        o, dw = _to_world(pose, np.zeros_like(d), d, r0, r1)
        _, col = scene.trace(o, dw)
        rgb[r0:r1] = col.reshape(r1 - r0, W, n, 3).mean(axis=2)
        depth[r0:r1] = _depth_rows(scene, cam, pose, r0, r1)
    return rgb, depth


@dataclass(frozen=True)
class DPRender:
    """A thin-lens render: half images a, b (H, W, 3) linear RGB, z-depth (H, W) m."""

    a: np.ndarray
    b: np.ndarray
    depth: np.ndarray

    @property
    def full(self) -> np.ndarray:
        return self.a + self.b


def render_thin_lens(
    scene: Scene,
    cam: Camera,
    pose: Pose | RowPoses,
    aperture_m: float,
    focus_m: float,
    samples_per_half: int,
    split_axis: str,
    rng: np.random.Generator,
    rows: tuple[int, int] | None = None,
) -> DPRender:
    """Thin-lens dual-pixel render (see module doc) at the camera's pixel grid; ``rows`` as
    for :func:`render_pinhole`."""
    H, W = cam.height, cam.width
    la, lb = half_aperture_samples(samples_per_half, aperture_m / 2, split_axis)
    lens = np.concatenate([la, lb])  # (2n, 2)
    n2 = len(lens)
    a = np.full((H, W, 3), np.nan, np.float32)
    b = np.full((H, W, 3), np.nan, np.float32)
    depth = np.full((H, W), np.nan, np.float32)
    for r0, r1, jit in _jittered_chunks(H, W, n2, rng, rows):
        ys, xs = np.mgrid[r0:r1, 0:W]
        npx = xs.size
        px = (xs.ravel()[:, None] + jit[..., 0]).ravel()
        py = (ys.ravel()[:, None] + jit[..., 1]).ravel()
        pf = _chief_dirs(cam, px, py) * focus_m
        L = np.zeros((npx * n2, 3))
        L[:, :2] = np.tile(lens, (npx, 1))
        o, dw = _to_world(pose, L, pf - L, r0, r1)
        _, col = scene.trace(o, dw)
        col = col.reshape(r1 - r0, W, n2, 3)
        a[r0:r1] = 0.5 * col[:, :, :samples_per_half].mean(axis=2)
        b[r0:r1] = 0.5 * col[:, :, samples_per_half:].mean(axis=2)
        depth[r0:r1] = _depth_rows(scene, cam, pose, r0, r1)
    return DPRender(a, b, depth)


def object_names_at_pixels(scene: Scene, cam: Camera, pose: Pose | RowPoses) -> np.ndarray:
    """(H, W) object array: the name of the scene object each pixel centre's chief ray hits
    ("" on a miss), e.g. to mask what a moving object touched."""
    H, W = cam.height, cam.width
    names = np.array([o.name for o in scene.objects] + [""], dtype=object)
    out = np.empty((H, W), dtype=object)
    for r0, r1 in _row_chunks(H, W, 1):
        ys, xs = np.mgrid[r0:r1, 0:W]
        d = _chief_dirs(cam, xs.ravel().astype(np.float64), ys.ravel().astype(np.float64))
        o, dw = _to_world(pose, np.zeros_like(d), d, r0, r1)
        gid = scene.object_index(o, dw)
        out[r0:r1] = names[np.where(gid >= 0, gid, len(names) - 1)].reshape(r1 - r0, W)
    return out


def specular_at_pixels(scene: Scene, cam: Camera, pose: Pose | RowPoses) -> np.ndarray:
    """(H, W) float32: the specular highlight (linear radiance, :meth:`Scene.trace`) that each
    pixel centre's chief ray sees, 0 on Lambertian surfaces and misses."""
    H, W = cam.height, cam.width
    out = np.zeros((H, W), np.float32)
    for r0, r1 in _row_chunks(H, W, 1):
        ys, xs = np.mgrid[r0:r1, 0:W]
        d = _chief_dirs(cam, xs.ravel().astype(np.float64), ys.ravel().astype(np.float64))
        o, dw = _to_world(pose, np.zeros_like(d), d, r0, r1)
        h = np.zeros(len(d), np.float32)
        scene.trace(o, dw, specular_out=h)
        out[r0:r1] = h.reshape(r1 - r0, W)
    return out
