"""The calibrated two-view confidence: its inputs, its fit and its calibration."""

from __future__ import annotations

import numpy as np
import pytest

from rigdata.audit.reliability import reliability
from rigdata.geometry import two_view_confidence as tvc


def _step_depth(h=40, w=60, near=1.0, far=4.0, x0=30):
    d = np.full((h, w), far, np.float32)
    d[:, :x0] = near
    return d


def test_local_std_is_zero_on_a_flat_image_and_the_std_of_a_checker():
    assert np.allclose(tvc.local_std(np.full((20, 20), 77, np.uint8), 5), 0, atol=1e-3)
    checker = (np.indices((30, 30)).sum(0) % 2 * 100).astype(np.uint8)
    s = tvc.local_std(checker, 5)[10:20, 10:20]
    assert np.allclose(s, 49.0, atol=1.5)  # 13 of 25 at one level, 12 at the other: ~ 50


def test_edge_distance_and_sides_at_a_depth_step():
    d = _step_depth()
    spacing = (1 / 0.5 - 1 / 10) / 255
    dist, near, far = tvc.edge_distance(d, spacing, band_px=3, jump_planes=4)
    assert dist[:, 29:31].max() == 0 and dist[20, 20] >= 9  # the jump itself, and 10 px away
    assert near[:, 27:30].all() and not near[:, 30:].any()  # the foreground (near) side
    assert far[:, 30:33].all() and not far[:, :30].any() and not far[:, 34:].any()


def test_median_deviation_flags_a_spike_not_a_plane():
    spacing = 0.01
    d = np.full((20, 20), 2.0, np.float32)
    d[10, 10] = 1.0  # one pixel 50 planes nearer
    md = tvc.median_deviation(d, spacing)
    assert (
        md[10, 10] == pytest.approx(50, rel=1e-3)
        and np.abs(np.delete(md.ravel(), 210)).max() < 1e-3
    )
    d[5, 5] = 0  # unknown: 0, and it does not pull its neighbours' median
    md = tvc.median_deviation(d, spacing)
    assert md[5, 5] == 0 and md[5, 6] < 1e-3


@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_features_shape_and_the_left_right_error_in_pixels(sigma):
    """The left-right error is in pixels whatever confidence.sigma_px made the consistency:
    the built-in model was fitted at sigma 1 and a wider sigma must not rescale its input."""
    h, w = 40, 60
    e_px = np.linspace(0, 5, w, dtype=np.float32)[None].repeat(h, 0)
    cons = np.exp(-(e_px**2) / (2 * sigma**2))
    f = tvc.features(
        cons,
        sigma,
        np.full((h, w), 0.3, np.float32),
        np.full((h, w), 10, np.float32),
        _step_depth(h, w),
        0.01,
        3,
        4.0,
        np.full((h, w), 64, np.float32),
    )
    assert f.shape == (h, w, len(tvc.FEATURES)) and f.dtype == np.float32
    i = tvc.FEATURES.index("lr_error")
    assert np.allclose(f[0, :, i], np.minimum(e_px[0], 3), atol=1e-3)  # capped at 3 px
    assert np.allclose(f[..., tvc.FEATURES.index("cost")], 0.5)


def test_fit_recovers_a_calibrated_probability():
    rng = np.random.default_rng(0)
    n = 40_000
    X = rng.normal(size=(n, len(tvc.FEATURES)))
    p_true = 1 / (1 + np.exp(-(1.0 - 2.0 * X[:, 0] + 1.0 * X[:, 2])))
    y = rng.random(n) < p_true
    m = tvc.fit(X, y) | {"tol_px": 1.0}
    p = tvc.predict(m, X[:, None, :], np.ones((n, 1), bool))[:, 0]
    assert np.corrcoef(p, p_true)[0, 1] > 0.99
    # calibrated: of the samples predicted near p, a share p are positive
    rel = reliability(p, np.where(y, 0.0, 9.0), np.ones(n, bool), tol=1.0)
    assert rel["max_gap"] < 0.03, rel
    # an unknown pixel is 0, whatever its features
    assert tvc.predict(m, X[:2, None, :], np.zeros((2, 1), bool)).max() == 0


def test_a_model_of_other_features_is_refused():
    m = {"features": ["x"], "coef": [0], "bins": [[]], "tables": [[]], "bias": 0, "tol_px": 1}
    with pytest.raises(ValueError, match="features"):
        tvc.predict(m, np.zeros((1, 1, len(tvc.FEATURES))), np.ones((1, 1), bool))


def test_the_builtin_model_is_a_model_of_these_features():
    m = tvc.builtin_model()
    assert m and tuple(m["features"]) == tvc.FEATURES
    assert len(m["coef"]) == len(m["bins"]) == len(m["tables"]) == len(tvc.FEATURES)
    assert m["tol_px"] == 1.0 and m["fitted_on"]
    # a larger left-right error never raises the confidence, all else equal
    # at the fitted samples' typical values: no lr error term off, texture 3, distinct 0.5
    base = np.zeros(len(tvc.FEATURES))
    base[tvc.FEATURES.index("distinct")] = 0.5
    base[tvc.FEATURES.index("distinct_sq")] = 0.25
    base[tvc.FEATURES.index("texture")] = 3.0
    base[tvc.FEATURES.index("edge_dist")] = 1.0
    base[tvc.FEATURES.index("cost")] = 0.3
    out = []
    for e in (0.0, 1.0, 2.0, 3.0):
        x = base.copy()
        x[tvc.FEATURES.index("lr_error")] = e
        x[tvc.FEATURES.index("lr_error_sq")] = e * e
        x[tvc.FEATURES.index("lr_x_distinct")] = e * base[tvc.FEATURES.index("distinct")]
        out.append(tvc.predict(m, x[None, None], np.ones((1, 1), bool))[0, 0])
    assert all(a >= b - 1e-6 for a, b in zip(out, out[1:])), out
