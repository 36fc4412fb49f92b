"""Joint bilateral filtering of cost slices: the exact reference and a fast bilateral grid.

Both filter a cost slice ``c`` (H, W) guided by a grayscale image ``I`` (H, W),
intensities 0..255, with a Gaussian spatial kernel (``sigma_s`` pixels) and a
Gaussian range kernel on ``|I(x) - I(y)|`` (``sigma_r`` intensity levels):

* :func:`exact_joint_bilateral` calls ``cv2.ximgproc.jointBilateralFilter``
  (window diameter ``2 ceil(3 sigma_s) + 1``). About 0.7-1.6 s per 1008x756 slice
  on this machine: the reference, far too slow for 2,560 slices a capture.
* :class:`BilateralGrid` is the bilateral grid (Chen et al. 2007, as used for
  cost-volume filtering by Richardt et al. 2010): values are splatted into a
  coarse 3D grid (cell = ``sigma_s / oversample`` pixels by ``sigma_r / oversample``
  levels), blurred there with a separable binomial kernel whose standard
  deviation is ``oversample`` cells (= ``sigma`` in image units), and sliced back
  by trilinear interpolation, normalised by the filtered weights. The guide is
  fixed for every slice of one reference view, so everything that depends on it
  (cell indices, interpolation weights, the normalisation) is computed once.
  Written with numba because the splat/slice loops are per-pixel scatter and
  gather operations that no array library does without large temporaries.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np
from numba import njit, prange

__all__ = [
    "exact_joint_bilateral",
    "BilateralGrid",
    "RangeBilateralGrid",
    "grid_geometry",
]


def exact_joint_bilateral(
    cost: np.ndarray, guide: np.ndarray, sigma_s: float, sigma_r: float
) -> np.ndarray:
    """Reference filter: ``cv2.ximgproc.jointBilateralFilter``. cost, guide (H, W) float32."""
    d = 2 * int(math.ceil(3 * sigma_s)) + 1
    return cv2.ximgproc.jointBilateralFilter(
        guide.astype(np.float32),
        cost.astype(np.float32),
        d,
        float(sigma_r),
        float(sigma_s),
        borderType=cv2.BORDER_REFLECT,
    )


@njit(nogil=True, cache=True)
def _splat(values, cell, n_cells):
    grid = np.zeros(n_cells, np.float32)
    flat_v = values.ravel()
    for p in range(flat_v.shape[0]):
        grid[cell[p]] += flat_v[p]
    return grid


@njit(parallel=True, nogil=True, cache=True, fastmath=True)
def _blur3(g, tmp, taps):
    """Separable blur of a (D, Hg, Wg) grid along all three axes, in place in ``g``.

    The grid carries ``len(taps) // 2`` zero cells of padding on every side, so
    only interior cells are computed and no bounds checks are needed."""
    D, Hg, Wg = g.shape
    r = taps.shape[0] // 2
    n = taps.shape[0]
    # along x (contiguous): g -> tmp
    for k in prange(D):
        for i in range(Hg):
            for j in range(Wg):
                tmp[k, i, j] = 0.0
            for t in range(n):
                w = taps[t]
                for j in range(r, Wg - r):
                    tmp[k, i, j] += w * g[k, i, j + t - r]
    # along y: tmp -> g
    for k in prange(D):
        for i in range(Hg):
            for j in range(Wg):
                g[k, i, j] = 0.0
        for i in range(r, Hg - r):
            for t in range(n):
                w = taps[t]
                for j in range(Wg):
                    g[k, i, j] += w * tmp[k, i + t - r, j]
    # along the range axis: g -> tmp
    for i in prange(Hg):
        for k in range(D):
            for j in range(Wg):
                tmp[k, i, j] = 0.0
        for k in range(r, D - r):
            for t in range(n):
                w = taps[t]
                for j in range(Wg):
                    tmp[k, i, j] += w * g[k + t - r, i, j]


@njit(parallel=True, nogil=True, cache=True, fastmath=True)
def _slice(grid, base, frac, strides, norm, out):
    """Trilinear slice: out[p] = norm[p] * interp(grid, corner base[p], fractions frac[p])."""
    n = out.shape[0]
    # unsigned indices: numba wraps a signed index that may be negative, a branch a gather
    # (13 % of the slice's time, measured); the grid's indices are never negative
    sz, sy = np.uint64(strides[0]), np.uint64(strides[1])
    one = np.uint64(1)
    for p in prange(n):
        b = np.uint64(base[p])
        fz, fy, fx = frac[p, 0], frac[p, 1], frac[p, 2]
        c00 = grid[b] * (1 - fx) + grid[b + one] * fx
        c01 = grid[b + sy] * (1 - fx) + grid[b + sy + one] * fx
        c10 = grid[b + sz] * (1 - fx) + grid[b + sz + one] * fx
        c11 = grid[b + sz + sy] * (1 - fx) + grid[b + sz + sy + one] * fx
        c0 = c00 * (1 - fy) + c01 * fy
        c1 = c10 * (1 - fy) + c11 * fy
        out[p] = (c0 * (1 - fz) + c1 * fz) * norm[p]


@njit(parallel=True, nogil=True, cache=True)
def _update_argmin(f, prev, k, best, best_idx, c_prev, c_next):
    """Streaming argmin over slices with the neighbours of the best slice kept. Branch-free
    (selects, every state value stored): LLVM vectorises it, 10-35 % faster than the
    conditional stores (measured, 1008 x 756, one thread); the same result."""
    n = f.shape[0]
    km1 = np.int32(k - 1)
    kk = np.int32(k)
    inf = np.float32(np.inf)
    for p in prange(n):
        v = f[p]
        b = best[p]
        bi = best_idx[p]
        cn = v if bi == km1 else c_next[p]
        better = v < b
        pv = prev[p] if k > 0 else inf
        best[p] = v if better else b
        best_idx[p] = kk if better else bi
        c_prev[p] = pv if better else c_prev[p]
        c_next[p] = inf if better else cn


class GridGeometry(NamedTuple):
    """The bilateral grid's shape for a guide (H, W): cells of ``cs`` px by ``cr`` levels,
    ``pad`` empty cells on every side, ``D`` range x ``Hg`` x ``Wg`` cells, and the binomial
    blur's ``taps`` (float32; standard deviation ``oversample`` cells)."""

    cs: float
    cr: float
    pad: int
    D: int
    Hg: int
    Wg: int
    taps: np.ndarray


def grid_geometry(
    shape: tuple[int, int], sigma_s: float, sigma_r: float, oversample: int = 1
) -> GridGeometry:
    """The grid of :class:`BilateralGrid` (and of its range-restricted and torch versions)."""
    H, W = shape
    q = int(oversample)
    cs, cr = sigma_s / q, sigma_r / q
    pad = 2 * q * q + 1  # blur radius (binomial of 4 q^2 taps) + 1 for the trilinear corner
    n = 4 * q * q  # binomial of n + 1 taps: variance n / 4 = q^2 cells
    taps = np.array([math.comb(n, i) for i in range(n + 1)], np.float64)
    return GridGeometry(
        cs,
        cr,
        pad,
        int(math.ceil(255.0 / cr)) + 1 + 2 * pad,
        int(math.ceil((H - 1) / cs)) + 1 + 2 * pad,
        int(math.ceil((W - 1) / cs)) + 1 + 2 * pad,
        (taps / taps.sum()).astype(np.float32),
    )


def guide_coords(guide: np.ndarray, cs: float, cr: float, pad: int) -> tuple:
    """Each pixel's continuous grid position (range, y, x), (H, W) float64 each, in cells
    of ``cs`` px by ``cr`` levels with ``pad`` empty cells before the first."""
    H, W = guide.shape
    ys, xs = np.mgrid[0:H, 0:W]
    return guide.astype(np.float64) / cr + pad, ys / cs + pad, xs / cs + pad


class BilateralGrid:
    """Fast joint bilateral filter for many slices sharing one guide (see module doc).

    guide (H, W) intensities 0..255; ``sigma_s`` px, ``sigma_r`` levels;
    ``oversample`` cells per sigma (1 = cells of one sigma; 2 = finer, more exact).
    """

    def __init__(self, guide: np.ndarray, sigma_s: float, sigma_r: float, oversample: int = 1):
        H, W = guide.shape
        self.shape = (H, W)
        cs, cr, pad, D, Hg, Wg, self.taps = grid_geometry((H, W), sigma_s, sigma_r, oversample)
        self.dims = (D, Hg, Wg)
        gz, gy, gx = guide_coords(guide, cs, cr, pad)
        # nearest-cell splat
        self.cell = (
            (np.rint(gz).astype(np.int64) * Hg + np.rint(gy).astype(np.int64)) * Wg
            + np.rint(gx).astype(np.int64)
        ).ravel()
        # trilinear slice: the lower corner and the fractions
        z0, y0, x0 = np.floor(gz), np.floor(gy), np.floor(gx)
        self.frac = np.stack([(gz - z0).ravel(), (gy - y0).ravel(), (gx - x0).ravel()], -1).astype(
            np.float32
        )
        self.base = (
            ((z0.astype(np.int64) * Hg + y0.astype(np.int64)) * Wg + x0.astype(np.int64))
            .ravel()
            .astype(np.int32)
        )
        self.strides = np.array([Hg * Wg, Wg], np.int64)
        self._tmp = np.empty(self.dims, np.float32)
        ones = np.ones(H * W, np.float32)
        wgt = self._filter_grid(ones)
        raw = np.empty(H * W, np.float32)
        _slice(wgt, self.base, self.frac, self.strides, np.ones(H * W, np.float32), raw)
        self.norm = (1.0 / np.maximum(raw, 1e-12)).astype(np.float32)

    def _filter_grid(self, values: np.ndarray) -> np.ndarray:
        g = _splat(values.astype(np.float32), self.cell, int(np.prod(self.dims))).reshape(self.dims)
        _blur3(g, self._tmp, self.taps)
        return self._tmp.ravel()

    def filter(self, cost: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Filtered slice (H, W) float32, into ``out`` (H, W) float32 C-contiguous if given
        (the sweep alternates two buffers: a fresh 3 MB array a slice is a page fault every
        4 KB, and concurrent faults serialise the view threads)."""
        flat = np.empty(cost.size, np.float32) if out is None else out.reshape(-1)
        _slice(self._filter_grid(cost), self.base, self.frac, self.strides, self.norm, flat)
        return flat.reshape(self.shape)


def update_argmin(f: np.ndarray, prev: np.ndarray, k: int, state: dict) -> None:
    """Fold filtered slice ``f`` (flat) of plane ``k`` into the running argmin ``state``."""
    _update_argmin(
        f.ravel(), prev.ravel(), k, state["best"], state["idx"], state["prev"], state["next"]
    )


@njit(nogil=True, cache=True)
def _hull(lo, hi, r, axis):
    """Per cell, the hull of the ranges [lo, hi] over the cells within ``r`` along ``axis``
    (0 = y, 1 = x) of a (Hg, Wg) grid: the support of a blur of radius r along that axis."""
    Hg, Wg = lo.shape
    olo = np.full((Hg, Wg), np.iinfo(np.int32).max, np.int32)
    ohi = np.full((Hg, Wg), -1, np.int32)
    for i in range(Hg):
        for j in range(Wg):
            for t in range(-r, r + 1):
                ii, jj = (i + t, j) if axis == 0 else (i, j + t)
                if 0 <= ii < Hg and 0 <= jj < Wg and hi[ii, jj] >= lo[ii, jj]:
                    olo[i, j] = min(olo[i, j], lo[ii, jj])
                    ohi[i, j] = max(ohi[i, j], hi[ii, jj])
    return olo, ohi


@njit(parallel=True, nogil=True, cache=True, fastmath=True)
def _range_filter(values, cell, sx_lo, sx_hi, sy_lo, sy_hi, nd_lo, nd_hi, taps, g, t1, t2):
    """Splat, blur along x, y and z, each pass only over the range cells of each (y, x) grid
    column where its result can be non-zero (the last pass: where the slice reads it); grids
    (Hg, Wg, D) z-contiguous, zero outside those fixed ranges. The result is left in ``g``."""
    Hg, Wg, D = g.shape
    r = taps.shape[0] // 2
    n = taps.shape[0]
    # g holds the last slice's result on the slice's ranges, which hold the splat's cells
    for i in prange(Hg):
        for j in range(Wg):
            for z in range(nd_lo[i, j], nd_hi[i, j] + 1):
                g[i, j, z] = 0.0
    flat = g.ravel()
    v = values.ravel()
    for p in range(v.shape[0]):
        flat[cell[p]] += v[p]
    for i in prange(Hg):
        for j in range(r, Wg - r):
            for z in range(sx_lo[i, j], sx_hi[i, j] + 1):
                s = 0.0
                for t in range(n):
                    s += taps[t] * g[i, j + t - r, z]
                t1[i, j, z] = s
    for i in prange(r, Hg - r):
        for j in range(Wg):
            for z in range(sy_lo[i, j], sy_hi[i, j] + 1):
                s = 0.0
                for t in range(n):
                    s += taps[t] * t1[i + t - r, j, z]
                t2[i, j, z] = s
    for i in prange(Hg):
        for j in range(Wg):
            for z in range(nd_lo[i, j], nd_hi[i, j] + 1):
                s = 0.0
                for t in range(n):
                    s += taps[t] * t2[i, j, z + t - r]
                g[i, j, z] = s


class RangeBilateralGrid(BilateralGrid):
    """:class:`BilateralGrid` computed only where it matters: the same splat, blur and slice,
    but each blur pass runs over the range-axis cells of each spatial cell where its result
    can be non-zero (the last pass: where the slice reads it). The guide fixes those ranges
    for every slice; on a `paper` capture they are 7-25 % of the grid's cells. The grid is
    stored (y, x, range), range-contiguous. The same result as :class:`BilateralGrid` to float
    rounding (tested); measured 1.7-2.2x faster a slice (1008 x 756, this 2-core machine).
    Batching 8 slices through it (the slices innermost) was measured too: no faster."""

    def __init__(self, guide: np.ndarray, sigma_s: float, sigma_r: float, oversample: int = 1):
        H, W = guide.shape
        self.shape = (H, W)
        cs, cr, pad, D, Hg, Wg, self.taps = grid_geometry((H, W), sigma_s, sigma_r, oversample)
        self.dims = (Hg, Wg, D)
        gz, gy, gx = guide_coords(guide, cs, cr, pad)
        cz, cy, cx = (np.rint(a).astype(np.int64).ravel() for a in (gz, gy, gx))
        self.cell = (cy * Wg + cx) * D + cz
        z0, y0, x0 = (np.floor(a).astype(np.int64).ravel() for a in (gz, gy, gx))
        # _slice's corners: +1 (contiguous, here the range axis) with frac[:, 2],
        # strides[1] with frac[:, 1] and strides[0] with frac[:, 0]: (y, x, z) -> (fy, fx, fz)
        self.frac = np.stack([(gy.ravel() - y0), (gx.ravel() - x0), (gz.ravel() - z0)], -1).astype(
            np.float32
        )
        self.strides = np.array([Wg * D, D], np.int64)
        self.base = ((y0 * Wg + x0) * D + z0).astype(np.int32)
        r = len(self.taps) // 2
        big = np.iinfo(np.int32).max

        def ranges(keys, lo_vals, hi_vals):
            lo = np.full(Hg * Wg, big, np.int64)
            hi = np.full(Hg * Wg, -1, np.int64)
            for k, a, b in zip(keys, lo_vals, hi_vals, strict=True):
                np.minimum.at(lo, k, a)
                np.maximum.at(hi, k, b)
            return lo.reshape(Hg, Wg).astype(np.int32), hi.reshape(Hg, Wg).astype(np.int32)

        self.occ = ranges([cy * Wg + cx], [cz], [cz])
        self.sxr = _hull(*self.occ, r, 1)
        self.syr = _hull(*self.sxr, r, 0)
        # the cells the trilinear slice reads: (z0 | z0 + 1) at (y0 | y0 + 1, x0 | x0 + 1)
        corners = [(y0 + dy) * Wg + (x0 + dx) for dy in (0, 1) for dx in (0, 1)]
        self.need = ranges(corners, [z0] * 4, [z0 + 1] * 4)
        # np.zeros maps pages lazily: only the cells in the ranges ever become resident
        self._g, self._t1, self._t2 = (np.zeros(self.dims, np.float32) for _ in range(3))
        ones = np.ones(H * W, np.float32)
        raw = np.empty(H * W, np.float32)
        _slice(self._filter_grid(ones), self.base, self.frac, self.strides, ones, raw)
        self.norm = (1.0 / np.maximum(raw, 1e-12)).astype(np.float32)

    def _filter_grid(self, values: np.ndarray) -> np.ndarray:
        _range_filter(
            np.ascontiguousarray(values, np.float32),
            self.cell,
            *self.sxr,
            *self.syr,
            *self.need,
            self.taps,
            self._g,
            self._t1,
            self._t2,
        )
        return self._g.ravel()

    def cell_fraction(self) -> float:
        """The fraction of the grid's cells that the last blur pass computes."""
        lo, hi = self.need
        return float(np.clip(hi - lo + 1, 0, None).sum() / np.prod(self.dims))
