"""The plane sweep's per-plane cost kernels (numba): sum of absolute differences over the
source views, then its mean where enough views saw the pixel. No I/O; shared by the MVS stage
and its benchmark."""

from __future__ import annotations

from numba import njit, prange

__all__ = ["accumulate_sad", "mean_cost"]


@njit(parallel=True, cache=True)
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


@njit(parallel=True, cache=True)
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
