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
    "RowBilateralGrid",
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


@njit(nogil=True, cache=True, fastmath=True)
def _row_filter(
    values, cell, cys, Hg, taps, src, ring, ty, orow, blend, y0s, fys, fxs, D, cz, fz, norm, out
):
    """Splat, blur and slice of one slice, a grid row at a time (:class:`RowBilateralGrid`).

    The splat is pipelined too: the image rows whose nearest cell row (cys, per image row) is
    the next to blur are splatted into ``src`` (Wg * D,), all zero on entry and on return, at
    ``cell`` (uint32 per pixel: cell column times D plus range cell). ring (n, Wg * D): the
    last n x-blurred rows; ty (Wg * D + 2 r): one y-blurred row with r zeros either side; orow
    (2, Wg * D): the last two final rows; blend (Wg * D,). Per image row: y0s (the slice's
    lower cell row), fys; per image column: fxs; per pixel: cz (uint32: the slice's lower
    corner in a row), fz, norm. values, out (H * W,) float32. Nothing it touches is larger
    than a few grid rows: no 10 MB grid to stream through memory a slice."""
    L = src.shape[0]
    r = taps.shape[0] // 2
    n = taps.shape[0]
    H = y0s.shape[0]
    W = fxs.shape[0]
    ys = 0  # the next image row to splat
    tyc = ty[r : r + L]
    y = 0  # the next image row to slice
    d = np.uint64(D)
    one = np.uint64(1)
    f1 = np.float32(1)
    for i in range(-r, Hg):
        ia = i + r
        if ia < Hg:
            # splat the image rows nearest to cell row ia, then its x blur: taps over the
            # neighbouring columns, D cells apart, as shifts of the flat row (the padding
            # columns are empty: no shift carries data across the row's ends); then the
            # splat row is cleared for the next
            while ys < H and cys[ys] == ia:
                vr = values[ys * W : (ys + 1) * W]
                cr = cell[ys * W : (ys + 1) * W]
                for x in range(W):
                    src[np.uint64(cr[x])] += vr[x]
                ys += 1
            dst = ring[ia % n]
            if n == 5 and L > 4 * D:  # the default: one fused pass, 5 loads a store
                # (the 2 edge columns a side stay zero: only padding columns are left out)
                m = L - 4 * D
                a0 = src[0:m]
                a1 = src[D : D + m]
                a2 = src[2 * D : 2 * D + m]
                a3 = src[3 * D : 3 * D + m]
                a4 = src[4 * D : 4 * D + m]
                dd = dst[2 * D : 2 * D + m]
                w0, w1, w2, w3, w4 = taps[0], taps[1], taps[2], taps[3], taps[4]
                for q in range(m):
                    dd[q] = w0 * a0[q] + w1 * a1[q] + w2 * a2[q] + w3 * a3[q] + w4 * a4[q]
            else:
                w = taps[r]
                for q in range(L):
                    dst[q] = w * src[q]
                for t in range(n):
                    if t != r:
                        w = taps[t]
                        off = (t - r) * D
                        lo = max(0, -off)
                        hi = min(L, L - off)
                        d1 = dst[lo:hi]
                        s1 = src[lo + off : hi + off]
                        for q in range(hi - lo):
                            d1[q] += w * s1[q]
            for q in range(L):
                src[q] = 0.0
        if i < 0:
            continue
        # y blur of row i over the ring (rows outside the grid are zero), then the range
        # blur: shifts of one cell along the flat row (the range padding is empty too)
        t0 = max(0, r - i)
        t1 = min(n, Hg - i + r)
        o = orow[i % 2]
        if n == 5 and t0 == 0 and t1 == 5:  # fused: 5 loads a store
            w0, w1, w2, w3, w4 = taps[0], taps[1], taps[2], taps[3], taps[4]
            b0 = ring[(i - 2) % n]
            b1 = ring[(i - 1) % n]
            b2 = ring[i % n]
            b3 = ring[(i + 1) % n]
            b4 = ring[(i + 2) % n]
            for q in range(L):
                tyc[q] = w0 * b0[q] + w1 * b1[q] + w2 * b2[q] + w3 * b3[q] + w4 * b4[q]
        else:
            w = taps[t0]
            s1 = ring[(i + t0 - r) % n]
            for q in range(L):
                tyc[q] = w * s1[q]
            for t in range(t0 + 1, t1):
                w = taps[t]
                s1 = ring[(i + t - r) % n]
                for q in range(L):
                    tyc[q] += w * s1[q]
        if n == 5:
            w0, w1, w2, w3, w4 = taps[0], taps[1], taps[2], taps[3], taps[4]
            e0 = ty[0:L]
            e1 = ty[1 : 1 + L]
            e2 = ty[2 : 2 + L]
            e3 = ty[3 : 3 + L]
            e4 = ty[4 : 4 + L]
            for q in range(L):
                o[q] = w0 * e0[q] + w1 * e1[q] + w2 * e2[q] + w3 * e3[q] + w4 * e4[q]
        else:
            w = taps[0]
            for q in range(L):
                o[q] = w * ty[q]
            for t in range(1, n):
                w = taps[t]
                s1 = ty[t : t + L]
                for q in range(L):
                    o[q] += w * s1[q]
        if i == 0:
            continue
        # rows i - 1 and i are final: slice the image rows whose upper cell row is i - 1,
        # each from the two rows blended at its fy (one dense pass: 4 gathers a pixel, not 8)
        a = orow[(i - 1) % 2]
        while y < H and y0s[y] == i - 1:
            fy = fys[y]
            gy = f1 - fy
            for q in range(L):
                blend[q] = a[q] * gy + o[q] * fy
            # 1-D views indexed by the bare loop counter (no negative-index branch)
            zr = cz[y * W : (y + 1) * W]
            fr = fz[y * W : (y + 1) * W]
            nr = norm[y * W : (y + 1) * W]
            orr = out[y * W : (y + 1) * W]
            for x in range(W):
                c = np.uint64(zr[x])
                fx = fxs[x]
                f = fr[x]
                c0 = blend[c] * (f1 - f) + blend[c + one] * f
                c1 = blend[c + d] * (f1 - f) + blend[c + d + one] * f
                orr[x] = (c0 * (f1 - fx) + c1 * fx) * nr[x]
            y += 1


class RowBilateralGrid:
    """:class:`BilateralGrid` computed a grid row at a time: the same splat, binomial blur and
    trilinear slice (the same result to float rounding, tested) in one pass down the grid's
    rows that keeps what it touches in the core's cache: the x blur of row i + r, the y blur
    of row i over the last 2 r + 1 of those, the range blur (the grid is stored (y, x, range),
    range contiguous) and the slice of the image rows whose cells lie in rows i - 1 and i.
    Every blur is a dense shifted sum over a whole row, vectorised. Measured on a 1008 x 756
    view, one thread: 4.5 ms a slice against 10.2 ms for the range-restricted grid it
    replaced (each of whose passes ran over the 2-6 used range cells of each spatial cell,
    bound by that loop's overhead). One thread a slice: the sweep runs several views at once
    (``mvs.view_threads``)."""

    def __init__(self, guide: np.ndarray, sigma_s: float, sigma_r: float, oversample: int = 1):
        H, W = guide.shape
        self.shape = (H, W)
        cs, cr, pad, D, Hg, Wg, self.taps = grid_geometry((H, W), sigma_s, sigma_r, oversample)
        self.dims = (Hg, Wg, D)
        gz, gy, gx = guide_coords(guide, cs, cr, pad)
        cz, cx = (np.rint(a).astype(np.int64).ravel() for a in (gz, gx))
        # the splat's cell in its row (unsigned: numba wraps a signed index that may be
        # negative, a branch a scatter) and each image row's nearest cell row
        self.cell = (cx * D + cz).astype(np.uint32)
        self.cys = np.rint(gy[:, 0]).astype(np.int64)
        y, x = gy[:, 0], gx[0, :]
        self.y0s = np.floor(y).astype(np.int64)
        self.fys = (y - self.y0s).astype(np.float32)
        x0 = np.floor(x).astype(np.int64)
        self.fxs = (x - x0).astype(np.float32)
        z0 = np.floor(gz)
        self.cz = (x0[None, :] * D + z0.astype(np.int64)).astype(np.uint32).ravel()
        self.fz = (gz - z0).astype(np.float32).ravel()
        r = len(self.taps) // 2
        L = Wg * D
        self._src = np.zeros(L, np.float32)
        self._ring = np.zeros((len(self.taps), L), np.float32)
        self._ty = np.zeros(L + 2 * r, np.float32)
        self._orow = np.zeros((2, L), np.float32)
        self._blend = np.zeros(L, np.float32)
        ones = np.ones(H * W, np.float32)
        raw = np.empty(H * W, np.float32)
        self._run(ones, ones, raw)
        self.norm = (1.0 / np.maximum(raw, 1e-12)).astype(np.float32)

    def _run(self, values: np.ndarray, norm: np.ndarray, out: np.ndarray) -> None:
        _row_filter(
            values,
            self.cell,
            self.cys,
            self.dims[0],
            self.taps,
            self._src,
            self._ring,
            self._ty,
            self._orow,
            self._blend,
            self.y0s,
            self.fys,
            self.fxs,
            self.dims[2],
            self.cz,
            self.fz,
            norm,
            out,
        )

    def filter(self, cost: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Filtered slice (H, W) float32, into ``out`` (H, W) float32 C-contiguous if given (the
        sweep alternates two buffers: a fresh 3 MB array a slice is a page fault every 4 KB)."""
        flat = np.empty(cost.size, np.float32) if out is None else out.reshape(-1)
        self._run(np.ascontiguousarray(cost, np.float32).reshape(-1), self.norm, flat)
        return flat.reshape(self.shape)
