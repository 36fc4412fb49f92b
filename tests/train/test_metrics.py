"""B.4 metrics against values computed by hand."""

from __future__ import annotations

import numpy as np

from rigdata.train.metrics import weighted_affine_fit, weighted_metrics


def test_weighted_metrics_by_hand():
    pred = np.array([1.0, 2.0, 5.0, 10.0])
    gt = np.array([1.0, 3.5, 2.0, 10.0])
    w = np.array([1.0, 1.0, 0.5, 0.0])
    # errors 0, 1.5, 3, (0 with weight 0); sum w = 2.5
    m = weighted_metrics(pred, gt, w)
    assert np.isclose(m["mae"], (0 + 1.5 + 0.5 * 3) / 2.5)
    assert np.isclose(m["rmse"], np.sqrt((0 + 2.25 + 0.5 * 9) / 2.5))
    assert np.isclose(m["bad_1.25"], (1 + 0.5) / 2.5)
    assert np.isclose(m["bad_2"], 0.5 / 2.5)
    assert np.isclose(m["bad_3"], 0.0)  # 3 is not > 3
    assert np.isnan(weighted_metrics(pred, gt, np.zeros(4))["mae"])


def test_weighted_affine_fit_recovers_an_affine_map():
    rng = np.random.default_rng(0)
    raw = rng.uniform(-4, 4, 500)
    gt = 12.0 + 3.0 * raw
    w = rng.uniform(0, 1, 500)
    gt_noisy = gt.copy()
    gt_noisy[:50] += 100  # outliers with zero weight do not matter
    w[:50] = 0
    a, b = weighted_affine_fit(raw, gt_noisy, w)
    assert np.isclose(a, 12.0) and np.isclose(b, 3.0)


def test_affine_fit_minimises_the_c_squared_weighted_error_not_the_mae():
    """What the fit guarantees: its C^2-weighted squared error is at most that of any other affine
    map (the identity included). Its C-weighted MAE can be higher than the plain one: the test
    keeps a case where it is, so that nobody asserts the opposite again."""
    rng = np.random.default_rng(5)
    worse_mae = 0
    for _ in range(200):
        n = 50
        gt = rng.uniform(0, 30, n)
        pred = gt + rng.standard_t(1.5, n)  # heavy-tailed errors: the L2 fit chases outliers
        w = rng.uniform(0, 1, n)
        a, b = weighted_affine_fit(pred, gt, w)
        sq = lambda p, w=w, gt=gt: float(np.sum(w**2 * (p - gt) ** 2))
        assert sq(a + b * pred) <= sq(pred) * (1 + 1e-12)
        for da, db in rng.normal(0, 0.1, (5, 2)):
            assert sq(a + b * pred) <= sq((a + da) + (b + db) * pred) * (1 + 1e-12)
        worse_mae += (
            weighted_metrics(a + b * pred, gt, w)["mae"] > weighted_metrics(pred, gt, w)["mae"]
        )
    assert worse_mae > 0
