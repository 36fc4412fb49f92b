"""Moving objects found in a rig adjustment (rigdata.sfm.moving), on synthetic rigs with exact
truth (tests.geometry.test_rig_ba's)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np

from rigdata.geometry.rig_ba import rig_bundle_adjust
from rigdata.sfm.moving import clusters, moving_bodies, view_instants
from tests.geometry.test_rig_ba import _errors, _moving, _perturbed, _truth_problem


def _adjust(prob, iters=60):
    return rig_bundle_adjust(
        prob, focal_sigma=0.01, principal_point_sigma_px=4.0, max_iterations=iters
    )


def _solved(speed: float, seed: int = 6):
    """A static adjustment of a capture whose object moved at ``speed`` m/s: (truth, its
    problem without bodies, the solution, each observation's instant, the object's points)."""
    truth, rng = _truth_problem(seed=seed, n_points=2500, noise_px=0.0)
    prob, _ = _moving(truth, rng, speed)
    obj = prob.point_body == 0
    start = dataclasses.replace(_perturbed(prob, rng), point_body=None, obs_body_time=None)
    return truth, start, _adjust(start), prob.obs_body_time, obj


def test_the_moving_object_is_found_and_nothing_else():
    truth, prob, res, tb, obj = _solved(1.5)
    found = moving_bodies(prob, res, tb, _adjust, k=16, inflation=1.0)
    moved = np.zeros(len(obj), bool)
    moved[found["points"]] = True
    # the object's clusters, and (almost) only them: k-means may mix a few points in
    assert (moved & obj).sum() >= 0.9 * obj.sum(), ((moved & obj).sum(), obj.sum())
    assert (moved & ~obj).sum() <= 0.2 * moved.sum(), ((moved & ~obj).sum(), moved.sum())
    # fitted on its own, the body's velocity is the object's (1.5 m/s) and beyond the bound
    assert 1.2 < found["body"]["speed_mps"] < 1.8 and found["body"]["chi2"] > found["chi2_bound"]
    assert found["moving"] and found["candidates"]
    # the rest of the scene is informative: no second group moved against the object
    assert not found.get("second", {}).get("left_out"), found.get("second")
    # left out, the adjustment comes back to the truth
    kept = np.flatnonzero(~moved)
    keep = np.isin(prob.obs_point, kept)
    index = -np.ones(len(moved), int)
    index[kept] = np.arange(len(kept))
    sub = dataclasses.replace(
        prob,
        obs_cam=prob.obs_cam[keep],
        obs_point=index[prob.obs_point[keep]],
        obs_uv=prob.obs_uv[keep],
        points=prob.points[kept],
    )
    before, after = _errors(res, truth)[1], _errors(_adjust(sub), truth)[1]
    assert after < 0.5 and after < 0.3 * before, (before, after)


def test_a_static_scene_with_unsynchronised_phones_moves_nowhere():
    _, prob, res, tb, _ = _solved(0.0, seed=7)
    found = moving_bodies(prob, res, tb, _adjust, k=16, inflation=1.0)
    assert found["moving"] == [] and len(found["points"]) == 0 and "body" not in found
    # every cluster moved alike with every other: no candidate body to fit
    assert found["max_alike_chi2"] < found["chi2_bound"] and found["alike_with_all"] == 16


def test_clusters_are_compact_and_deterministic():
    rng = np.random.default_rng(0)
    a = rng.normal([0.3, 0.2, 2.0], 0.02, (200, 3))
    b = rng.normal([-0.5, 0.0, 8.0], 0.05, (300, 3))
    lab = clusters(np.vstack([a, b]), 2, seed=1)
    assert len(set(lab[:200])) == 1 and len(set(lab[200:])) == 1 and lab[0] != lab[-1]
    assert np.array_equal(lab, clusters(np.vstack([a, b]), 2, seed=1))


def test_view_instants_are_the_exposure_middles():
    views = [SimpleNamespace(id=v) for v in ("p0_wide", "p0_tele", "p1_wide")]
    frames = {
        "p0_wide": {"offset_ms": 1.0, "exposure_time_ns": 4_000_000},
        "p0_tele": {"offset_ms": 1.0, "exposure_time_ns": 4_000_000},
        "p1_wide": {"offset_ms": -2.0},  # no exposure time: its start
    }
    got = view_instants(SimpleNamespace(views=views, metadata={"frames": frames}))
    assert got == {"p0_wide": 0.003, "p0_tele": 0.003, "p1_wide": -0.002}
    # a view without its start, a start that is not a number, nothing recorded: None
    for bad in (
        {"p0_wide": frames["p0_wide"], "p0_tele": frames["p0_tele"]},
        frames | {"p1_wide": {"offset_ms": "soon"}},
        frames | {"p1_wide": {"offset_ms": float("nan")}},
        frames | {"p1_wide": 3},
    ):
        assert view_instants(SimpleNamespace(views=views, metadata={"frames": bad})) is None
    assert view_instants(SimpleNamespace(views=views, metadata={})) is None
