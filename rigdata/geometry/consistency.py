"""Multi-view depth consistency (pure numpy), after Garg et al. 2019 (left/right checks).

For a pixel x of view i with depth D_i(x): back-project to the 3D point X,
project X into view j (pixel x_j, depth z_j). If x_j falls outside view j, or
z_j <= 0, or view j has no depth there, the consistency is 0. Otherwise read
D_j at the pixel nearest x_j (nearest, so that depth is never mixed across an
occlusion edge), back-project x_j with that depth to X', project X' into view i
giving x'. With d = |x - x'| in pixels of view i:

    c_ij(x) = exp(-d^2 / (2 sigma^2))         (sigma in pixels, default 1)

The confidence of view i is the product of its two largest c_ij over the other
views: a pixel must be seen consistently by at least two other views.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit, prange

from rigdata.geometry.camera import PinholeCamera, Pose

__all__ = [
    "confident_speckles",
    "free_space_violation",
    "kth_pair_product",
    "pair_consistency",
    "pair_consistency_numpy",
    "top2_product",
]


def pair_consistency(
    depth_i: np.ndarray,
    cam_i: PinholeCamera,
    pose_i: Pose,
    depth_j: np.ndarray,
    cam_j: PinholeCamera,
    pose_j: Pose,
    sigma_px: float = 1.0,
) -> np.ndarray:
    """c_ij (H_i, W_i) float32 in [0, 1]; depth maps in metres, 0 = unknown.

    One fused numba pass over the pixels (:func:`_pair_kernel`): 10-20x faster than the
    numpy formulation :func:`pair_consistency_numpy` (the reference, equal to float
    rounding: tested), which materialises a dozen (H, W, 3) float64 arrays a pair."""
    j_from_i = pose_j @ pose_i.inverse()
    out = np.empty(depth_i.shape, np.float32)
    _pair_kernel(
        np.ascontiguousarray(depth_i, np.float32),
        np.ascontiguousarray(depth_j, np.float32),
        np.array([cam_i.fx, cam_i.fy, cam_i.cx, cam_i.cy], np.float64),
        np.array([cam_j.fx, cam_j.fy, cam_j.cx, cam_j.cy], np.float64),
        np.ascontiguousarray(j_from_i.R, np.float64),
        np.ascontiguousarray(j_from_i.t, np.float64),
        float(sigma_px),
        out,
    )
    return out


@njit(inline="always", cache=True)
def _to_view_j(u, v, d, fx, fy, cx, cy, gx, gy, hx, hy, R, t):
    """Pixel (u, v) of view i at depth d, in view j: its pixel (uj, vj) and depth zj (zj <= 0:
    behind view j, uj and vj then meaningless)."""
    X = (u - cx) / fx * d
    Y = (v - cy) / fy * d
    xj = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * d + t[0]
    yj = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * d + t[1]
    zj = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * d + t[2]
    if not zj > 0:
        return 0.0, 0.0, zj
    return gx * xj / zj + hx, gy * yj / zj + hy, zj


@njit(parallel=True, nogil=True, cache=True)
def _pair_kernel(di, dj, ki, kj, R, t, sigma, out):
    Hi, Wi = di.shape
    Hj, Wj = dj.shape
    fx, fy, cx, cy = ki[0], ki[1], ki[2], ki[3]
    gx, gy, hx, hy = kj[0], kj[1], kj[2], kj[3]
    inv2s2 = 1.0 / (2.0 * sigma * sigma)
    for v in prange(Hi):
        for u in range(Wi):
            out[v, u] = 0.0
            d = np.float64(di[v, u])
            if not d > 0:
                continue
            uj, vj, zj = _to_view_j(u, v, d, fx, fy, cx, cy, gx, gy, hx, hy, R, t)
            if not zj > 0:
                continue
            ur = np.rint(uj)
            vr = np.rint(vj)
            if not (ur >= 0 and vr >= 0 and ur <= Wj - 1 and vr <= Hj - 1):
                continue
            dd = np.float64(dj[int(vr), int(ur)])
            if not dd > 0:
                continue
            # back: x_j (unrounded) at view j's depth, into view i (R^T (X' - t))
            Xj = (uj - hx) / gx * dd - t[0]
            Yj = (vj - hy) / gy * dd - t[1]
            Zj = dd - t[2]
            xb = R[0, 0] * Xj + R[1, 0] * Yj + R[2, 0] * Zj
            yb = R[0, 1] * Xj + R[1, 1] * Yj + R[2, 1] * Zj
            zb = R[0, 2] * Xj + R[1, 2] * Yj + R[2, 2] * Zj
            if not zb > 0:
                continue
            du = fx * xb / zb + cx - u
            dv = fy * yb / zb + cy - v
            out[v, u] = np.float32(np.exp(-(du * du + dv * dv) * inv2s2))


def free_space_violation(
    depth_i: np.ndarray,
    cam_i: PinholeCamera,
    pose_i: Pose,
    depth_j: np.ndarray,
    conf_j: np.ndarray,
    cam_j: PinholeCamera,
    pose_j: Pose,
    margin: float = 0.0,
    min_conf: float = 0.5,
) -> np.ndarray:
    """(H_i, W_i) bool: view i's 3D point (pixel x, depth D_i(x), metres; 0 = unknown) lies in
    space that view j saw through: at each of the four pixels around its projection x_j (depth
    z_j) view j is confident (``conf_j >= min_conf``) of a surface farther along the ray,
    ``1 / D_j < 1 / z_j - margin`` (``margin`` in inverse depth, 1/m: e.g. a few of the MVS's
    plane spacings, within which two depth maps disagree by quantisation alone); one of the
    four nearer or unsure (x_j next to a depth edge of j) is no evidence.

    A free-space violation (Merrell et al., "Real-time visibility-based fusion of depth maps",
    ICCV 2007): where j's confident surface is nearer, i's point is merely occluded in j, no
    evidence against it; where it is farther, one of the two is wrong, or something moved
    between the two exposures (an object that j, shot at another instant, saw elsewhere)."""
    j_from_i = pose_j @ pose_i.inverse()
    out = np.zeros(depth_i.shape, np.bool_)
    _free_space_kernel(
        np.ascontiguousarray(depth_i, np.float32),
        np.ascontiguousarray(depth_j, np.float32),
        np.ascontiguousarray(conf_j, np.float32),
        np.array([cam_i.fx, cam_i.fy, cam_i.cx, cam_i.cy], np.float64),
        np.array([cam_j.fx, cam_j.fy, cam_j.cx, cam_j.cy], np.float64),
        np.ascontiguousarray(j_from_i.R, np.float64),
        np.ascontiguousarray(j_from_i.t, np.float64),
        float(margin),
        float(min_conf),
        out,
    )
    return out


@njit(parallel=True, nogil=True, cache=True)
def _free_space_kernel(di, dj, cj, ki, kj, R, t, margin, cmin, out):
    Hi, Wi = di.shape
    Hj, Wj = dj.shape
    fx, fy, cx, cy = ki[0], ki[1], ki[2], ki[3]
    gx, gy, hx, hy = kj[0], kj[1], kj[2], kj[3]
    for v in prange(Hi):
        for u in range(Wi):
            d = np.float64(di[v, u])
            if not d > 0:
                continue
            uj, vj, zj = _to_view_j(u, v, d, fx, fy, cx, cy, gx, gy, hx, hy, R, t)
            if not zj > 0:
                continue
            u0 = np.floor(uj)
            v0 = np.floor(vj)
            if not (u0 >= 0 and v0 >= 0 and u0 + 1 <= Wj - 1 and v0 + 1 <= Hj - 1):
                continue
            # every one of the four pixels around x_j confident of a surface beyond: one
            # nearer or unsure pixel among them (a depth edge) is no evidence
            lim = 1.0 / zj - margin
            seen_through = True
            for dv in range(2):
                for du in range(2):
                    a = int(v0) + dv
                    b = int(u0) + du
                    dd = np.float64(dj[a, b])
                    if not (cj[a, b] >= cmin and dd > 0 and 1.0 / dd < lim):
                        seen_through = False
            if seen_through:
                out[v, u] = True


def confident_speckles(
    depth: np.ndarray,
    confident: np.ndarray,
    spacing: float,
    min_area: float,
    max_jump_planes: float = 2.0,
) -> np.ndarray:
    """(H, W) bool: the confident pixels (``confident`` (H, W) bool; ``depth`` (H, W) metres, 0 =
    unknown) in segments of fewer than ``min_area`` of the view's pixels (a fraction), a segment
    being the confident pixels 4-connected through neighbours whose inverse depths differ by at
    most ``max_jump_planes`` plane spacings (``spacing``, 1/m).

    The speckle filter of stereo post-processing (Hirschmueller, "Stereo processing by
    semiglobal matching and mutual information", PAMI 2008, section 4: segments below a size
    are invalidated; OpenCV's ``filterSpeckles``, which this calls on the inverse depth in
    sixteenths of a plane): a small island of confident depth amid unknown pixels is more often
    wrong than the surfaces around it (measured: docs/measurements.md, "Confident speckles")."""
    H, W = depth.shape
    ok = confident & (depth > 0)
    n = int(round(min_area * H * W))
    if n < 1 or not ok.any():
        return np.zeros((H, W), bool)
    known = depth > 0
    inv = np.where(known, 1.0 / np.where(known, depth, 1.0), 0.0) / spacing  # in planes
    # int16 without overflow; from every known pixel, so that the same depth map quantises the
    # same whichever pixels are confident (a subset's speckles are then a subset's)
    units = min(16.0, 30000.0 / max(float(inv.max()), 1.0))
    img = np.where(ok, np.rint(inv * units), -1).astype(np.int16)
    cv2.filterSpeckles(img, -1, n, max(1.0, max_jump_planes * units))
    return ok & (img == -1)


def pair_consistency_numpy(
    depth_i: np.ndarray,
    cam_i: PinholeCamera,
    pose_i: Pose,
    depth_j: np.ndarray,
    cam_j: PinholeCamera,
    pose_j: Pose,
    sigma_px: float = 1.0,
) -> np.ndarray:
    """c_ij (H_i, W_i) float32 in [0, 1]; depth maps in metres, 0 = unknown."""
    grid = cam_i.pixel_grid()
    valid = depth_i > 0
    Xi = cam_i.unproject(grid, depth_i.astype(np.float64))
    j_from_i = pose_j @ pose_i.inverse()
    uv_j, z_j = cam_j.project(j_from_i.apply(Xi))
    with np.errstate(invalid="ignore"):
        u = np.rint(uv_j[..., 0])
        v = np.rint(uv_j[..., 1])
        inside = (
            valid
            & (z_j > 0)
            & (u >= 0)
            & (v >= 0)
            & (u <= cam_j.width - 1)
            & (v <= cam_j.height - 1)
        )
    ui = np.where(inside, u, 0).astype(np.int64)
    vi = np.where(inside, v, 0).astype(np.int64)
    dj = np.where(inside, depth_j[vi, ui], 0.0)
    ok = inside & (dj > 0)
    # uv_j is NaN where the point is behind view j: masked by ok
    with np.errstate(invalid="ignore"):
        Xj = cam_j.unproject(uv_j, dj)
        uv_back, z_back = cam_i.project(j_from_i.inverse().apply(Xj))
        d2 = np.sum((uv_back - grid) ** 2, axis=-1)
        c = np.where(ok & (z_back > 0), np.exp(-d2 / (2 * sigma_px**2)), 0.0)
    return np.nan_to_num(c, nan=0.0).astype(np.float32)


def top2_product(consistencies: list[np.ndarray]) -> np.ndarray:
    """Product of the two largest values per pixel over a list of (H, W) maps."""
    if len(consistencies) < 2:
        return np.zeros_like(consistencies[0]) if consistencies else np.zeros((0, 0), np.float32)
    a = np.zeros_like(consistencies[0])
    b = np.zeros_like(consistencies[0])
    for c in consistencies:
        hi = np.maximum(a, c)
        b = np.maximum(b, np.minimum(a, c))
        a = hi
    return (a * b).astype(np.float32)


def top2_product_diverse(
    consistencies: list[np.ndarray], baselines: list[np.ndarray], min_angle_deg: float
) -> np.ndarray:
    """Like :func:`top2_product`, but the second value must come from a view whose baseline
    (3-vector, reference centre -> that view's centre) makes at least ``min_angle_deg`` with
    the best view's baseline, as lines (so views on the same line, either side, do not pair).

    Views along one baseline direction share the same aliasing on repeated or
    baseline-parallel textures: a wrong depth can be consistent with all of them. Two
    non-parallel baselines must agree instead. ``min_angle_deg = 0`` is :func:`top2_product`.
    """
    n = len(consistencies)
    if n < 2:
        return np.zeros_like(consistencies[0]) if consistencies else np.zeros((0, 0), np.float32)
    if min_angle_deg <= 0:
        return top2_product(consistencies)
    u = np.array([b / max(np.linalg.norm(b), 1e-12) for b in baselines])
    allowed = np.abs(u @ u.T) <= np.cos(np.radians(min_angle_deg))  # (n, n): j may pair with i
    C = np.stack(consistencies)  # (n, H, W)
    i1 = np.argmax(C, axis=0)
    c1 = np.take_along_axis(C, i1[None], 0)[0]
    c2 = np.zeros_like(c1)
    for j in range(n):
        c2 = np.maximum(c2, np.where(allowed[i1, j], C[j], 0))
    return (c1 * c2).astype(np.float32)


def kth_pair_product(consistencies: list[np.ndarray], k: int) -> np.ndarray:
    """(H, W) float32: the product of the (k-1)-th and k-th largest values per pixel over the
    (H, W) maps, i.e. the paper's product of the two largest held to ``k`` partners: C >= 0.5
    needs ``k`` partners each consistent to ``0.83 sigma`` (two equally consistent), not two.
    ``k = 2`` is :func:`top2_product`; ``k`` above the number of maps uses them all (at least 2).

    A count of consistent views as COLMAP's fusion has it (``min_num_pixels``, Schönberger et
    al., ECCV 2016). Why more than two: when the phones' exposures start milliseconds apart,
    an object that moves is in a different place in each phone's image; two partners can still
    agree on a wrong depth by chance, three rarely do (measured: README, "Denser ground
    truth")."""
    n = len(consistencies)
    if n < 2:
        return np.zeros_like(consistencies[0]) if consistencies else np.zeros((0, 0), np.float32)
    k = max(2, min(int(k), n))
    if k == 2:
        return top2_product(consistencies)
    # the k largest per pixel, descending, by partial sort along the view axis
    top = -np.partition(-np.stack(consistencies), k - 1, axis=0)[:k]
    top.sort(axis=0)  # ascending: top[0] is the k-th largest, top[1] the (k-1)-th
    return (top[0] * top[1]).astype(np.float32)
