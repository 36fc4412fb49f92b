"""The plane sweep in torch (``mvs.backend = "torch"``, on ``mvs.device`` "cpu" or "cuda"):
the same computation as :func:`rigdata.mvs.sweep.sweep_view`, batched over planes.

Per chunk of planes (as many as ``mvs.torch_memory_gb`` holds, at most 64):

* every source view is warped onto the reference for all the chunk's planes at once with
  ``grid_sample`` (bilinear, zeros outside; a point behind the source camera is outside);
  positions are rounded to 1/32 px and samples to grey levels, as the numba path's uint8
  ``cv2.warpPerspective``; a sample of 0 counts as outside the source view;
* the matching cost, SAD or ZNCC (:mod:`rigdata.mvs.zncc`'s formula, window sums by
  ``avg_pool2d`` over ``cv2.BORDER_REFLECT`` padding), is summed over the views that see the
  pixel; the plane's cost is their mean where at least ``mvs.min_views`` see it;
* the bilateral grid (:class:`rigdata.mvs.bilateral.BilateralGrid`'s splat, binomial
  blur and trilinear slice) filters the chunk's slices together: ``index_add_``, three 1-D
  ``conv3d`` passes and a gather;
* a streaming argmin over the planes keeps the best cost and its two neighbours.

Not supported here (refused by the configuration): ``mvs.best_views_fraction < 1``,
``mvs.distinctiveness`` and ``mvs.filter = "exact"``. Tested against the numba path on CPU
(``tests/geometry/test_torch_sweep.py``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.geometry.planesweep import inverse_depth_planes, plane_homographies
from rigdata.mvs.bilateral import grid_geometry
from rigdata.mvs.options import MatchCost

__all__ = ["sweep_view_torch", "TorchGrid", "chunk_planes"]

# bytes of device memory per pixel and plane in a chunk, counted from the tensors alive at
# once (not measured): the projected points and sampling grid (~40), the warped view and its
# mask (8), the four window statistics, padded and averaged (~48), the cost and its terms
# (~20), the sums (8), the slice (4) and the grid (3.3 cells a pixel, two buffers: ~27);
# rounded up
BYTES_PER_PIXEL_PLANE = 160


def chunk_planes(pixels: int, memory_gb: float, cap: int = 64) -> int:
    """Planes per chunk so that one chunk fits ``memory_gb``."""
    return int(max(1, min(cap, memory_gb * 1e9 // (BYTES_PER_PIXEL_PLANE * pixels))))


def _reflect_pad(x, h: int):
    """(..., H, W) padded by ``h`` on every side as ``cv2.BORDER_REFLECT`` (edge repeated)."""
    import torch

    x = torch.cat([x[..., :h, :].flip(-2), x, x[..., -h:, :].flip(-2)], -2)
    return torch.cat([x[..., :h].flip(-1), x, x[..., -h:].flip(-1)], -1)


def _box_mean(x, window: int):
    """Mean over ``window`` x ``window`` (reflect borders) of (N, C, H, W)."""
    import torch.nn.functional as F

    return F.avg_pool2d(_reflect_pad(x, window // 2), window, stride=1)


class TorchGrid:
    """The bilateral grid of :class:`rigdata.mvs.bilateral.BilateralGrid` in torch, for
    a batch of slices: guide (H, W) grey levels on ``device``."""

    def __init__(self, guide, sigma_s: float, sigma_r: float, oversample: int = 1):
        import torch

        H, W = guide.shape
        dev = guide.device
        cs, cr, pad, D, Hg, Wg, taps = grid_geometry((H, W), sigma_s, sigma_r, oversample)
        self.dims = (D, Hg, Wg)
        self.taps = torch.as_tensor(taps, device=dev)
        gz = guide.double() / cr + pad
        gy = torch.arange(H, device=dev, dtype=torch.float64)[:, None].expand(H, W) / cs + pad
        gx = torch.arange(W, device=dev, dtype=torch.float64)[None, :].expand(H, W) / cs + pad
        self.cell = (
            (torch.round(gz).long() * Hg + torch.round(gy).long()) * Wg + torch.round(gx).long()
        ).reshape(-1)
        z0, y0, x0 = torch.floor(gz), torch.floor(gy), torch.floor(gx)
        self.base = ((z0.long() * Hg + y0.long()) * Wg + x0.long()).reshape(-1)
        fz, fy, fx = ((a - b).float().reshape(-1) for a, b in ((gz, z0), (gy, y0), (gx, x0)))
        self.corners = []  # (offset, weight) of the eight trilinear corners
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    w = (fz if dz else 1 - fz) * (fy if dy else 1 - fy) * (fx if dx else 1 - fx)
                    self.corners.append(((dz * Hg + dy) * Wg + dx, w))
        self.norm = torch.ones(H * W, device=dev)
        raw = self.filter(torch.ones((1, H, W), device=dev))[0].reshape(-1)
        self.norm = 1.0 / torch.clamp(raw, min=1e-12)

    def filter(self, costs):
        """Filtered slices (P, H, W) of ``costs`` (P, H, W) float32."""
        import torch
        import torch.nn.functional as F

        P, H, W = costs.shape
        D, Hg, Wg = self.dims
        g = torch.zeros((P, D * Hg * Wg), device=costs.device, dtype=torch.float32)
        g.index_add_(1, self.cell, costs.reshape(P, -1))
        g = g.reshape(P, 1, D, Hg, Wg)
        r = self.taps.numel() // 2
        k = self.taps
        g = F.conv3d(g, k.reshape(1, 1, 1, 1, -1), padding=(0, 0, r))
        g = F.conv3d(g, k.reshape(1, 1, 1, -1, 1), padding=(0, r, 0))
        g = F.conv3d(g, k.reshape(1, 1, -1, 1, 1), padding=(r, 0, 0))
        g = g.reshape(P, -1)
        out = torch.zeros((P, H * W), device=costs.device, dtype=torch.float32)
        for off, w in self.corners:
            out += w * g[:, self.base + off]
        return (out * self.norm).reshape(P, H, W)


def sweep_view_torch(
    ref: np.ndarray,
    ref_cam: PinholeCamera,
    ref_pose: Pose,
    sources: list[tuple[np.ndarray, PinholeCamera, Pose]],
    cfg,
    extras: dict | None = None,
    volume=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sweep of one reference view (arguments as :func:`rigdata.mvs.sweep.sweep_view`).
    ``volume`` (a :class:`rigdata.mvs.sgm.SgmVolume`): every filtered slice is also copied into
    it (to the host), for the semi-global aggregation on the CPU.

    Returns the streaming argmin's state as numpy arrays, flat (H * W,): best filtered cost,
    best plane index (int32, -1 = none), the costs of the planes before and after it (inf
    where none), and ``seen`` (bool: at least ``min_views`` views saw the pixel at a plane);
    ``extras["timings"]`` gets the seconds per phase."""
    import torch

    dev = torch.device(cfg.device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    clock = time.perf_counter
    tm = dict.fromkeys(("warp", "cost", "aggregate", "filter", "argmin"), 0.0)
    H, W = ref.shape
    depths = inverse_depth_planes(cfg.num_planes, cfg.near_m, cfg.far_m)
    with torch.no_grad():
        refg = torch.as_tensor(ref.astype(np.float32), device=dev)
        zref = (
            _ZnccRef(refg, cfg.zncc_window, float(cfg.zncc_eps))
            if cfg.cost == MatchCost.ZNCC
            else None
        )
        grid = (
            TorchGrid(refg, cfg.sigma_spatial, cfg.sigma_range, cfg.grid_oversample)
            if cfg.filter == "fast"
            else None
        )
        srcs = [
            (torch.as_tensor(img.astype(np.float32), device=dev)[None, None], cam, pose)
            for img, cam, pose in sources
        ]
        rel = [(img, cam, pose @ ref_pose.inverse()) for img, cam, pose in srcs]  # src_from_ref
        ys, xs = torch.meshgrid(
            torch.arange(H, device=dev, dtype=torch.float32),
            torch.arange(W, device=dev, dtype=torch.float32),
            indexing="ij",
        )
        pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)  # (HW, 3)
        st = _ArgminState(H * W, dev)
        need = max(1, min(cfg.min_views, len(rel)))
        P = chunk_planes(H * W, cfg.torch_memory_gb)
        for k0 in range(0, len(depths), P):
            ds = depths[k0 : k0 + P]
            p = len(ds)
            t0 = clock()
            acc = torch.zeros((p, 1, H, W), device=dev)
            cnt = torch.zeros((p, 1, H, W), device=dev)
            for img, cam, src_from_ref in rel:
                warped = _warp_planes(img, ref_cam, cam, src_from_ref, ds, pix, (H, W))
                sync()
                t1 = clock()
                tm["warp"] += t1 - t0
                cost, ok = _plane_costs(warped, refg, zref)
                acc += torch.where(ok, cost, torch.zeros_like(cost))
                cnt += ok.float()
                del warped, cost, ok
                sync()
                t0 = clock()
                tm["cost"] += t0 - t1
            good = cnt >= need
            st.seen |= good.reshape(p, -1).any(0)
            slices = torch.where(
                good, acc / torch.clamp(cnt, min=1), torch.full_like(acc, cfg.invalid_cost)
            ).reshape(p, H, W)
            if cfg.shiftable_window:
                slices = _shiftable_min(slices, cfg.zncc_window, cfg.invalid_cost)
            del acc, cnt, good
            sync()
            t1 = clock()
            tm["aggregate"] += t1 - t0
            f = grid.filter(slices).reshape(p, -1) if grid is not None else slices.reshape(p, -1)
            del slices
            sync()
            t0 = clock()
            tm["filter"] += t0 - t1
            st.update(f, k0)
            if volume is not None:
                host = f.cpu().numpy()
                for j in range(p):
                    volume.put(k0 + j, host[j])
            del f
            sync()
            tm["argmin"] += clock() - t0
    if extras is not None:
        extras["timings"] = tm
    return tuple(t.cpu().numpy() for t in (st.best, st.idx, st.c_prev, st.c_next, st.seen))  # type: ignore[return-value]


class _ZnccRef:
    """The reference's ZNCC window statistics: the (1, 1, H, W) image, its box mean and the
    inverse standard deviation with the variance floor ``eps``."""

    def __init__(self, refg, win: int, eps: float):
        import torch

        self.win, self.eps = win, eps
        self.r4 = refg[None, None]
        self.mr = _box_mean(self.r4, win)
        vr = torch.clamp(_box_mean(self.r4 * self.r4, win) - self.mr * self.mr, min=0)
        self.rs = torch.rsqrt(vr + eps)


def _shiftable_min(slices, window: int, invalid: float):
    """``rigdata.mvs.zncc.shiftable_min`` of (P, H, W) cost slices: the lowest cost over each
    pixel's ``window`` x ``window`` neighbourhood, pixels at ``invalid`` left out."""
    import torch

    bad = slices >= invalid
    x = torch.where(bad, torch.full_like(slices, float("inf")), slices)
    m = -torch.nn.functional.max_pool2d(-x[:, None], window, stride=1, padding=window // 2)[:, 0]
    return torch.where(bad, slices, m)


def _warp_planes(img, ref_cam, cam, src_from_ref, ds, pix, shape):
    """Source ``img`` (1, 1, Hs, Ws) warped onto the reference by each plane of ``ds``:
    (p, 1, H, W), rounded to grey levels as the numba path's ``cv2.warpPerspective`` to uint8."""
    import torch

    H, W = shape
    dev, p = img.device, len(ds)
    Hs, Ws = img.shape[-2:]
    # (p, 3, 3), unnormalised: the third coordinate's sign is in front/behind
    M = torch.as_tensor(
        plane_homographies(ref_cam, cam, src_from_ref, ds, False),
        device=dev,
        dtype=torch.float32,
    )
    q = torch.einsum("pij,nj->pni", M, pix)  # (p, HW, 3)
    z = q[..., 2]
    front = z > 1e-9
    zs = torch.where(front, z, torch.ones_like(z))
    # source positions to 1/32 px and the samples rounded to grey levels, as the
    # numba path's cv2.warpPerspective to uint8
    gx = torch.where(front, torch.round(q[..., 0] / zs * 32) / 32, -10.0)
    gy = torch.where(front, torch.round(q[..., 1] / zs * 32) / 32, -10.0)
    sample = torch.stack(
        [gx * (2.0 / max(Ws - 1, 1)) - 1, gy * (2.0 / max(Hs - 1, 1)) - 1], -1
    ).reshape(1, p * H, W, 2)
    del q, z, zs, gx, gy, front
    warped = torch.nn.functional.grid_sample(
        img, sample, mode="bilinear", padding_mode="zeros", align_corners=True
    ).reshape(p, 1, H, W)
    return torch.round(warped)


def _plane_costs(warped, refg, zref: _ZnccRef | None):
    """The matching cost of the warped source at every plane (p, 1, H, W) and where it counts
    (the source sees the pixel, and with ZNCC its whole window)."""
    import torch

    bad = (warped < 0.5).float()
    if zref is None:
        return torch.abs(refg - warped), bad < 0.5
    win, eps = zref.win, zref.eps
    # (p, 4, H, W)
    st = _box_mean(torch.cat([warped, warped * warped, zref.r4 * warped, bad], 1), win)
    mw = st[:, 0:1]
    vw = torch.clamp(st[:, 1:2] - mw * mw, min=0)
    cov = st[:, 2:3] - zref.mr * mw
    cost = 128.0 * (1.0 - cov * zref.rs * torch.rsqrt(vw + eps))
    return cost, st[:, 3:4] < 0.5 / (win * win)


class _ArgminState:
    """The streaming argmin over the planes (``bilateral._update_argmin``), a chunk of planes
    at a time: best cost and plane, the costs of the planes before and after it, ``seen``."""

    def __init__(self, n: int, dev):
        import torch

        self.best = torch.full((n,), math.inf, device=dev)
        self.idx = torch.full((n,), -1, device=dev, dtype=torch.int32)
        self.c_prev = torch.full((n,), math.inf, device=dev)
        self.c_next = torch.full((n,), math.inf, device=dev)
        self.seen = torch.zeros((n,), device=dev, dtype=torch.bool)
        self.last = torch.full((n,), math.inf, device=dev)  # the previous chunk's last slice

    def update(self, f, k0: int) -> None:
        """Planes ``k0 .. k0 + p - 1``'s filtered slices ``f`` (p, H * W) into the state: the
        plane after the previous chunk's best is this chunk's first."""
        import torch

        p = f.shape[0]
        self.c_next = torch.where(self.idx == k0 - 1, f[0], self.c_next)
        m, am = f.min(0)
        better = m < self.best
        before = torch.where(am > 0, f.gather(0, (am - 1).clamp(min=0)[None])[0], self.last)
        before = torch.where((am == 0) & (k0 == 0), torch.full_like(before, math.inf), before)
        after = torch.where(
            am < p - 1,
            f.gather(0, (am + 1).clamp(max=p - 1)[None])[0],
            torch.full_like(m, math.inf),
        )
        self.best = torch.where(better, m, self.best)
        self.idx = torch.where(better, (am + k0).int(), self.idx)
        self.c_prev = torch.where(better, before, self.c_prev)
        self.c_next = torch.where(better, after, self.c_next)
        self.last = f[-1].clone()
