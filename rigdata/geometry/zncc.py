"""Zero-mean normalised cross-correlation cost of a warped source view against the reference.

Why: the views of a rig differ in exposure, white balance and (the wide cameras) defocus;
a sum of absolute differences charges those as mismatch, and on a low-contrast surface the
bias is larger than the texture's own signal, so that the views agree on a wrong plane.
ZNCC over a small window is invariant to gain and offset (the classic choice of multi-view
stereo since Hannah 1974 and Faugeras et al. 1993; e.g. COLMAP's PatchMatch, Schönberger et
al. 2016). Cost ``128 (1 - ncc)`` in 0..256, on the SAD costs' scale, so that
``mvs.invalid_cost`` and the bilateral filter keep their meaning; ``ncc`` regularised by a
variance floor ``eps`` (grey levels squared) so that a textureless window scores about 0
(cost 128), not noise. Window sums by ``cv2.boxFilter``; the arithmetic in one numba pass.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit, prange

__all__ = ["ZnccReference", "zncc_cost"]


class ZnccReference:
    """The reference image's window statistics, computed once per reference view.

    ref (H, W) float32 grey levels; ``window`` odd, pixels; ``eps`` the variance floor."""

    def __init__(self, ref: np.ndarray, window: int = 5, eps: float = 4.0):
        if window < 3 or window % 2 == 0:
            raise ValueError(f"window must be odd and >= 3, got {window}")
        self.ref = np.ascontiguousarray(ref, np.float32)
        self.k = (window, window)
        self.eps = float(eps)
        self.mean = self._box(self.ref)
        self.var = np.maximum(self._box(self.ref * self.ref) - self.mean * self.mean, 0).astype(
            np.float32
        )

    def _box(self, a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_32F, self.k, normalize=True, borderType=cv2.BORDER_REFLECT)


def zncc_cost(r: ZnccReference, warped: np.ndarray, out: np.ndarray) -> None:
    """``out`` (H, W) float32 = ``128 (1 - ncc)`` of the warped view against the reference,
    ``inf`` where any pixel of the window lies outside the source view (``warped == 0``)."""
    w = np.ascontiguousarray(warped, np.float32)
    valid = r._box((w > 0).astype(np.float32))
    mw = r._box(w)
    mww = r._box(w * w)
    mrw = r._box(r.ref * w)
    _combine(r.mean, r.var, mw, mww, mrw, valid, np.float32(r.eps), out)


@njit(parallel=True, cache=True, fastmath=True)
def _combine(mr, vr, mw, mww, mrw, valid, eps, out):
    H, W = out.shape
    one, scale, zero = np.float32(1.0), np.float32(128.0), np.float32(0.0)
    for i in prange(H):
        for j in range(W):
            if valid[i, j] < np.float32(0.999):
                out[i, j] = np.inf
                continue
            vw = mww[i, j] - mw[i, j] * mw[i, j]
            if vw < zero:
                vw = zero
            cov = mrw[i, j] - mr[i, j] * mw[i, j]
            out[i, j] = scale * (one - cov / np.sqrt((vr[i, j] + eps) * (vw + eps)))
