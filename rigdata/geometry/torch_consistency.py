"""The multi-view consistency confidence in torch (``confidence.backend = "torch"``, on
``confidence.device`` "cpu" or "cuda"): the same formulas as
:mod:`rigdata.geometry.consistency` and :func:`rigdata.geometry.depth_edges.near_depth_edge`,
as whole-image tensor operations, so that the confidence of a capture whose MVS ran on a GPU
stays there.

* :func:`pair_consistency_torch` is :func:`~rigdata.geometry.consistency.pair_consistency`
  (float64, nearest-pixel lookup of the partner's depth, round half to even as ``np.rint``);
* :func:`top2_product_torch` is
  :func:`~rigdata.geometry.consistency.top2_product_diverse` (the two largest
  consistencies, the second from a differently directed baseline where asked);
* :func:`near_depth_edge_torch` is ``near_depth_edge``: a dilation and an erosion of the
  inverse depth as ``max_pool2d`` (padding ignored, as ``cv2.dilate``'s default border).

Tested on CPU against the numba and numpy paths (``tests/geometry/test_torch_consistency.py``).
"""

from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.geometry.depth_edges import plane_spacing

__all__ = ["pair_consistency_torch", "top2_product_torch", "near_depth_edge_torch"]


def pair_consistency_torch(
    depth_i,
    cam_i: PinholeCamera,
    pose_i: Pose,
    depth_j,
    cam_j: PinholeCamera,
    pose_j: Pose,
    sigma_px: float = 1.0,
):
    """c_ij (H_i, W_i) float32 tensor in [0, 1] on ``depth_i``'s device; depth maps (H, W)
    float32 tensors in metres, 0 = unknown (the formula of
    :mod:`rigdata.geometry.consistency`)."""
    import torch

    dev = depth_i.device
    f64 = torch.float64
    Hi, Wi = depth_i.shape
    Hj, Wj = depth_j.shape
    j_from_i = pose_j @ pose_i.inverse()
    R = [[float(x) for x in row] for row in np.asarray(j_from_i.R, np.float64)]
    t = [float(x) for x in np.asarray(j_from_i.t, np.float64)]
    fx, fy, cx, cy = cam_i.fx, cam_i.fy, cam_i.cx, cam_i.cy
    gx, gy, hx, hy = cam_j.fx, cam_j.fy, cam_j.cx, cam_j.cy
    v = torch.arange(Hi, device=dev, dtype=f64)[:, None]
    u = torch.arange(Wi, device=dev, dtype=f64)[None, :]
    d = depth_i.to(f64)
    X = (u - cx) / fx * d
    Y = (v - cy) / fy * d
    xj = R[0][0] * X + R[0][1] * Y + R[0][2] * d + t[0]
    yj = R[1][0] * X + R[1][1] * Y + R[1][2] * d + t[1]
    zj = R[2][0] * X + R[2][1] * Y + R[2][2] * d + t[2]
    ok = (d > 0) & (zj > 0)
    zs = torch.where(ok, zj, torch.ones_like(zj))
    uj = gx * xj / zs + hx
    vj = gy * yj / zs + hy
    ur = torch.round(uj)  # half to even, as np.rint
    vr = torch.round(vj)
    ok &= (ur >= 0) & (vr >= 0) & (ur <= Wj - 1) & (vr <= Hj - 1)
    flat = torch.where(ok, vr * Wj + ur, torch.zeros_like(ur)).long()
    dd = depth_j.reshape(-1).to(f64)[flat.reshape(-1)].reshape(Hi, Wi)
    ok &= dd > 0
    # back: x_j (unrounded) at view j's depth, into view i (R^T (X' - t))
    Xj = (uj - hx) / gx * dd - t[0]
    Yj = (vj - hy) / gy * dd - t[1]
    Zj = dd - t[2]
    xb = R[0][0] * Xj + R[1][0] * Yj + R[2][0] * Zj
    yb = R[0][1] * Xj + R[1][1] * Yj + R[2][1] * Zj
    zb = R[0][2] * Xj + R[1][2] * Yj + R[2][2] * Zj
    ok &= zb > 0
    zbs = torch.where(ok, zb, torch.ones_like(zb))
    du = fx * xb / zbs + cx - u
    dv = fy * yb / zbs + cy - v
    c = torch.exp(-(du * du + dv * dv) / (2.0 * sigma_px * sigma_px))
    return torch.where(ok, c, torch.zeros_like(c)).to(torch.float32)


def top2_product_torch(cs, baselines: list[np.ndarray], min_angle_deg: float):
    """:func:`~rigdata.geometry.consistency.top2_product_diverse` of the consistencies ``cs``
    (n, H, W) tensor, n >= 2, with the partners' ``baselines`` (3-vectors, metres)."""
    import torch

    n = cs.shape[0]
    if n < 2:
        raise ValueError(f"the product of the two largest needs two maps, got {n}")
    if min_angle_deg <= 0:
        top = torch.topk(cs, 2, dim=0).values
        return top[0] * top[1]
    u = np.array([b / max(np.linalg.norm(b), 1e-12) for b in baselines])
    # (n, n): j may pair with i
    allowed = torch.as_tensor(
        np.abs(u @ u.T) <= np.cos(np.radians(min_angle_deg)), device=cs.device
    )
    c1, i1 = cs.max(0)
    c2 = torch.zeros_like(c1)
    for j in range(n):
        c2 = torch.maximum(c2, torch.where(allowed[i1, j], cs[j], torch.zeros_like(c1)))
    return c1 * c2


def kth_pair_product_torch(cs, k: int):
    """:func:`~rigdata.geometry.consistency.kth_pair_product` of the consistencies ``cs``
    (n, H, W) tensor, n >= 2: the (k-1)-th and k-th largest per pixel, multiplied."""
    import torch

    k = max(2, min(int(k), cs.shape[0]))
    top = torch.topk(cs, k, dim=0).values
    return top[k - 2] * top[k - 1]


def near_depth_edge_torch(
    depth, mvs_cfg: dict, band_px: int, jump_planes: float, far_px: int | None = None
):
    """(H, W) bool tensor: ``rigdata.geometry.depth_edges.near_depth_edge`` of a depth tensor."""
    import torch
    import torch.nn.functional as F

    spacing = plane_spacing(mvs_cfg)
    known = depth > 0
    inv = torch.where(known, 1 / torch.where(known, depth, torch.ones_like(depth)), 0.0) / spacing

    def window_range(r: int):
        def pool(x):
            return F.max_pool2d(x[None, None], 2 * r + 1, stride=1, padding=r)[0, 0]

        hi = pool(torch.where(known, inv, torch.full_like(inv, -1e9)))
        lo = -pool(-torch.where(known, inv, torch.full_like(inv, 1e9)))
        return hi, lo

    hi, lo = window_range(band_px)
    edge = known & ((hi - lo) > jump_planes)
    far_px = band_px if far_px is None else min(far_px, band_px)
    if far_px >= band_px:
        return edge
    near = inv >= 0.5 * (hi + lo)
    if far_px <= 0:
        return edge & near
    hi2, lo2 = window_range(far_px)
    return (edge & near) | (known & ((hi2 - lo2) > jump_planes))
