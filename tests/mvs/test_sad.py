"""The plane sweep's cost kernels against plain numpy."""

from __future__ import annotations

import numpy as np

from rigdata.mvs.sad import (
    accumulate_sad,
    best_fraction_cost,
    mean_cost,
    store_abs_diff,
    update_local_minima,
)


def _views(rng, n=7, shape=(13, 17)):
    ref = rng.uniform(1, 255, shape).astype(np.float32)
    warped = [
        np.where(rng.random(shape) < 0.2, 0, rng.uniform(1, 255, shape)).astype(np.float32)
        for _ in range(n)
    ]
    return ref, warped


def test_best_fraction_of_one_is_the_mean_and_one_half_is_the_best_half():
    rng = np.random.default_rng(0)
    ref, warped = _views(rng)
    H, W = ref.shape
    acc, cnt = np.zeros((H, W), np.float32), np.zeros((H, W), np.int32)
    buf = np.empty((len(warped), H, W), np.float32)
    for k, w in enumerate(warped):
        accumulate_sad(ref, w, acc, cnt)
        store_abs_diff(ref, w, k, buf)
    mean, seen_m = np.empty((H, W), np.float32), np.zeros((H, W), bool)
    mean_cost(acc.copy(), cnt.copy(), np.float32(64), mean, seen_m, 2)
    one, seen_1 = np.empty((H, W), np.float32), np.zeros((H, W), bool)
    best_fraction_cost(buf, len(warped), 1.0, np.float32(64), one, seen_1, 2)
    assert np.allclose(one, mean, atol=1e-3) and np.array_equal(seen_1, seen_m)
    half, seen_h = np.empty((H, W), np.float32), np.zeros((H, W), bool)
    best_fraction_cost(buf, len(warped), 0.5, np.float32(64), half, seen_h, 2)
    d = np.abs(ref[None] - np.stack(warped))
    d[np.stack(warped) == 0] = np.inf
    for i, j in [(0, 0), (5, 7), (12, 16)]:
        v = np.sort(d[:, i, j][np.isfinite(d[:, i, j])])
        if len(v) >= 2:
            assert np.isclose(half[i, j], v[: int(np.ceil(0.5 * len(v)))].mean(), atol=1e-3)
        else:
            assert half[i, j] == 64 and not seen_h[i, j]
    assert np.all(half[seen_h] <= one[seen_h] + 1e-4)  # the best half is never worse than the mean


def test_local_minima_stream_finds_the_two_lowest_valleys():
    rng = np.random.default_rng(1)
    curves = rng.uniform(0, 10, (40, 25)).astype(np.float32)  # 40 planes, 25 pixels
    prev = np.full(25, np.inf, np.float32)
    prev2 = np.full(25, np.inf, np.float32)
    m1, m2 = np.full(25, np.inf, np.float32), np.full(25, np.inf, np.float32)
    for k in range(40):
        update_local_minima(curves[k], prev, prev2, m1, m2)
        prev2, prev = prev.copy(), curves[k].copy()
    update_local_minima(np.full(25, np.inf, np.float32), prev, prev2, m1, m2)
    for p in range(25):
        c = np.r_[np.inf, curves[:, p], np.inf]
        mins = sorted(c[i] for i in range(1, 41) if c[i] < c[i - 1] and c[i] <= c[i + 1])
        assert m1[p] == mins[0] and (m2[p] == mins[1] if len(mins) > 1 else np.isinf(m2[p]))
