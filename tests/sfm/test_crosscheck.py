"""The cross-checks against a wrong SfM minimum, on synthetic rigs with exact truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rigdata.audit.sfm import calibration_views
from rigdata.geometry.camera import Pose
from rigdata.geometry.rig_ba import rig_bundle_adjust
from rigdata.io.capture import load_capture
from rigdata.io.jsonio import read_json
from rigdata.sfm.crosscheck import (
    attempt_agreement,
    capture_sync,
    residual_profile,
    rig_offsets,
    row_drift,
    split_agreement,
)
from tests.geometry.test_rig_ba import _truth_problem


def _adjust(prob, iters=30):
    return rig_bundle_adjust(
        prob, focal_sigma=0.01, principal_point_sigma_px=4.0, max_iterations=iters
    )


def test_rig_offsets_measure_a_bent_tele(tiny_capture):
    cap = load_capture(tiny_capture)
    views = calibration_views(read_json(tiny_capture / "truth/calibration.json"))
    exact = rig_offsets(cap, views)
    assert set(exact) == {"p0", "p1", "p2", "p3", "p4"}
    assert all(o["offset_mm"] < 1e-6 and o["rotation_deg"] < 1e-6 for o in exact.values())
    # the p3 tele moved 3 mm along its own x axis and turned 0.2 deg: the check sees both
    cam, p = views["p3_tele"]
    c = np.cos(np.radians(0.2)), np.sin(np.radians(0.2))
    turn = Pose(np.array([[c[0], -c[1], 0], [c[1], c[0], 0], [0, 0, 1]]), np.zeros(3))
    views["p3_tele"] = (cam, turn @ Pose(p.R, p.t + [0.003, 0, 0]))
    bent = rig_offsets(cap, views)
    assert bent["p3"]["rotation_deg"] == pytest.approx(0.2, abs=1e-6)
    assert bent["p3"]["offset_mm"] == pytest.approx(3.0, rel=0.2)
    assert bent["p1"]["offset_mm"] < 1e-6


def test_residual_profile_finds_the_view_that_fits_worse():
    rng = np.random.default_rng(0)
    obs_cam = np.repeat(np.arange(4), 500)
    r = np.abs(rng.normal(0, 0.3, len(obs_cam)))
    r[obs_cam == 2] *= 3
    prof = residual_profile(r, obs_cam, ["a", "b", "c", "d"])
    assert prof["worst_view"] == "c" and prof["worst_ratio"] > 2
    assert all(0.7 < prof["views"][v]["ratio"] < 1.3 for v in "abd")
    assert prof["views"]["c"]["observations"] == 500


def test_residual_profile_pools_each_kind_of_view_on_its_own():
    """Teles whose residuals are all 1.8x the wides' (keypoints aligned to a wide reference) are
    no outliers among the teles; a tele 3x its kind still is."""
    rng = np.random.default_rng(1)
    obs_cam = np.repeat(np.arange(6), 500)
    kinds = ["wide", "tele"] * 3
    r = np.abs(rng.normal(0, 0.1, len(obs_cam)))
    r[np.isin(obs_cam, [1, 3, 5])] *= 1.8
    vids = ["w0", "t0", "w1", "t1", "w2", "t2"]
    pooled = residual_profile(r, obs_cam, vids)
    assert pooled["views"]["t0"]["ratio"] > 1.3  # against every view: the teles stand out
    by_kind = residual_profile(r, obs_cam, vids, kinds=kinds)
    assert all(0.85 < d["ratio"] < 1.15 for d in by_kind["views"].values())
    assert by_kind["kind_median_px"]["tele"] > 1.6 * by_kind["kind_median_px"]["wide"]
    r[obs_cam == 3] *= 3
    worse = residual_profile(r, obs_cam, vids, kinds=kinds)
    assert worse["worst_view"] == "t1" and worse["worst_ratio"] > 2


def test_row_drift_finds_the_view_read_out_while_the_rig_turned():
    """A view whose residuals grow steadily from its top row to its bottom (a rolling shutter
    while the rig turned) stands out; noise alone gives a chi-square near its degrees of
    freedom."""
    rng = np.random.default_rng(1)
    n = 800
    obs_cam = np.repeat(np.arange(3), n)
    uv = np.stack([rng.uniform(0, 640, 3 * n), rng.uniform(0, 480, 3 * n)], 1)
    res = rng.normal(0, 0.3, (3 * n, 2))  # predicted minus observed
    heights = {"a": 480, "b": 480, "c": 480}
    still = row_drift(res, uv, obs_cam, ["a", "b", "c"], heights)
    assert still["dof"] == 6 and still["p"] > 1e-3 and still["chi2"] < 25
    assert all(d["drift_px"] < 0.15 for d in still["views"].values())
    # view b: the observed x runs 1.2 px further right at the bottom row than at the top
    yb = uv[obs_cam == 1, 1] / 480 - 0.5
    res[obs_cam == 1, 0] -= 1.2 * yb
    d = row_drift(res, uv, obs_cam, ["a", "b", "c"], heights)
    assert d["worst_view"] == "b" and d["worst_drift_px"] == pytest.approx(1.2, abs=0.1)
    assert d["views"]["b"]["drift_xy_px"][0] == pytest.approx(1.2, abs=0.1)
    assert d["views"]["b"]["t"] > 20 and d["p"] < 1e-30
    assert d["views"]["a"] == still["views"]["a"]
    # a focal length 0.1 % off and a roll of 0.05 deg (view c) grow over the rows too, but as a
    # similarity: not a drift
    s, t = 1e-3, np.radians(0.05)
    m = obs_cam == 2
    x, y = uv[m, 0] - 320, uv[m, 1] - 240
    sim = res.copy()
    sim[m] -= np.stack([s * x - t * y, s * y + t * x], 1)  # observed = predicted + that
    ds = row_drift(
        sim, uv, obs_cam, ["a", "b", "c"], heights, widths={"a": 640, "b": 640, "c": 640}
    )
    assert ds["views"]["c"]["t"] < 4 and ds["views"]["c"]["drift_px"] < 0.15
    assert ds["worst_view"] == "b"
    # too few observations: no figure for that view
    few = row_drift(res[:20], uv[:20], obs_cam[:20], ["a"], {"a": 480})
    assert few["views"] == {} and few["worst_view"] is None and few["p"] == 1.0


def test_row_drift_floor_keeps_a_small_systematic_drift_of_precise_keypoints_quiet():
    """Precise residuals (0.05 px) make a 0.08 px drift, the structure a clean capture keeps,
    'significant'; the floor on the standard error (in quadrature) keeps it at noise level,
    while a drift of a rig that moved (1 px) still stands out."""
    rng = np.random.default_rng(2)
    n = 800
    obs_cam = np.zeros(n, int)
    uv = np.stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)], 1)
    y = uv[:, 1] / 480 - 0.5
    res = rng.normal(0, 0.05, (n, 2))
    res[:, 0] -= 0.08 * y
    bare = row_drift(res, uv, obs_cam, ["a"], {"a": 480})
    floored = row_drift(res, uv, obs_cam, ["a"], {"a": 480}, floor_px=0.03)
    assert bare["views"]["a"]["t"] > 10
    assert floored["views"]["a"]["t"] < 3.5
    se0, se1 = bare["views"]["a"]["se_xy_px"][0], floored["views"]["a"]["se_xy_px"][0]
    assert se1 == pytest.approx(np.hypot(se0, 0.03))
    assert floored["views"]["a"]["drift_px"] == bare["views"]["a"]["drift_px"]
    res[:, 0] -= 1.0 * y
    moved = row_drift(res, uv, obs_cam, ["a"], {"a": 480}, floor_px=0.03)
    assert moved["views"]["a"]["t"] > 25 and moved["p"] < 1e-30


def test_capture_sync_reads_the_recorded_exposure_starts():
    frames = {
        "p2_wide": {"offset_ms": 0.0},
        "p0_wide": {"offset_ms": -4.5},
        "p4_tele": {"offset_ms": 6.0},
    }
    s = capture_sync({"frames": frames})
    assert s["spread_ms"] == pytest.approx(10.5)
    assert s["earliest"] == ["p0_wide", -4.5] and s["latest"] == ["p4_tele", 6.0]
    # nothing recorded, one view, or values that are not numbers: no figure
    assert capture_sync({}) is None and capture_sync({"frames": {"a": {"offset_ms": 1.0}}}) is None
    bad = {"frames": {"a": {"offset_ms": "soon"}, "b": {"offset_ms": float("nan")}, "c": 3}}
    assert capture_sync(bad) is None


def _moved(views, vid, dz_m=0.0, turn_deg=0.0):
    """``views`` with ``vid``'s camera moved ``dz_m`` along its own optical axis and turned."""
    out = dict(views)
    cam, p = views[vid]
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    turn = Pose(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.zeros(3))
    out[vid] = (cam, turn @ Pose(p.R, p.t - np.array([0, 0, dz_m])))
    return out


def test_two_attempts_disagree_by_what_moved_and_not_by_the_gauge(tiny_capture):
    views = calibration_views(read_json(tiny_capture / "truth/calibration.json"))
    # the same solution in another world frame (the gauge of another mapping attempt)
    g = Pose(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float), np.array([0.3, -0.1, 2.0]))
    other = {v: (cam, p @ g) for v, (cam, p) in views.items()}
    same = attempt_agreement(views, other, "p2_wide")
    assert same["max"]["centre_mm"] < 1e-6 and same["max"]["rotation_deg"] < 1e-6
    assert "p2_wide" not in same["views"] and len(same["views"]) == len(views) - 1
    apart = attempt_agreement(views, _moved(other, "p3_wide", dz_m=0.008, turn_deg=0.3), "p2_wide")
    assert apart["views"]["p3_wide"]["centre_mm"] == pytest.approx(8.0, rel=1e-6)
    assert apart["views"]["p3_wide"]["rotation_deg"] == pytest.approx(0.3, rel=1e-6)
    assert apart["views"]["p1_wide"]["centre_mm"] < 1e-6
    assert attempt_agreement(views, {}, "p2_wide")["views"] == {}


def test_a_retried_attempt_that_disagrees_is_flagged_by_view_and_bound(tiny_capture):
    from types import SimpleNamespace

    from rigdata.stages.sfm import SfmConfig, _attempt_flags

    views = calibration_views(read_json(tiny_capture / "truth/calibration.json"))
    ss = SimpleNamespace(cfg=SfmConfig(), centre=SimpleNamespace(id="p2_wide"))
    stats: dict = {}
    sols = [(1, _moved(views, "p3_wide", dz_m=0.011)), (2, views)]
    flags = _attempt_flags(ss, 2, stats, sols)
    assert len(flags) == 1  # only p3's wide moved (its tele did not)
    assert "view p3_wide centre, two mapping attempts (attempt 1): 11 mm apart" in flags[0]
    assert "sfm.max_attempt_centre_mm" in flags[0]
    assert stats["attempt_agreement"][0]["attempt"] == 1
    # within the bounds, one attempt only, or the bound off: no flag
    near = [(1, _moved(views, "p3_wide", dz_m=0.003)), (2, views)]
    assert _attempt_flags(ss, 2, {}, near) == []
    assert _attempt_flags(ss, 2, {}, [(2, views)]) == []
    off = SimpleNamespace(cfg=SfmConfig(max_attempt_centre_mm=0), centre=ss.centre)
    assert _attempt_flags(off, 2, {}, sols) == []


def test_a_third_attempt_outvotes_the_one_that_disagrees(tiny_capture):
    from types import SimpleNamespace

    from rigdata.stages.sfm import SfmConfig, _attempt_disagreement, _attempt_flags

    views = calibration_views(read_json(tiny_capture / "truth/calibration.json"))
    ss = SimpleNamespace(cfg=SfmConfig(), centre=SimpleNamespace(id="p2_wide"))
    wrong = _moved(views, "p3_wide", dz_m=0.047, turn_deg=0.35)
    assert _attempt_disagreement(ss, 2, [(1, wrong), (2, views)])
    assert not _attempt_disagreement(ss, 2, [(1, _moved(views, "p3_wide", dz_m=0.002)), (2, views)])
    # attempt 3 (a tie-break) lands where attempt 2 did: 2 against 1, the kept one passes
    stats: dict = {}
    third = _moved(views, "p1_wide", dz_m=0.001)
    assert _attempt_flags(ss, 2, stats, [(1, wrong), (2, views), (3, third)]) == []
    assert stats["attempt_vote"] == {"agreeing": 2, "disagreeing": 1, "outvoted": True}
    assert [r["within_bounds"] for r in stats["attempt_agreement"]] == [False, True]
    # it lands where attempt 1 did, or somewhere else: no majority for the kept one, flagged
    for other in (wrong, _moved(views, "p4_wide", dz_m=0.03)):
        stats = {}
        flags = _attempt_flags(ss, 2, stats, [(1, wrong), (2, views), (3, other)])
        assert flags and all("two mapping attempts" in f for f in flags)
        assert stats["attempt_vote"]["outvoted"] is False


def test_timing_flags_name_the_views_and_the_bound():
    from rigdata.stages.sfm import SfmConfig, timing_flags

    sync = capture_sync({"frames": {"p2_wide": {"offset_ms": 0.0}, "p3_wide": {"offset_ms": 9.0}}})
    drifting = {"worst_view": "p1_tele", "worst_drift_px": 0.4, "chi2": 90.0, "dof": 20, "p": 1e-10}
    flags = timing_flags({"sync": sync, "rolling": drifting}, SfmConfig())
    assert len(flags) == 2
    assert (
        "9 ms apart" in flags[0] and "p3_wide" in flags[0] and "sfm.max_sync_spread_ms" in flags[0]
    )
    assert "view p1_tele" in flags[1] and "sfm.max_row_drift_px" in flags[1]
    assert "sfm.row_drift_p" in flags[1]
    # a significant drift too small to matter, or a large one the noise explains: no flag
    small = drifting | {"worst_drift_px": 0.05}
    chance = drifting | {"p": 0.2}
    assert timing_flags({"rolling": small}, SfmConfig()) == []
    assert timing_flags({"rolling": chance}, SfmConfig()) == []
    off = SfmConfig(max_sync_spread_ms=0, max_row_drift_px=0)
    assert timing_flags({"sync": sync, "rolling": drifting}, off) == []
    assert timing_flags({}, SfmConfig()) == []


def test_the_halves_disagree_as_the_covariance_says():
    """Over independent problems, the two halves' disagreement on each phone's centre matches the
    covariance of the solution: each half has twice its variance, their difference four times."""
    ratios = []
    for seed in range(4):
        truth, _ = _truth_problem(seed=seed, n_points=1200)
        res = _adjust(truth)
        cfr = [Pose(R, t) for R, t in zip(truth.cam_from_rig_R, truth.cam_from_rig_t, strict=True)]
        vids = [f"c{i}" for i in range(len(cfr))]
        sp = split_agreement(truth, res, cfr, vids, lambda p: _adjust(p, 15), seed=seed)
        assert sp["points_per_half"] == [600, 600]
        for i, v in enumerate(vids):
            g = int(truth.cam_phone[i])
            if g == truth.fixed_phone:
                assert sp["views"][v]["centre_mm"] == pytest.approx(0.0, abs=1e-9)
                continue
            # the centre's covariance through the phone's pose: c = -R^T t (the wide's)
            R, t = res.rig_R[g], res.rig_t[g]
            J = np.hstack([-R.T @ _skew_of(t), -R.T])  # d c / d (rotation vector, t)
            var = np.trace(J @ res.pose_cov[g] @ J.T) * 1e6
            if truth.cam_from_rig_t[i].any():
                continue  # the tele: the same phone pose, the wide's ratio suffices
            ratios.append(sp["views"][v]["centre_mm"] ** 2 / (4 * var))
    # E[ratio] = 1 (a chi-square over its dof); the median of 16 such within a factor of 3
    assert 1 / 3 < np.median(ratios) < 3, ratios


def _skew_of(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def test_too_few_points_are_not_halved():
    truth, _ = _truth_problem(n_points=30)
    sub = dataclasses.replace(truth)
    sp = split_agreement(sub, _adjust(sub), [], [], _adjust)
    assert sp["views"] == {} and "too few" in sp["note"]
