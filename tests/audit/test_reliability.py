"""The reliability diagram: a calibrated confidence lies on the diagonal, a binary one does not."""

from __future__ import annotations

import numpy as np

from rigdata.audit.reliability import reliability
from rigdata.viz.charts import reliability_chart


def test_a_calibrated_confidence_is_on_the_diagonal_and_a_wrong_one_is_not():
    rng = np.random.default_rng(0)
    n = 200_000
    c = rng.uniform(0, 1, n)
    right = rng.uniform(0, 1, n) < c  # each pixel right with probability C
    err = np.where(right, 0.2, 5.0)
    valid = np.ones(n, bool)
    r = reliability(c, err, valid, tol=1.0)
    assert r["max_gap"] < 0.02 and r["ece"] < 0.01
    assert sum(b["pixels"] for b in r["bins"]) == n
    # the same errors with a confidence that says 1 wherever a pixel is right more often than
    # not: far from the diagonal
    bad = reliability(np.where(c > 0.5, 1.0, 0.0), err, valid, tol=1.0)
    assert bad["max_gap"] > 0.2
    # only the valid pixels count; empty bins are NaN, not an error
    some = reliability(c, err, c < 0.3, tol=1.0)
    assert sum(b["pixels"] for b in some["bins"]) == int((c < 0.3).sum())
    assert np.isnan(some["bins"][-1]["within_tol"])


def test_the_chart_draws_every_curve():
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 1, 10_000)
    r = reliability(c, np.where(rng.uniform(0, 1, c.size) < c, 0.0, 3.0), np.ones(c.size, bool))
    img = reliability_chart(
        {"a": r, "b": reliability(c, np.zeros(c.size), np.ones(c.size, bool))}, "t"
    )
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    blue = (img[..., 0] < 80) & (img[..., 2] > 150)  # the first curve's colour (30, 90, 200)
    assert blue.sum() > 200
