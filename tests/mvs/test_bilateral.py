from __future__ import annotations

import numpy as np
import pytest

from rigdata.mvs.bilateral import BilateralGrid, exact_joint_bilateral, update_argmin


def _guide(h=90, w=120):
    g = np.full((h, w), 60.0, np.float32)
    g[:, w // 2 :] = 190.0  # a strong edge
    return g + np.random.default_rng(0).normal(0, 2, (h, w)).astype(np.float32)


def test_grid_matches_exact_filter_and_preserves_edges():
    g = _guide()
    rng = np.random.default_rng(1)
    cost = np.where(g > 120, 10.0, 30.0).astype(np.float32) + rng.normal(0, 3, g.shape).astype(
        np.float32
    )
    fast = BilateralGrid(g, 3.0, 12.5).filter(cost)
    exact = exact_joint_bilateral(cost, g, 3.0, 12.5)
    assert np.corrcoef(fast.ravel(), exact.ravel())[0, 1] > 0.97
    # edge-preserving: the two sides stay apart right at the edge (a box blur would mix them)
    w = g.shape[1]
    assert abs(fast[:, w // 2 - 1].mean() - 30) < 2 and abs(fast[:, w // 2].mean() - 10) < 2
    # and noise is smoothed
    assert fast[:, : w // 2 - 5].std() < cost[:, : w // 2 - 5].std() / 2


def test_constant_slice_stays_constant():
    g = _guide()
    out = BilateralGrid(g, 3.0, 12.5).filter(np.full(g.shape, 7.0, np.float32))
    assert np.allclose(out, 7.0, atol=1e-3)


def test_streaming_argmin_matches_numpy():
    rng = np.random.default_rng(2)
    vol = rng.random((20, 50)).astype(np.float32)
    state = {
        "best": np.full(50, np.inf, np.float32),
        "idx": np.full(50, -1, np.int32),
        "prev": np.full(50, np.inf, np.float32),
        "next": np.full(50, np.inf, np.float32),
    }
    prev = np.full(50, np.inf, np.float32)
    for k in range(20):
        update_argmin(vol[k], prev, k, state)
        prev = vol[k]
    idx = vol.argmin(0)
    assert np.array_equal(state["idx"], idx)
    inner = (idx > 0) & (idx < 19)
    cols = np.arange(50)
    assert np.allclose(state["prev"][inner], vol[idx[inner] - 1, cols[inner]])
    assert np.allclose(state["next"][inner], vol[idx[inner] + 1, cols[inner]])


def test_grid_error_bound_is_tight_enough_to_catch_wrong_sigmas():
    """The grid's RMS error against the exact filter (same sigmas) is bounded at 0.3 cost units
    (a tenth of the input noise): tight enough that a grid built with sigma_s = 1 instead of 3,
    or sigma_r = 50 instead of 12.5, is outside it. Guide: steps of 35 grey levels, which
    sigma_r = 12.5 keeps apart and sigma_r = 50 does not."""
    rng = np.random.default_rng(0)
    h, w = 90, 120
    g = np.full((h, w), 60.0, np.float32)
    g[:, w // 3 :] = 95.0
    g[:, 2 * w // 3 :] = 130.0
    g[h // 2 :, :] += 40
    g += rng.normal(0, 2, (h, w)).astype(np.float32)
    cost = (0.3 * g + rng.normal(0, 3, g.shape)).astype(np.float32)
    exact = exact_joint_bilateral(cost, g, 3.0, 12.5)

    def rms(a):
        return float(np.sqrt(np.mean((a - exact) ** 2)))

    bound = 0.3
    assert rms(BilateralGrid(g, 3.0, 12.5).filter(cost)) < bound  # measured 0.125
    assert rms(BilateralGrid(g, 1.0, 12.5).filter(cost)) > bound  # measured 0.72
    assert rms(BilateralGrid(g, 3.0, 50.0).filter(cost)) > bound  # measured 1.40


def test_row_grid_equals_the_dense_grid():
    from rigdata.mvs.bilateral import RowBilateralGrid

    rng = np.random.default_rng(4)
    g = _guide(70, 95)
    g[20:40, 10:30] = rng.uniform(0, 255, (20, 20))  # a patch with every range cell in use
    dense, ranged = BilateralGrid(g, 3.0, 12.5), RowBilateralGrid(g, 3.0, 12.5)
    for _ in range(3):  # several slices: each starts from a clean grid
        cost = rng.uniform(0, 100, g.shape).astype(np.float32)
        np.testing.assert_allclose(ranged.filter(cost), dense.filter(cost), atol=1e-3)
    np.testing.assert_allclose(ranged.filter(np.full(g.shape, 7.0, np.float32)), 7.0, atol=1e-3)
    two = RowBilateralGrid(g, 3.0, 12.5, oversample=2)
    cost = rng.uniform(0, 100, g.shape).astype(np.float32)
    np.testing.assert_allclose(
        two.filter(cost), BilateralGrid(g, 3.0, 12.5, oversample=2).filter(cost), atol=1e-3
    )


@pytest.mark.parametrize(
    ("shape", "sigma_s", "sigma_r"), [((37, 53), 2.0, 5.0), ((64, 31), 4.5, 30.0)]
)
def test_row_grid_equals_the_dense_grid_at_other_sizes(shape, sigma_s, sigma_r):
    from rigdata.mvs.bilateral import RowBilateralGrid

    rng = np.random.default_rng(5)
    g = rng.uniform(0, 255, shape).astype(np.float32)  # every range cell in use
    cost = rng.uniform(0, 100, shape).astype(np.float32)
    row = RowBilateralGrid(g, sigma_s, sigma_r)
    want = BilateralGrid(g, sigma_s, sigma_r).filter(cost)
    out = np.empty(shape, np.float32)
    np.testing.assert_allclose(row.filter(cost, out=out), want, atol=1e-3)
    np.testing.assert_allclose(out, want, atol=1e-3)
