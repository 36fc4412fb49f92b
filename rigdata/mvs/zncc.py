"""Zero-mean normalised cross-correlation cost of a warped source view against the reference.

Why: the views of a rig differ in exposure, white balance and (the wide cameras) defocus;
a sum of absolute differences charges those as mismatch, and on a low-contrast surface the
bias is larger than the texture's own signal, so that the views agree on a wrong plane.
ZNCC over a small window is invariant to gain and offset (the classic choice of multi-view
stereo since Hannah 1974 and Faugeras et al. 1993; e.g. COLMAP's PatchMatch, Schönberger et
al. 2016). Cost ``128 (1 - ncc)`` in 0..256, on the SAD costs' scale, so that
``mvs.invalid_cost`` and the bilateral filter keep their meaning; ``ncc`` regularised by a
variance floor ``eps`` (grey levels squared) so that a textureless window scores about 0
(cost 128), not noise.

The window sums of the warped view (w, w², ref·w and the count of pixels outside the source
view) are one fused numba kernel, separable (a horizontal then a vertical pass), with
``cv2.BORDER_REFLECT`` borders as the reference's ``cv2.boxFilter`` statistics. It is
hand-written because OpenCV would need four box filters and a combine, each a pass over
memory (5.2 ms a slice against 1.6 ms fused, 1008 x 756, this 2-core machine);
:func:`zncc_accumulate` also adds the cost straight into the plane's mean, so that the
per-view costs need not be stored when every view counts (``mvs.best_views_fraction = 1``).
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit, prange

__all__ = [
    "ZnccReference",
    "zncc_cost",
    "zncc_accumulate",
    "zncc_box_accumulate",
    "shiftable_min",
]


class ZnccReference:
    """The reference image's window statistics, computed once per reference view.

    ref (H, W) float32 grey levels; ``window`` odd, pixels; ``eps`` the variance floor."""

    def __init__(self, ref: np.ndarray, window: int = 5, eps: float = 4.0):
        if window < 3 or window % 2 == 0:
            raise ValueError(f"window must be odd and >= 3, got {window}")
        self.ref = np.ascontiguousarray(ref, np.float32)
        self.window = int(window)
        self.k = (window, window)
        self.eps = float(eps)
        self.mean = self._box(self.ref)
        self.var = np.maximum(self._box(self.ref * self.ref) - self.mean * self.mean, 0).astype(
            np.float32
        )
        H, W = self.ref.shape
        self._tmp = np.empty((4, H, W), np.float32)
        # for the fused kernel: the reference as integers, and 1 / sqrt(var + eps)
        self.ref_u8 = np.clip(np.rint(self.ref), 0, 255).astype(np.uint8)
        self.rsqrt = (1.0 / np.sqrt(self.var.astype(np.float64) + self.eps)).astype(np.float32)

    def _box(self, a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_32F, self.k, normalize=True, borderType=cv2.BORDER_REFLECT)


def _sub(r: ZnccReference, box: tuple[int, int, int, int] | None):
    if box is None:
        return r.ref, r.mean, r.var, r._tmp
    x0, y0, x1, y1 = box
    return (
        r.ref[y0:y1, x0:x1],
        r.mean[y0:y1, x0:x1],
        r.var[y0:y1, x0:x1],
        r._tmp[:, : y1 - y0, : x1 - x0],
    )


def zncc_cost(
    r: ZnccReference,
    warped: np.ndarray,
    out: np.ndarray,
    box: tuple[int, int, int, int] | None = None,
) -> None:
    """``out`` (H, W) float32 = ``128 (1 - ncc)`` of the warped view against the reference,
    ``inf`` where any pixel of the window lies outside the source view (``warped == 0``).

    warped (H, W) uint8 or float32 grey levels. With ``box = (x0, y0, x1, y1)``, ``warped``
    and ``out`` are that part of the reference frame only (the window's borders reflect at the
    box's edges: exact wherever the box holds every pixel that sees the source view, plus the
    window's half width; ``rigdata.geometry.planesweep.source_footprint``)."""
    dummy = np.empty((1, 1), np.int32)
    ref, mean, var, tmp = _sub(r, box)
    _horizontal(ref, warped, r.window // 2, tmp)
    _vertical(mean, var, tmp, r.window // 2, np.float32(r.eps), out, dummy, False)


def zncc_accumulate(r: ZnccReference, warped: np.ndarray, acc: np.ndarray, cnt: np.ndarray) -> None:
    """``acc += 128 (1 - ncc)``, ``cnt += 1`` where the whole window lies inside the source view:
    :func:`zncc_cost` summed into a plane's mean (``rigdata.mvs.sad.mean_cost``) in place.
    Whole frame; :func:`zncc_box_accumulate` is the same over a box."""
    _horizontal(r.ref, warped, r.window // 2, r._tmp)
    _vertical(r.mean, r.var, r._tmp, r.window // 2, np.float32(r.eps), acc, cnt, True)


def zncc_box_accumulate(
    r: ZnccReference,
    warped: np.ndarray,
    box: tuple[int, int, int, int],
    acc: np.ndarray,
    cnt: np.ndarray,
) -> None:
    """:func:`zncc_accumulate` of a warped view that covers only ``box = (x0, y0, x1, y1)`` of
    the reference (``warped`` (y1 - y0, x1 - x0) uint8, e.g. the source's footprint), into the
    whole-frame ``acc`` (H, W) float32 and ``cnt`` (H, W) int32.

    The fast path of the sweep: the window sums are exact integers (uint8 grey levels; the
    reference is rounded to them), so they are summed in int32, a row-block at a time; the
    borders reflect at the box's edges (exact where the box holds every pixel that sees the
    source, grown by the window's half width). Agrees with :func:`zncc_accumulate` to float
    rounding (tested)."""
    if warped.dtype != np.uint8:
        raise TypeError(f"warped must be uint8 grey levels, got {warped.dtype}")
    x0, y0, x1, y1 = box
    if warped.shape != (y1 - y0, x1 - x0):
        raise ValueError(f"warped {warped.shape} does not match box {box}")
    _box_accumulate(
        r.ref_u8,
        r.mean,
        r.rsqrt,
        np.ascontiguousarray(warped),
        int(x0),
        int(y0),
        r.window // 2,
        np.float32(r.eps),
        acc,
        cnt,
    )


@njit(inline="always")
def _reflect(i, n):
    # cv2.BORDER_REFLECT: fedcba|abcdefgh|hgfedcb
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@njit(parallel=True, nogil=True, cache=True, fastmath=True)
def _horizontal(ref, warped, h, tmp):
    # tmp[0..3] = row sums over 2h+1 columns of w, w^2, ref*w and [w == 0]: a sliding window
    # in float64 (exact for integer grey levels, as the pipeline's)
    H, W = ref.shape
    for i in prange(H):
        s = 0.0
        s2 = 0.0
        sr = 0.0
        bad = 0.0
        for dj in range(-h, h + 1):
            jj = _reflect(dj, W)
            w = np.float64(warped[i, jj])
            s += w
            s2 += w * w
            sr += ref[i, jj] * w
            bad += 1.0 if w <= 0 else 0.0
        for j in range(W):
            tmp[0, i, j] = s
            tmp[1, i, j] = s2
            tmp[2, i, j] = sr
            tmp[3, i, j] = bad
            ja = _reflect(j + h + 1, W)
            jr = _reflect(j - h, W)
            wa = np.float64(warped[i, ja])
            wr = np.float64(warped[i, jr])
            s += wa - wr
            s2 += wa * wa - wr * wr
            sr += ref[i, ja] * wa - ref[i, jr] * wr
            bad += (1.0 if wa <= 0 else 0.0) - (1.0 if wr <= 0 else 0.0)


@njit(parallel=True, nogil=True, cache=True, fastmath=True)
def _vertical(mr, vr, tmp, h, eps, out, cnt, accumulate):
    # column sums over 2h+1 rows of the row sums, sliding down blocks of rows (one block a
    # thread at a time), then the ZNCC of each pixel
    H, W = mr.shape
    inv = 1.0 / ((2 * h + 1) * (2 * h + 1))
    block = 32
    nb = (H + block - 1) // block
    for b in prange(nb):
        i0 = b * block
        i1 = min(H, i0 + block)
        col = np.zeros((4, W), np.float64)
        for di in range(-h, h + 1):
            ii = _reflect(i0 + di, H)
            for q in range(4):
                for j in range(W):
                    col[q, j] += tmp[q, ii, j]
        for i in range(i0, i1):
            for j in range(W):
                if col[3, j] > 0.5:
                    if not accumulate:
                        out[i, j] = np.inf
                    continue
                mw = col[0, j] * inv
                vw = col[1, j] * inv - mw * mw
                if vw < 0.0:
                    vw = 0.0
                cov = col[2, j] * inv - mr[i, j] * mw
                c = np.float32(128.0 * (1.0 - cov / np.sqrt((vr[i, j] + eps) * (vw + eps))))
                if accumulate:
                    out[i, j] += c
                    cnt[i, j] += 1
                else:
                    out[i, j] = c
            if i + 1 < i1:
                ia = _reflect(i + h + 1, H)
                ir = _reflect(i - h, H)
                for q in range(4):
                    for j in range(W):
                        col[q, j] += tmp[q, ia, j] - tmp[q, ir, j]


@njit(parallel=True, nogil=True, cache=True, fastmath=True)
def _box_accumulate(ref, mr, rs, warped, x0, y0, h, eps, acc, cnt):
    # the fused kernel of zncc_box_accumulate: exact integer window sums (int32) of w, w^2,
    # ref*w and [w == 0] over the box, vertical (sliding down blocks of rows) then horizontal
    # (direct taps over a reflect-padded row), then the ZNCC, summed into acc/cnt.
    # Every inner loop runs over 1-D views indexed by the bare loop counter: numba wraps a
    # negative index (``a[j + h]`` with h of unknown sign is a branch a pixel), and that
    # alone kept LLVM from vectorising the loops (3.2x slower, measured)
    hb, wb = warped.shape
    n = 2 * h + 1
    inv = np.float32(1.0 / (n * n))
    block = 24
    nb = (hb + block - 1) // block
    for b in prange(nb):
        i0 = b * block
        i1 = min(hb, i0 + block)
        # column sums, reflect-padded by h on either side; c*h are their unpadded parts
        c0 = np.zeros(wb + 2 * h, np.int32)
        c1 = np.zeros(wb + 2 * h, np.int32)
        c2 = np.zeros(wb + 2 * h, np.int32)
        c3 = np.zeros(wb + 2 * h, np.int32)
        c0h = c0[h : h + wb]
        c1h = c1[h : h + wb]
        c2h = c2[h : h + wb]
        c3h = c3[h : h + wb]
        h0 = np.empty(wb, np.int32)  # the window sums of one row
        h1 = np.empty(wb, np.int32)
        h2 = np.empty(wb, np.int32)
        h3 = np.empty(wb, np.int32)
        for di in range(-h, h + 1):
            ii = _reflect(i0 + di, hb)
            wrow = warped[ii]
            rrow = ref[y0 + ii, x0 : x0 + wb]
            for j in range(wb):
                w = np.int32(wrow[j])
                c0h[j] += w
                c1h[j] += w * w
                c2h[j] += np.int32(rrow[j]) * w
                c3h[j] += np.int32(w == 0)
        for i in range(i0, i1):
            yi = y0 + i
            for d in range(h):
                a = h + min(d, wb - 1)
                z = h + max(wb - 1 - d, 0)
                c0[h - 1 - d] = c0[a]
                c1[h - 1 - d] = c1[a]
                c2[h - 1 - d] = c2[a]
                c3[h - 1 - d] = c3[a]
                c0[wb + h + d] = c0[z]
                c1[wb + h + d] = c1[z]
                c2[wb + h + d] = c2[z]
                c3[wb + h + d] = c3[z]
            if n == 5:  # the default window: five explicit taps, every channel in one loop
                # (15 % faster a call than a pass a tap, measured)
                a0, a1, a2, a3, a4 = (
                    c0[0:wb],
                    c0[1 : 1 + wb],
                    c0[2 : 2 + wb],
                    c0[3 : 3 + wb],
                    c0[4 : 4 + wb],
                )
                b0, b1, b2, b3, b4 = (
                    c1[0:wb],
                    c1[1 : 1 + wb],
                    c1[2 : 2 + wb],
                    c1[3 : 3 + wb],
                    c1[4 : 4 + wb],
                )
                e0, e1, e2, e3, e4 = (
                    c2[0:wb],
                    c2[1 : 1 + wb],
                    c2[2 : 2 + wb],
                    c2[3 : 3 + wb],
                    c2[4 : 4 + wb],
                )
                z0, z1, z2, z3, z4 = (
                    c3[0:wb],
                    c3[1 : 1 + wb],
                    c3[2 : 2 + wb],
                    c3[3 : 3 + wb],
                    c3[4 : 4 + wb],
                )
                for j in range(wb):
                    h0[j] = a0[j] + a1[j] + a2[j] + a3[j] + a4[j]
                    h1[j] = b0[j] + b1[j] + b2[j] + b3[j] + b4[j]
                    h2[j] = e0[j] + e1[j] + e2[j] + e3[j] + e4[j]
                    h3[j] = z0[j] + z1[j] + z2[j] + z3[j] + z4[j]
            elif n <= 7:  # direct taps: vectorised
                for j in range(wb):
                    h0[j] = c0[j]
                    h1[j] = c1[j]
                    h2[j] = c2[j]
                    h3[j] = c3[j]
                for t in range(1, n):
                    t0 = c0[t : t + wb]
                    t1 = c1[t : t + wb]
                    t2 = c2[t : t + wb]
                    t3 = c3[t : t + wb]
                    for j in range(wb):
                        h0[j] += t0[j]
                        h1[j] += t1[j]
                        h2[j] += t2[j]
                        h3[j] += t3[j]
            else:  # a sliding sum: O(1) a pixel for the wide windows of upsampled views
                s0 = np.int32(0)
                s1 = np.int32(0)
                s2 = np.int32(0)
                s3 = np.int32(0)
                for t in range(n):
                    s0 += c0[t]
                    s1 += c1[t]
                    s2 += c2[t]
                    s3 += c3[t]
                e0 = c0[n:]
                e1 = c1[n:]
                e2 = c2[n:]
                e3 = c3[n:]
                for j in range(wb):
                    h0[j] = s0
                    h1[j] = s1
                    h2[j] = s2
                    h3[j] = s3
                    if j + 1 < wb:
                        s0 += e0[j] - c0[j]
                        s1 += e1[j] - c1[j]
                        s2 += e2[j] - c2[j]
                        s3 += e3[j] - c3[j]
            mrow = mr[yi, x0 : x0 + wb]
            rsrow = rs[yi, x0 : x0 + wb]
            arow = acc[yi, x0 : x0 + wb]
            nrow = cnt[yi, x0 : x0 + wb]
            for j in range(wb):
                mw = np.float32(h0[j]) * inv
                vw = max(np.float32(h1[j]) * inv - mw * mw, np.float32(0.0))
                cov = np.float32(h2[j]) * inv - mrow[j] * mw
                c = np.float32(128.0) * (np.float32(1.0) - cov * rsrow[j] / np.sqrt(vw + eps))
                ok = h3[j] == 0
                arow[j] += c if ok else np.float32(0.0)
                nrow[j] += np.int32(ok)
            if i + 1 < i1:
                ia = _reflect(i + h + 1, hb)
                ir = _reflect(i - h, hb)
                wa_r = warped[ia]
                wr_r = warped[ir]
                ra_r = ref[y0 + ia, x0 : x0 + wb]
                rr_r = ref[y0 + ir, x0 : x0 + wb]
                for j in range(wb):
                    wa = np.int32(wa_r[j])
                    wr = np.int32(wr_r[j])
                    c0h[j] += wa - wr
                    c1h[j] += wa * wa - wr * wr
                    c2h[j] += np.int32(ra_r[j]) * wa - np.int32(rr_r[j]) * wr
                    c3h[j] += np.int32(wa == 0) - np.int32(wr == 0)


def shiftable_min(cost: np.ndarray, window: int, invalid: float, out: np.ndarray) -> np.ndarray:
    """Shiftable windows (Bobick & Intille, IJCV 1999; Kang, Szeliski & Chai, CVPR 2001):
    ``out`` (H, W) float32 = the lowest cost over the ``window`` x ``window`` neighbourhood of
    each pixel, i.e. the best of the windows of that size that contain it, when ``cost`` is a
    cost over centred windows; pixels at ``invalid`` (fewer than ``mvs.min_views`` source
    views see them at this plane) neither take nor give a cost. cost (H, W) float32; returns
    ``out``. A separable min (OpenCV's erosion), 0.6 ms a 1008 x 756 slice on this machine."""
    bad = cost >= invalid
    src = np.where(bad, np.float32(np.inf), cost)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (window, window))
    cv2.erode(src, k, dst=out, borderType=cv2.BORDER_REPLICATE)
    np.copyto(out, cost, where=bad)
    return out
