"""The plane sweep's per-plane cost kernels (numba): sum of absolute differences over the
source views, then its mean where enough views saw the pixel. No I/O; shared by the MVS stage
and its benchmark."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = [
    "accumulate_sad",
    "mean_cost",
    "store_abs_diff",
    "best_fraction_cost",
    "update_local_minima",
]


@njit(parallel=True, nogil=True, cache=True)
def accumulate_sad(ref, warped, acc, cnt):
    """``acc += |ref - warped|``, ``cnt += 1`` where ``warped > 0`` (0 = outside the source view).

    ref, warped: (H, W) float32 intensities; acc (H, W) float32 and cnt (H, W) int32, in place."""
    H, W = ref.shape
    for i in prange(H):
        for j in range(W):
            w = warped[i, j]
            if w > 0:
                r = ref[i, j]
                acc[i, j] += r - w if r > w else w - r
                cnt[i, j] += 1


@njit(parallel=True, nogil=True, cache=True)
def mean_cost(acc, cnt, invalid, out, seen, min_views):
    """``out = acc / cnt`` where at least ``min_views`` views saw the pixel (and ``seen`` set
    there), else ``invalid``; ``acc`` and ``cnt`` are reset to 0 for the next plane. In place."""
    H, W = acc.shape
    for i in prange(H):
        for j in range(W):
            c = cnt[i, j]
            if c >= min_views:
                out[i, j] = acc[i, j] / c
                seen[i, j] = True
            else:
                out[i, j] = invalid
            acc[i, j] = 0
            cnt[i, j] = 0


@njit(parallel=True, nogil=True, cache=True)
def store_abs_diff(ref, warped, k, buf):
    """``buf[k] = |ref - warped|`` where ``warped > 0``, else ``inf`` (view k does not see the
    pixel at this plane). buf (n_views, H, W) float32, in place."""
    H, W = ref.shape
    for i in prange(H):
        for j in range(W):
            w = warped[i, j]
            if w > 0:
                r = ref[i, j]
                buf[k, i, j] = r - w if r > w else w - r
            else:
                buf[k, i, j] = np.inf


@njit(parallel=True, nogil=True, cache=True)
def best_fraction_cost(buf, n, fraction, invalid, out, seen, min_views):
    """Occlusion-robust aggregation (Kang, Szeliski & Chai, CVPR 2001, "Handling occlusions in
    dense multi-view stereo": the best subset of the views): per pixel, the mean of the
    ``ceil(fraction * m)`` smallest of the ``m`` finite costs of the first ``n`` views of
    ``buf`` (a view that sees an occluded point is not in the best half). Pixels seen by fewer
    than ``min_views`` views get ``invalid``. ``fraction = 1`` is the plain mean."""
    H, W = out.shape
    for i in prange(H):
        vals = np.empty(n, np.float32)
        for j in range(W):
            m = 0
            for k in range(n):  # insertion sort of the finite costs (n is small: the views)
                c = buf[k, i, j]
                if c < np.inf:
                    t = m
                    while t > 0 and vals[t - 1] > c:
                        vals[t] = vals[t - 1]
                        t -= 1
                    vals[t] = c
                    m += 1
            if m >= min_views and m > 0:
                keep = int(np.ceil(fraction * m))
                keep = max(1, min(m, keep))
                acc = 0.0
                for t in range(keep):
                    acc += vals[t]
                out[i, j] = acc / keep
                seen[i, j] = True
            else:
                out[i, j] = invalid


@njit(parallel=True, nogil=True, cache=True)
def update_local_minima(f, prev, prev2, m1, m2):
    """Streaming two smallest *local minima* of each pixel's cost curve over the planes (for
    the peak-ratio distinctiveness of Hu & Mordohai, PAMI 2012): with ``prev`` the cost of
    the previous plane and ``prev2`` the one before it, ``prev`` is a local minimum when
    ``prev < prev2`` and ``prev <= f``; it updates ``m1 <= m2``. All (N,) float32 flat; call
    once more with ``f = inf`` after the last plane."""
    for i in prange(f.shape[0]):
        p = prev[i]
        if p < prev2[i] and p <= f[i]:
            if p < m1[i]:
                m2[i] = m1[i]
                m1[i] = p
            elif p < m2[i]:
                m2[i] = p
