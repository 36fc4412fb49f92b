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

__all__ = ["ZnccReference", "zncc_cost", "zncc_accumulate"]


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

    def _box(self, a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_32F, self.k, normalize=True, borderType=cv2.BORDER_REFLECT)


def zncc_cost(r: ZnccReference, warped: np.ndarray, out: np.ndarray) -> None:
    """``out`` (H, W) float32 = ``128 (1 - ncc)`` of the warped view against the reference,
    ``inf`` where any pixel of the window lies outside the source view (``warped == 0``).

    warped (H, W) uint8 or float32 grey levels."""
    dummy = np.empty((1, 1), np.int32)
    _horizontal(r.ref, warped, r.window // 2, r._tmp)
    _vertical(r.mean, r.var, r._tmp, r.window // 2, np.float32(r.eps), out, dummy, False)


def zncc_accumulate(r: ZnccReference, warped: np.ndarray, acc: np.ndarray, cnt: np.ndarray) -> None:
    """``acc += 128 (1 - ncc)``, ``cnt += 1`` where the whole window lies inside the source view:
    :func:`zncc_cost` summed into a plane's mean (``rigdata.geometry.sad.mean_cost``) in place."""
    _horizontal(r.ref, warped, r.window // 2, r._tmp)
    _vertical(r.mean, r.var, r._tmp, r.window // 2, np.float32(r.eps), acc, cnt, True)


@njit(inline="always")
def _reflect(i, n):
    # cv2.BORDER_REFLECT: fedcba|abcdefgh|hgfedcb
    if i < 0:
        return -i - 1
    if i >= n:
        return 2 * n - i - 1
    return i


@njit(parallel=True, cache=True, fastmath=True)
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


@njit(parallel=True, cache=True, fastmath=True)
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
