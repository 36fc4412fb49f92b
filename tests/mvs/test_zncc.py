"""The fused ZNCC kernels against a plain cv2.boxFilter computation of the same formula."""

import cv2
import numpy as np
import pytest

from rigdata.mvs.zncc import ZnccReference, shiftable_min, zncc_accumulate, zncc_cost


def _reference(ref: np.ndarray, warped: np.ndarray, window: int, eps: float) -> np.ndarray:
    def box(a):
        return cv2.boxFilter(a, cv2.CV_64F, (window, window), borderType=cv2.BORDER_REFLECT)

    r, w = ref.astype(np.float64), warped.astype(np.float64)
    mr, mw = box(r), box(w)
    vr = np.maximum(box(r * r) - mr * mr, 0)
    vw = np.maximum(box(w * w) - mw * mw, 0)
    ncc = (box(r * w) - mr * mw) / np.sqrt((vr + eps) * (vw + eps))
    out = 128 * (1 - ncc)
    out[box((w > 0).astype(np.float64)) < 0.999] = np.inf
    return out


def _pair(seed: int, shape=(61, 83)):
    rng = np.random.default_rng(seed)
    ref = cv2.GaussianBlur((rng.random(shape) * 254 + 1).astype(np.uint8), (3, 3), 0.8)
    # the source: the reference under a gain and offset, plus noise, with a region outside
    # the source view (0) that touches the border
    warped = np.clip(0.7 * ref + 30 + rng.normal(0, 3, shape), 1, 255).astype(np.uint8)
    warped[:9, -14:] = 0
    warped[30:33, 40:42] = 0
    return ref, warped


@pytest.mark.parametrize("window", [3, 5, 7])
def test_zncc_cost_matches_the_box_filter_formula_borders_and_holes_included(window):
    ref, warped = _pair(window)
    r = ZnccReference(ref.astype(np.float32), window, 4.0)
    out = np.empty(ref.shape, np.float32)
    zncc_cost(r, warped, out)
    want = _reference(ref, warped, window, 4.0)
    assert np.array_equal(np.isinf(out), np.isinf(want))
    assert np.isinf(out).sum() > 9 * 14  # the hole grows by the window
    f = np.isfinite(want)
    assert np.abs(out[f] - want[f]).max() < 0.05  # on 0..256
    # gain and offset do not count: a well-textured match costs far less than a random one
    assert np.median(out[f]) < 20
    rand = np.random.default_rng(9).integers(1, 256, ref.shape).astype(np.uint8)
    zncc_cost(r, rand, out)
    assert np.median(out) > 100


def test_zncc_accumulate_adds_the_cost_and_counts_the_views():
    ref, warped = _pair(3)
    r = ZnccReference(ref.astype(np.float32), 5, 4.0)
    one = np.empty(ref.shape, np.float32)
    zncc_cost(r, warped, one)
    acc = np.full(ref.shape, 10.0, np.float32)
    cnt = np.ones(ref.shape, np.int32)
    zncc_accumulate(r, warped, acc, cnt)
    zncc_accumulate(r, warped, acc, cnt)
    f = np.isfinite(one)
    assert np.array_equal(cnt, 1 + 2 * f)
    np.testing.assert_allclose(acc[f], 10 + 2 * one[f], rtol=1e-5)
    assert (acc[~f] == 10).all()


def test_even_or_tiny_windows_are_refused():
    with pytest.raises(ValueError):
        ZnccReference(np.zeros((8, 8), np.float32), 4)
    with pytest.raises(ValueError):
        ZnccReference(np.zeros((8, 8), np.float32), 1)


@pytest.mark.parametrize("window", [3, 5, 11])
def test_box_kernel_matches_the_whole_frame_kernel_inside_and_at_the_frame_edges(window):
    from rigdata.mvs.zncc import zncc_box_accumulate

    ref, warped = _pair(window, shape=(70, 90))
    r = ZnccReference(ref.astype(np.float32), window, 4.0)
    want, wcnt = np.zeros(ref.shape, np.float32), np.zeros(ref.shape, np.int32)
    zncc_accumulate(r, warped, want, wcnt)
    got, gcnt = np.zeros(ref.shape, np.float32), np.zeros(ref.shape, np.int32)
    zncc_box_accumulate(r, warped, (0, 0, 90, 70), got, gcnt)
    assert np.array_equal(gcnt, wcnt)
    assert np.abs(got - want).max() < 0.05
    # a box holding every non-zero warped pixel plus the half window gives the same costs
    # (its edges reflect, but no valid window reaches them)
    part = np.zeros_like(warped)
    part[10:50, 20:75] = warped[10:50, 20:75]
    want, wcnt = np.zeros(ref.shape, np.float32), np.zeros(ref.shape, np.int32)
    zncc_accumulate(r, part, want, wcnt)
    h = window // 2 + 1
    box = (20 - h, 10 - h, 75 + h, 50 + h)
    got, gcnt = np.zeros(ref.shape, np.float32), np.zeros(ref.shape, np.int32)
    zncc_box_accumulate(r, part[box[1] : box[3], box[0] : box[2]], box, got, gcnt)
    assert np.array_equal(gcnt, wcnt) and wcnt.sum() > 0
    assert np.abs(got - want).max() < 0.05
    with pytest.raises(ValueError):
        zncc_box_accumulate(r, part[:5, :5], box, got, gcnt)


@pytest.mark.parametrize("window", [3, 5, 7])
def test_shiftable_min_is_the_lowest_cost_of_the_windows_that_hold_the_pixel(window):
    """Against a brute-force min over each pixel's neighbourhood: invalid pixels (fewer
    source views) keep their cost and never lend theirs; the frame's edges clip the window."""
    rng = np.random.default_rng(window)
    cost = rng.uniform(0, 200, (31, 43)).astype(np.float32)
    cost[4:9, 10:22] = 256.0
    cost[20, :] = 256.0
    out = np.empty_like(cost)
    assert shiftable_min(cost, window, 256.0, out) is out
    h = window // 2
    want = cost.copy()
    for i in range(cost.shape[0]):
        for j in range(cost.shape[1]):
            if cost[i, j] < 256:
                w = cost[max(0, i - h) : i + h + 1, max(0, j - h) : j + h + 1]
                want[i, j] = w[w < 256].min()
    np.testing.assert_array_equal(out, want)
    assert (out <= cost).all() and (out[cost < 256] < 256).all()
