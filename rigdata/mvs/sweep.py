"""The plane sweep of one reference view (paper supplement A.2; see :mod:`rigdata.stages.mvs`
for the method and its settings), and the scheduling of many views on threads.

For each of ``num_planes`` fronto-parallel planes uniform in inverse depth, every source view
is warped onto the reference by the plane's homography (only over the reference pixels that
see it: :func:`rigdata.geometry.planesweep.source_footprint`), costed (SAD or ZNCC), the costs
aggregated over the sources that see a pixel (the mean, or the mean of the best fraction:
Kang, Szeliski & Chai, CVPR 2001; with ``mvs.shiftable_window`` the lowest over the windows
that contain the pixel), the slice filtered by the bilateral grid guided by the
reference, and the streaming argmin updated; no cost volume is held. The steps are the
methods of :class:`_Sweep`, one plane at a time.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np

from rigdata.checks import Backend
from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.geometry.planesweep import (
    index_to_depth,
    inverse_depth_planes,
    plane_homographies,
    source_footprint,
)
from rigdata.mvs.bilateral import (
    BilateralGrid,
    RowBilateralGrid,
    exact_joint_bilateral,
    update_argmin,
)
from rigdata.mvs.options import CostFilter, MatchCost, SweepSettings
from rigdata.mvs.sad import (
    accumulate_sad,
    best_fraction_cost,
    mean_cost,
    store_abs_diff,
    update_local_minima,
)
from rigdata.mvs.sgm import SgmVolume
from rigdata.mvs.zncc import (
    ZnccReference,
    shiftable_min,
    zncc_accumulate,
    zncc_box_accumulate,
    zncc_cost,
)

__all__ = ["sweep_view", "sweep_work", "sweep_views", "scaled_window"]

Source = tuple[np.ndarray, PinholeCamera, Pose]


def scaled_window(cfg, upsampling: float):
    """``cfg`` with ``zncc_window`` in the MVS grid's pixels: the configured window is in the
    image's own pixels, so where the MVS size upsamples the image (``upsampling`` = MVS width /
    image width > 1) the window grows with it (the nearest odd size) and still covers the same
    texture; downsampled or native images keep it. Measured on a ``small`` capture (448 x 336
    images, 2.25x upsampled): the 5 px window gave coverage 0.22, the scaled 11 px one 0.40,
    both 99 % within one plane."""
    if cfg.cost != MatchCost.ZNCC or upsampling <= 1.0:
        return cfg
    w = max(cfg.zncc_window, 2 * int(round((cfg.zncc_window * upsampling - 1) / 2)) + 1)
    return dataclasses.replace(cfg, zncc_window=w)


def sweep_view(
    ref: np.ndarray,
    ref_cam: PinholeCamera,
    ref_pose: Pose,
    sources: list[Source],
    cfg: SweepSettings,
    slice_hook=None,
    extras: dict | None = None,
    sgm_guide: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane sweep for one reference view.

    ref (H, W) uint8 gray; sources: (gray, camera, cam_from_world) each.
    ``slice_hook(k, filtered_slice)`` is called per plane (benchmarks, tests); the slice is
    a buffer the sweep reuses two planes later: copy it to keep it.
    Returns depth (H, W) float32 m (0 = seen by no other view), best filtered cost
    (H, W) float32, fractional plane index (H, W) float32. With ``cfg.distinctiveness`` and an
    ``extras`` dict, ``extras["distinct"]`` is the (H, W) float32 distinctiveness (0..1);
    ``extras["timings"]`` the seconds of each phase summed over the planes. ``sgm_guide`` (H, W,
    C) float32: the image whose steps lower the semi-global aggregation's P2 (the reference's
    colours; default the grey reference).
    """
    H, W = ref.shape
    if cfg.backend == Backend.TORCH:
        from rigdata.mvs.torch_sweep import sweep_view_torch

        vol = _sgm_volume(cfg, ref.astype(np.float32), sgm_guide)
        best, idx, c_prev, c_next, seen = sweep_view_torch(
            ref, ref_cam, ref_pose, sources, cfg, extras, volume=vol
        )
        if vol is not None:  # the aggregation on the CPU
            return _sgm_finish(cfg, vol, seen.reshape(H, W), (H, W), extras)
        return _finish(cfg, best, idx, c_prev, c_next, seen.reshape(H, W), (H, W))
    sw = _Sweep(ref, ref_cam, ref_pose, sources, cfg, sgm_guide)
    for k in range(len(sw.depths)):
        for v in range(len(sw.rel)):
            sw.cost_of_source(k, v)
        f = sw.filter(k, sw.aggregate())
        if slice_hook is not None:
            slice_hook(k, f)
        sw.argmin(k, f)
    if extras is not None:
        extras["timings"] = sw.tm
    st = sw.state
    if sw.sgm is not None:
        depth, best, idx = _sgm_finish(cfg, sw.sgm, sw.seen, (H, W), {"timings": sw.tm})
        sw.sgm = None  # the volume's memory back before the next view
    else:
        depth, best, idx = _finish(
            cfg, st["best"], st["idx"], st["prev"], st["next"], sw.seen, (H, W)
        )
    if cfg.distinctiveness and extras is not None:
        extras["distinct"] = sw.distinctiveness()
    return depth, best, idx


class _Sweep:
    """The state of one reference view's streaming sweep: buffers reused across planes, the
    running argmin, the local minima (``distinctiveness``) and the per-phase timings."""

    def __init__(self, ref, ref_cam, ref_pose, sources, cfg: SweepSettings, sgm_guide=None):
        H, W = ref.shape
        self.cfg, self.ref, self.shape = cfg, ref, (H, W)
        self.depths = inverse_depth_planes(cfg.num_planes, cfg.near_m, cfg.far_m)
        self.guide = ref.astype(np.float32)
        self.fast = fast = cfg.backend == Backend.NUMBA
        self.grid = (
            (RowBilateralGrid if fast else BilateralGrid)(
                self.guide, cfg.sigma_spatial, cfg.sigma_range, cfg.grid_oversample
            )
            if cfg.filter == CostFilter.FAST
            else None
        )
        self.acc = np.zeros((H, W), np.float32)
        self.cnt = np.zeros((H, W), np.int32)
        self.seen = np.zeros((H, W), np.bool_)
        self.cost = np.empty((H, W), np.float32)
        self.shifted = np.empty((H, W), np.float32) if cfg.shiftable_window else None
        n = H * W
        self.state = {
            "best": np.full(n, np.inf, np.float32),
            "idx": np.full(n, -1, np.int32),
            "prev": np.full(n, np.inf, np.float32),
            "next": np.full(n, np.inf, np.float32),
        }
        self.prev = np.full((H, W), np.inf, np.float32)
        # the fast path's reused buffers: the warped box and two filtered slices (this one and
        # the previous plane's); fresh arrays each call cost a page fault every 4 KB, and the
        # faults of concurrent view threads serialise on the process's memory map
        self.warp_buf = np.empty(H * W, np.uint8)
        self.f_bufs = (np.empty((H, W), np.float32), np.empty((H, W), np.float32))
        self.rel = [(img, cam, pose @ ref_pose.inverse()) for img, cam, pose in sources]
        self.homs = [
            plane_homographies(ref_cam, cam, rp, self.depths, normalize=not fast)
            for _, cam, rp in self.rel
        ]
        self.zncc = cfg.cost == MatchCost.ZNCC
        self.robust = cfg.best_views_fraction < 1  # per-view costs kept: aggregated per pixel
        self.buf = np.empty((len(self.rel), H, W), np.float32) if self.robust else None
        self.zref = ZnccReference(self.guide, cfg.zncc_window, cfg.zncc_eps) if self.zncc else None
        if cfg.distinctiveness:
            self.prev2 = np.full(n, np.inf, np.float32)
            self.m1 = np.full(n, np.inf, np.float32)
            self.m2 = np.full(n, np.inf, np.float32)
        # seconds per phase, summed over the planes (the profile in mvs/stage.json's stats)
        self.tm = dict.fromkeys(("warp", "cost", "aggregate", "filter", "argmin"), 0.0)
        # the footprint's margin: the ZNCC window, and one pixel of bilinear blending at the edge
        self.margin = (cfg.zncc_window // 2 if self.zncc else 0) + 2
        self.full = (0, 0, W, H)
        # semi-global aggregation (mvs.sgm_paths > 0): every filtered slice is also kept
        self.sgm = _sgm_volume(cfg, self.guide, sgm_guide)

    def _warp(self, k: int, v: int):
        """Source ``v`` warped onto the reference by plane ``k``'s homography, over the box of
        reference pixels that see it: ``(box, warped)``, or None when none does."""
        img = self.rel[v][0]
        H, W = self.shape
        Hm = self.homs[v][k]
        box = self.full
        if self.fast:
            # only the reference pixels that see the source view at this plane are warped
            # and costed (on average 43 % of them on a `paper` capture); the costs are the
            # same as over the whole frame (planesweep.source_footprint)
            box = source_footprint(Hm, (W, H), (img.shape[1], img.shape[0]), self.margin)
            if box is None:
                return None
        x0, y0, x1, y1 = box
        if box != self.full:
            Hm = Hm @ np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
        dst = (
            self.warp_buf[: (y1 - y0) * (x1 - x0)].reshape(y1 - y0, x1 - x0) if self.fast else None
        )
        warped = cv2.warpPerspective(
            img,
            Hm,
            (x1 - x0, y1 - y0),
            dst=dst,
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        return box, warped

    def cost_of_source(self, k: int, v: int) -> None:
        """Plane ``k``'s matching cost against source ``v``: summed into the running mean, or
        stored per view (``best_views_fraction`` < 1)."""
        clock = time.perf_counter
        t0 = clock()
        out = self._warp(k, v)
        if out is None:
            if self.robust:
                self.buf[v].fill(np.inf)
            self.tm["warp"] += clock() - t0
            return
        box, warped = out
        t1 = clock()
        self.tm["warp"] += t1 - t0
        x0, y0, x1, y1 = box
        sl = (slice(y0, y1), slice(x0, x1))
        if self.robust and box != self.full:
            self.buf[v].fill(np.inf)
        if self.zncc and self.robust:
            zncc_cost(self.zref, warped, self.buf[v][sl], box)
        elif self.zncc and self.fast:
            zncc_box_accumulate(self.zref, warped, box, self.acc, self.cnt)
        elif self.zncc:  # the reference backend: whole frame
            zncc_accumulate(self.zref, warped, self.acc, self.cnt)
        elif self.robust:
            store_abs_diff(self.ref[sl], warped, v, self.buf[(slice(None), *sl)])
        else:
            accumulate_sad(self.ref[sl], warped, self.acc[sl], self.cnt[sl])
        self.tm["cost"] += clock() - t1

    def aggregate(self) -> np.ndarray:
        """The plane's cost slice (H, W) from the sources' costs; ``seen`` where enough
        sources see the pixel (``min_views``), ``invalid_cost`` elsewhere."""
        cfg = self.cfg
        t0 = time.perf_counter()
        need = max(1, min(cfg.min_views, len(self.rel)))
        if self.robust:
            best_fraction_cost(
                self.buf,
                len(self.rel),
                cfg.best_views_fraction,
                np.float32(cfg.invalid_cost),
                self.cost,
                self.seen,
                need,
            )
        else:
            mean_cost(self.acc, self.cnt, np.float32(cfg.invalid_cost), self.cost, self.seen, need)
        out = self.cost
        if cfg.shiftable_window:
            out = shiftable_min(self.cost, cfg.zncc_window, cfg.invalid_cost, self.shifted)
        self.tm["aggregate"] += time.perf_counter() - t0
        return out

    def filter(self, k: int, cost: np.ndarray) -> np.ndarray:
        """The slice filtered as ``cfg.filter`` says (the grid writes into a reused buffer)."""
        cfg = self.cfg
        t1 = time.perf_counter()
        if cfg.filter == CostFilter.FAST:
            f = self.grid.filter(cost, out=self.f_bufs[k % 2] if self.fast else None)
        elif cfg.filter == CostFilter.EXACT:
            f = exact_joint_bilateral(cost, self.guide, cfg.sigma_spatial, cfg.sigma_range)
        else:
            f = cost.copy()
        self.tm["filter"] += time.perf_counter() - t1
        return f

    def argmin(self, k: int, f: np.ndarray) -> None:
        """The streaming argmin (and the local minima) updated with plane ``k``'s slice."""
        t0 = time.perf_counter()
        update_argmin(f, self.prev, k, self.state)
        if self.sgm is not None:
            self.sgm.put(k, f)
        if self.cfg.distinctiveness:
            ff = np.ascontiguousarray(f, np.float32).ravel()
            update_local_minima(ff, self.prev.ravel(), self.prev2, self.m1, self.m2)
            self.prev2 = self.prev.ravel().copy()
        self.prev = f
        self.tm["argmin"] += time.perf_counter() - t0

    def distinctiveness(self) -> np.ndarray:
        """``1 - m1 / m2`` of the two smallest local minima of each pixel's filtered cost
        curve (Hu & Mordohai's peak ratio), (H, W) float32 in 0..1; 0 where nothing was seen."""
        H, W = self.shape
        n = H * W
        update_local_minima(
            np.full(n, np.inf, np.float32),
            np.ascontiguousarray(self.prev, np.float32).ravel(),
            self.prev2,
            self.m1,
            self.m2,
        )
        m1, m2 = self.m1, self.m2
        with np.errstate(invalid="ignore", divide="ignore"):
            dist = np.where(np.isfinite(m2) & (m2 > 0), 1 - m1 / np.where(m2 > 0, m2, 1), 1.0)
        dist = np.clip(np.nan_to_num(dist, nan=0.0), 0, 1).astype(np.float32).reshape(H, W)
        dist[~self.seen] = 0.0
        return dist


def _sgm_volume(cfg: SweepSettings, guide: np.ndarray, sgm_guide) -> SgmVolume | None:
    """The semi-global aggregation's volume for one view (None with ``sgm_paths`` = 0)."""
    if not cfg.sgm_paths:
        return None
    return SgmVolume(
        guide if sgm_guide is None else sgm_guide,
        cfg.num_planes,
        cfg.sgm_p1,
        cfg.sgm_p2,
        cfg.sgm_grad,
        cfg.sgm_paths,
    )


def _sgm_finish(cfg: SweepSettings, vol: SgmVolume, seen, shape, extras: dict | None) -> tuple:
    """:func:`_finish` of the aggregated costs: the plane (and the sub-plane parabola) from the
    summed path costs; the best cost returned is the filtered cost at that plane."""
    H, W = shape
    t0 = time.perf_counter()
    cost, idx, smin, sprev, snext = vol.solve()
    if extras is not None and "timings" in extras:
        extras["timings"]["sgm"] = extras["timings"].get("sgm", 0.0) + time.perf_counter() - t0
    depth, _, fidx = _finish(cfg, smin, idx, sprev, snext, seen, (H, W))
    return depth, cost.reshape(H, W), fidx


def _finish(cfg: SweepSettings, best, idx, c0, c2, seen, shape) -> tuple:
    """The sweep's outputs from its streaming argmin (flat arrays): depth (H, W) float32 m
    (0 where no plane was seen by enough views), the best cost and the fractional plane;
    with ``mvs.subplane``, a parabola through the best cost and its neighbours."""
    H, W = shape
    c1 = best
    idx = idx.astype(np.float32)
    if cfg.subplane:
        ok = np.isfinite(c0) & np.isfinite(c2)
        with np.errstate(invalid="ignore", divide="ignore"):
            den = c0 - 2 * c1 + c2
            off = np.where(
                ok & (den > 1e-6), 0.5 * (c0 - c2) / np.where(ok & (den > 1e-6), den, 1), 0.0
            )
        idx = idx + np.clip(off, -0.5, 0.5).astype(np.float32)
    depth = (
        index_to_depth(idx, cfg.near_m, cfg.far_m, cfg.num_planes).astype(np.float32).reshape(H, W)
    )
    depth[~seen] = 0.0
    return depth, best.reshape(H, W), idx.reshape(H, W)


def sweep_work(
    ref_cam: PinholeCamera,
    ref_pose: Pose,
    sources: list[Source],
    cfg: SweepSettings,
    every: int = 16,
) -> float:
    """A view's sweep work, estimated: the reference pixels warped and costed (the sources'
    footprint boxes) summed over every ``every``-th plane. The views are swept longest first
    (:func:`sweep_views`): on a `paper` capture a tele's sweep took 7.3-8.7 s and a wide's 5.9-7.1 s,
    and in view order the last tele ran alone for 8 s at the end."""
    depths = inverse_depth_planes(cfg.num_planes, cfg.near_m, cfg.far_m)[::every]
    W, H = ref_cam.width, ref_cam.height
    total = 0.0
    for img, cam, pose in sources:
        for Hm in plane_homographies(ref_cam, cam, pose @ ref_pose.inverse(), depths, False):
            box = source_footprint(Hm, (W, H), (img.shape[1], img.shape[0]), 0)
            if box is not None:
                total += (box[2] - box[0]) * (box[3] - box[1])
    return total


def sweep_views(views, sweep, config: SweepSettings, work: list[float] | None = None):
    """``(view, sweep(view))`` in view order. The numba backend sweeps as many reference
    views at once as numba has threads (the runner sets them per worker), each on one thread:
    the kernels release the GIL, so the threads run on all cores with none of the per-kernel
    fork/join of a parallel loop (2,304 small parallel regions a view) nor its serial parts
    (the grid's splat, the footprints). The results are the same as one at a time. With
    ``work`` (an estimate per view, :func:`sweep_work`) the views start longest first, so
    that no long sweep is left to run alone at the end."""
    import numba

    n = config.view_threads or numba.get_num_threads()
    n = min(n, numba.get_num_threads()) if config.backend == Backend.NUMBA else 1
    if n <= 1 or len(views) < 2:
        for v in views:
            yield v, sweep(v)
        return
    from concurrent.futures import ThreadPoolExecutor

    def one(v):
        numba.set_num_threads(1)  # thread-local: this sweep's kernels run on its own thread
        return sweep(v)

    order = list(range(len(views)))
    if work is not None:
        order.sort(key=lambda i: -work[i])
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with ThreadPoolExecutor(max_workers=min(n, len(views))) as pool:
            futures = {i: pool.submit(one, views[i]) for i in order}
            for i, v in enumerate(views):
                yield v, futures[i].result()
    finally:
        cv2.setNumThreads(cv_threads)
