"""The confidence rule for views with fewer partners than the paper's product needs."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from rigdata import audit, config
from rigdata.io.layout import TruthLayout, WorkLayout
from rigdata.stages import build_gt
from rigdata.stages.confidence import view_confidence

#: a small MVS grid for the tiny capture: a build in seconds
SMALL = ["mvs.width=160", "mvs.height=120", "mvs.num_planes=48"]


def _tiny_build(capture, work):
    """build-gt of ``capture`` into ``work`` with :data:`SMALL` and its truth calibration."""
    calib = TruthLayout.of_capture(capture).calibration
    return build_gt.run(config.build(None, SMALL), capture, work, calibration=calib, progress=False)


def test_view_confidence_rules():
    a = np.array([[0.9, 0.2]], np.float32)
    b = np.array([[0.8, 0.9]], np.float32)
    c = np.array([[0.1, 0.5]], np.float32)
    two, rule2 = view_confidence([a, b, c], [np.array([1.0, 0, 0])] * 3, 0.0, a.shape)
    assert np.allclose(two, [[0.72, 0.45]]) and "two largest" in rule2
    one, rule1 = view_confidence([a], [np.array([1.0, 0, 0])], 0.0, a.shape)
    assert np.allclose(one, a * a) and "one partner" in rule1  # as strict as two equal partners
    none, rule0 = view_confidence([], [], 0.0, a.shape)
    assert none.shape == a.shape and not none.any() and "no partner" in rule0
    three, rule3 = view_confidence([a, b, c], [np.array([1.0, 0, 0])] * 3, 0.0, a.shape, 3)
    assert np.allclose(three, [[0.8 * 0.1, 0.2 * 0.5]]) and "3 partners agree" in rule3
    # fewer partners than required: all of them must agree
    pair, rule_p = view_confidence([a, b], [np.array([1.0, 0, 0])] * 2, 0.0, a.shape, 3)
    assert np.allclose(pair, a * b) and "two largest" in rule_p


def test_partners_required_reads_the_timing_flags_sfm_wrote(tmp_path):
    from rigdata.io.jsonio import write_json
    from rigdata.stages.confidence import ConfidenceConfig, partners_required

    p = tmp_path / "calibration.json"
    write_json(p, {"views": {}, "stats": {"timing_flags": []}})
    assert partners_required(ConfidenceConfig(), p) == (2, False)
    write_json(p, {"views": {}, "stats": {"timing_flags": ["spread 9 ms > 1 ms"]}})
    assert partners_required(ConfidenceConfig(), p) == (3, True)
    assert partners_required(ConfidenceConfig(min_partners_timing=0), p) == (2, True)
    assert partners_required(ConfidenceConfig(min_partners=4), p) == (4, True)
    write_json(p, {"views": {}})  # a given calibration: no timing evidence
    assert partners_required(ConfidenceConfig(), p) == (2, False)


def test_a_capture_with_flagged_timing_needs_three_partners(tiny_capture, tmp_path, monkeypatch):
    """Where SfM flagged the capture's timing, the confidence needs
    confidence.min_partners_timing partners to agree: never more confident, recorded in the
    stage's stats and rules; min_partners_timing = 0 keeps two."""
    from rigdata.io.images import read_exr
    from rigdata.stages import confidence

    res = _tiny_build(tiny_capture, tmp_path / "w")
    lay = WorkLayout(tmp_path / "w")
    views = res.mvs.stats["views"]
    assert res.confidence.stats["partners_required"] == 2
    assert res.confidence.stats["timing_flagged"] is False
    two = {v: read_exr(lay.conf(v)) for v in views}
    real = confidence.partners_required
    monkeypatch.setattr(
        confidence,
        "partners_required",
        lambda cfg, path: (cfg.min_partners_timing or cfg.min_partners, True),
    )
    cfg = config.build(None, SMALL)["confidence"]
    got = confidence.run(cfg, tmp_path / "w", force=True, progress=False)
    assert got.stats["partners_required"] == 3 and got.stats["timing_flagged"]
    three = {v: read_exr(lay.conf(v)) for v in views}
    # never confident where two partners are not (the values below 0.5 may be: a speckle of
    # the two-partner map is 0 there, confidence.speckle_area)
    assert all(((three[v] >= 0.5) <= (two[v] >= 0.5)).all() for v in views)
    assert sum((three[v] >= 0.5).sum() for v in views) < sum((two[v] >= 0.5).sum() for v in views)
    assert any("3 partners agree" in p["rule"] for p in got.stats["per_view"].values())
    off = config.build(None, SMALL + ["confidence.min_partners_timing=0"])["confidence"]
    again = confidence.run(off, tmp_path / "w", progress=False)
    assert again.stats["partners_required"] == 2 and again.stats["timing_flagged"]
    for v in views:
        np.testing.assert_array_equal(read_exr(lay.conf(v)), two[v])
    assert real(cfg, lay.calibration) == (2, False)


def test_a_two_view_capture_gets_confidence_and_a_warning(small_capture, tmp_path, caplog):
    cap = tmp_path / small_capture.name
    shutil.copytree(small_capture, cap)
    m = json.loads((cap / "capture.json").read_text())
    m["views"] = [
        v for v in m["views"] if v["id"] in ("p1_wide", "p3_wide")
    ]  # two phones, 2x the baseline
    (cap / "capture.json").write_text(json.dumps(m))
    with caplog.at_level(logging.WARNING, logger="rigdata.stages.confidence"):
        r = build_gt.run(
            config.build(None),
            cap,
            tmp_path / "w",
            calibration=TruthLayout.of_capture(cap).calibration,
            progress=False,
        )
    warned = {
        v
        for v in ("p1_wide", "p3_wide")
        if any(v in rec.getMessage() and "1 partner" in rec.getMessage() for rec in caplog.records)
    }
    assert warned == {"p1_wide", "p3_wide"}
    for v, st in r.confidence.stats["per_view"].items():
        # measured 0.064 / 0.069 with the default ZNCC (these 448 x 336 images are upsampled
        # 2.25x to the MVS size, the window with them); the paper's SAD: 0.159
        assert st["partners"] == 1 and "one partner" in st["rule"] and st["coverage_0.5"] > 0.04, (
            v,
            st,
        )
    # and what it calls confident is right: within one plane of the truth
    s = audit.mvs_errors(tmp_path / "w", TruthLayout.of_capture(cap).root)["summary"]
    assert s["within_plane"] > 0.85, s  # measured 0.89 (the ten-view build's wide views: 0.93-0.96)


def test_quality_candidates_run_end_to_end_and_can_be_told_apart(tiny_capture, tmp_path):
    """mvs.cost = zncc, mvs.best_views_fraction, mvs.distinctiveness and
    confidence.min_distinctiveness: each runs through build-gt, writes what it says, and the
    distinctiveness gate only ever lowers the confidence."""
    from rigdata.errors import InputError
    from rigdata.io.images import read_exr
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import confidence

    calib = TruthLayout.of_capture(tiny_capture).calibration
    # the speckle filter off: a speckle of the ungated map is 0, and the same pixels gated below
    # 0.5 keep their value (confidence.speckle_area; tested on its own below)
    small = ["mvs.width=160", "mvs.height=120", "mvs.num_planes=48", "confidence.speckle_area=0"]
    base = build_gt.run(
        config.build(None, small), tiny_capture, tmp_path / "sad", calibration=calib, progress=False
    )
    ov = small + ["mvs.cost=zncc", "mvs.best_views_fraction=0.5", "mvs.distinctiveness=true"]
    cand = build_gt.run(
        config.build(None, ov), tiny_capture, tmp_path / "zncc", calibration=calib, progress=False
    )
    lay = WorkLayout(tmp_path / "zncc")
    views = cand.mvs.stats["views"]
    assert all(lay.distinct(v).is_file() for v in views)
    d = read_exr(lay.distinct(views[0]))
    assert d.min() >= 0 and d.max() <= 1 and 0.05 < d.mean() < 0.95
    # another cost: other depth maps (the option is not ignored)
    assert not np.array_equal(
        read_exr(lay.depth(views[0])), read_exr(WorkLayout(tmp_path / "sad").depth(views[0]))
    )
    s = audit.mvs_errors(tmp_path / "zncc", TruthLayout.of_capture(tiny_capture).root)["summary"]
    assert s["within_plane"] > 0.85 and s["coverage"] > 0.3, s
    before = {v: read_exr(lay.conf(v)) for v in views}
    gated = confidence.run(
        config.build(None, ov + ["confidence.min_distinctiveness=0.5"])["confidence"],
        tmp_path / "zncc",
    )
    after = {v: read_exr(lay.conf(v)) for v in views}
    assert all(np.all(after[v] <= before[v] + 1e-6) for v in views)
    assert (
        sum(float((after[v] < before[v] - 1e-3).mean()) for v in views) > 0
    )  # it does gate some pixels
    assert gated.stats["mean_coverage_0.5"] < cand.confidence.stats["mean_coverage_0.5"]
    # without the maps the gate is refused, naming the setting to turn on

    with pytest.raises(InputError, match="mvs.distinctiveness"):
        confidence.run(
            config.build(None, small + ["confidence.min_distinctiveness=0.5"])["confidence"],
            tmp_path / "sad",
        )
    assert base.confidence.stats["mean_coverage_0.5"] > 0


def test_the_edge_band_covers_both_sides_of_a_depth_jump_and_nothing_else():
    from rigdata.stages.confidence import near_depth_edge

    mvs_cfg = {"near_m": 0.2, "far_m": 100.0, "num_planes": 256}
    depth = np.full((40, 60), 10.0, np.float32)
    depth[:, 30:] = 1.0  # a jump of (1 - 0.1) / 0.0196 = 46 planes at x = 30
    depth[5:8, 5:8] = 10.2  # a small step of 0.1 plane: not an edge
    band = near_depth_edge(depth, mvs_cfg, 3, 4.0)
    cols = np.flatnonzero(band.any(0))
    assert cols.min() == 27 and cols.max() == 32 and band[:, 27:33].all()  # 3 px each side
    assert not band[:, :27].any() and not band[:, 33:].any()
    depth[20, 10] = 0  # unknown depth is not an edge by itself
    assert not near_depth_edge(depth, mvs_cfg, 3, 4.0)[18:23, 8:13].any()


def test_a_narrower_far_side_keeps_the_background_next_to_a_jump():
    """edge_band_far_px: the near side (the foreground, where fattening puts wrong depth)
    keeps the full band, the far side only its own width."""
    from rigdata.stages.confidence import near_depth_edge

    mvs_cfg = {"near_m": 0.2, "far_m": 100.0, "num_planes": 256}
    depth = np.full((40, 60), 10.0, np.float32)
    depth[:, 30:] = 1.0  # the foreground from x = 30
    for far, first in ((3, 27), (1, 29), (0, 30)):
        band = near_depth_edge(depth, mvs_cfg, 3, 4.0, far_px=far)
        cols = np.flatnonzero(band.any(0))
        assert cols.min() == first and cols.max() == 32, (far, cols)
        assert band[:, first:33].all()
    # a far side wider than the band is the band
    np.testing.assert_array_equal(
        near_depth_edge(depth, mvs_cfg, 3, 4.0, far_px=9), near_depth_edge(depth, mvs_cfg, 3, 4.0)
    )


def test_the_torch_backend_gives_the_numba_confidence(tiny_capture, tmp_path):
    """confidence.backend = "torch" (on the CPU) against the numba kernel, through the stage:
    the same maps to float rounding, the same rules; a CUDA device this machine lacks, or a
    device without the torch backend, is refused before any work."""
    pytest.importorskip("torch")
    from rigdata.errors import InputError
    from rigdata.io.images import read_exr
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import confidence

    res = _tiny_build(tiny_capture, tmp_path / "w")
    lay = WorkLayout(tmp_path / "w")
    views = res.mvs.stats["views"]
    want = {v: read_exr(lay.conf(v)) for v in views}
    for extra in (
        [],
        ["confidence.min_baseline_angle_deg=30"],
        ["confidence.edge_band_confirm=true"],
    ):
        cfg = config.build(None, SMALL + extra)["confidence"]
        ref = confidence.run(cfg, tmp_path / "w", force=True, progress=False)
        want = {v: read_exr(lay.conf(v)) for v in views}
        got = confidence.run(
            config.build(None, SMALL + extra + ["confidence.backend=torch"])["confidence"],
            tmp_path / "w",
            progress=False,
        )
        assert not got.reused
        for v in views:
            np.testing.assert_allclose(read_exr(lay.conf(v)), want[v], atol=1e-5)
            assert got.stats["per_view"][v]["rule"] == ref.stats["per_view"][v]["rule"]
        assert got.stats["mean_coverage_0.5"] > 0.1
    with pytest.raises(InputError, match="confidence.backend"):
        config.build(None, ["confidence.device=cuda"])
    import torch

    if not torch.cuda.is_available():
        bad = config.build(None, ["confidence.backend=torch", "confidence.device=cuda"])
        before = lay.record("confidence").read_bytes()
        with pytest.raises(InputError, match="confidence.device"):
            confidence.run(bad["confidence"], tmp_path / "w", force=True, progress=False)
        assert lay.record("confidence").read_bytes() == before  # nothing was touched


@pytest.fixture(scope="module")
def two_view_work(small_capture, tmp_path_factory):
    """A two-view capture (p1_wide, p3_wide of the small capture) built with the defaults."""
    tmp = tmp_path_factory.mktemp("twoview")
    cap = tmp / small_capture.name
    shutil.copytree(small_capture, cap)
    m = json.loads((cap / "capture.json").read_text())
    m["views"] = [v for v in m["views"] if v["id"] in ("p1_wide", "p3_wide")]
    (cap / "capture.json").write_text(json.dumps(m))
    calib = TruthLayout.of_capture(cap).calibration
    build_gt.run(config.build(None), cap, tmp / "w", calibration=calib, progress=False)
    return cap, tmp / "w"


def _reliability_of(cap, work):
    """The reliability (1 px of disparity to the partner) of both views' C over pixels with
    truth, pooled."""
    from rigdata.audit.mvs import truth_at_mvs
    from rigdata.audit.reliability import reliability
    from rigdata.io.calibration import load_calibration
    from rigdata.io.images import read_exr
    from rigdata.io.jsonio import read_json

    lay, truth = WorkLayout(work), TruthLayout.of_capture(cap)
    cams = read_json(lay.mvs_cameras)
    calib = load_calibration(lay.calibration)
    b = float(np.linalg.norm(calib["p1_wide"][1].center - calib["p3_wide"][1].center))
    cs, es = [], []
    for v in ("p1_wide", "p3_wide"):
        d, c = read_exr(lay.depth(v)), read_exr(lay.conf(v))
        t = truth_at_mvs(read_exr(truth.depth(v)), cams[v], d.shape)
        ok = t > 0
        inv = np.abs(1 / np.where(d > 0, d, 1) - 1 / np.where(ok, t, 1))
        es.append(np.where(d > 0, cams[v]["params"][0] * b * inv, np.inf)[ok])
        cs.append(c[ok])
    c, e = np.concatenate(cs), np.concatenate(es)
    return reliability(c, e, np.ones(c.shape, bool), tol=1.0)


def test_a_two_view_capture_gets_the_calibrated_confidence(two_view_work):
    """By default a one-partner view's C is the two-view model's probability of being within
    1 px; the MVS wrote its inputs; it is better calibrated than the square rule on the same
    depth."""
    from rigdata.stages import confidence as conf_stage

    cap, work = two_view_work
    lay = WorkLayout(work)
    for v in ("p1_wide", "p3_wide"):
        assert lay.distinct(v).is_file() and lay.texture(v).is_file()
        assert lay.conf_preband(v).is_file()
    rec = json.loads(lay.record("confidence").read_text())
    assert all("two-view model" in p["rule"] for p in rec["stats"]["per_view"].values())
    model = _reliability_of(cap, work)
    square = conf_stage.run(
        conf_stage.ConfidenceConfig(two_view_model=""), work, force=True, progress=False
    )
    assert all("square" in p["rule"] for p in square.stats["per_view"].values())
    old = _reliability_of(cap, work)
    # measured: ECE 0.074 against 0.309, largest gap 0.13 against 0.62 (small 448x336 images
    # upsampled to the MVS size: not what the model was fitted on)
    assert model["ece"] < 0.5 * old["ece"] and model["max_gap"] < 0.5 * old["max_gap"], (model, old)


def test_a_bad_two_view_model_is_refused_naming_the_file(two_view_work, tmp_path):
    from rigdata.errors import InputError
    from rigdata.geometry.two_view_confidence import builtin_model
    from rigdata.stages import confidence as conf_stage

    _, work = two_view_work
    good = builtin_model()
    cases = {
        "other.json": good | {"features": ["lr_error"]},
        "nan.json": good | {"coef": [float("nan")] * len(good["coef"])},
        "table.json": good | {"tables": [[1.0]] * len(good["tables"])},
        "list.json": [1, 2],
    }
    for name, doc in cases.items():
        p = tmp_path / name
        p.write_text(json.dumps(doc))
        with pytest.raises(InputError, match=name):
            conf_stage.run(
                conf_stage.ConfidenceConfig(two_view_model=str(p)), work, force=True, progress=False
            )


def test_a_one_partner_view_without_the_maps_keeps_the_square_rule(two_view_work, tmp_path, caplog):
    from rigdata.stages import confidence as conf_stage

    _, work = two_view_work
    w2 = tmp_path / "w"
    shutil.copytree(work, w2)
    WorkLayout(w2).texture("p1_wide").unlink()
    with caplog.at_level(logging.WARNING, logger="rigdata.stages.confidence"):
        r = conf_stage.run(conf_stage.ConfidenceConfig(), w2, force=True, progress=False)
    assert "square" in r.stats["per_view"]["p1_wide"]["rule"]
    assert "two-view model" in r.stats["per_view"]["p3_wide"]["rule"]
    assert any(
        "p1_wide" in m.getMessage() and "no distinctiveness" in m.getMessage()
        for m in caplog.records
    )


def test_free_space_violations_zero_the_points_a_confident_partner_saw_through(
    tiny_capture, tmp_path
):
    """confidence.free_space_violations = 1: every view's confidence is the one without it, set
    to 0 exactly where a partner, confident before the pass, saw through the view's point
    (rigdata.geometry.consistency.free_space_violation); recorded per view; off by default."""
    from rigdata.geometry.camera import PinholeCamera
    from rigdata.geometry.consistency import free_space_violation
    from rigdata.geometry.depth_edges import plane_spacing
    from rigdata.io.calibration import load_calibration
    from rigdata.io.images import read_exr
    from rigdata.io.jsonio import read_json
    from rigdata.stages import confidence

    nospeck = ["confidence.speckle_area=0"]  # the pass alone (the speckles come after it)
    calib0 = TruthLayout.of_capture(tiny_capture).calibration
    res = build_gt.run(
        config.build(None, SMALL + nospeck),
        tiny_capture,
        tmp_path / "w",
        calibration=calib0,
        progress=False,
    )
    lay = WorkLayout(tmp_path / "w")
    views = res.mvs.stats["views"]
    assert "free_space_removed" not in next(iter(res.confidence.stats["per_view"].values()))
    before = {v: read_exr(lay.conf(v)) for v in views}
    cfg = config.build(None, SMALL + nospeck + ["confidence.free_space_violations=1"])["confidence"]
    got = confidence.run(cfg, lay.root, progress=False)
    assert not got.reused
    margin = 2.0 * plane_spacing(read_json(lay.record("mvs"))["config"])
    calib = load_calibration(lay.calibration)
    cams = {v: PinholeCamera.from_json(x) for v, x in read_json(lay.mvs_cameras).items()}
    depth = {v: read_exr(lay.depth(v)) for v in views}
    removed, hits = 0, {}
    for v in views:
        after = read_exr(lay.conf(v))
        hit = np.zeros(after.shape, bool)
        for o in views:
            if o != v and np.linalg.norm(calib[o][1].center - calib[v][1].center) >= 0.05:
                hit |= free_space_violation(
                    depth[v],
                    cams[v],
                    calib[v][1],
                    depth[o],
                    before[o],
                    cams[o],
                    calib[o][1],
                    margin,
                    0.5,
                )
        np.testing.assert_array_equal(after, np.where(hit, 0, before[v]))
        frac = got.stats["per_view"][v]["free_space_removed"]
        assert frac == pytest.approx(float((hit & (before[v] >= 0.5)).mean()))
        removed += (hit & (before[v] >= 0.5)).sum()
        hits[v] = hit
    # with the truth calibration and a good MVS next to nothing is seen through; a block of one
    # view's depth pulled nearer lies in space its partners saw through
    assert 0 < removed < 0.02 * sum(b.size for b in before.values())
    v0 = views[0]
    depth[v0] = depth[v0].copy()
    depth[v0][40:80, 50:110] *= 0.25  # well beyond the margin (2 of the tiny grid's 48 planes)
    per_view = {v: {} for v in views}
    partners = {
        v: [
            o
            for o in views
            if o != v and np.linalg.norm(calib[o][1].center - calib[v][1].center) >= 0.05
        ]
        for v in views
    }
    pulled = confidence._free_space(
        cfg, views, partners, before, depth, cams, calib, per_view, margin
    )
    moved = pulled[v0][40:80, 50:110] != before[v0][40:80, 50:110]
    assert (pulled[v0][40:80, 50:110][moved] == 0).all()
    assert moved.mean() > 0.5 * (before[v0][40:80, 50:110] > 0).mean()


def test_confident_speckles_become_unknown_by_default(tiny_capture, tmp_path):
    """confidence.speckle_area (rigdata's default 1e-4): every multi-partner view's small
    confident segments are 0 (rigdata.geometry.consistency.confident_speckles), the rest as
    without it; recorded per view; 0 = off."""
    from rigdata.io.images import read_exr
    from rigdata.stages import confidence

    big = ["confidence.speckle_area=0.002"]  # 38 px of the tiny grid (1e-4 would be 2)
    res = build_gt.run(
        config.build(None, SMALL + big),
        tiny_capture,
        tmp_path / "w",
        calibration=TruthLayout.of_capture(tiny_capture).calibration,
        progress=False,
    )
    lay = WorkLayout(tmp_path / "w")
    views = res.mvs.stats["views"]
    on = {v: read_exr(lay.conf(v)) for v in views}
    removed = [res.confidence.stats["per_view"][v]["speckles_removed"] for v in views]
    off_cfg = config.build(None, SMALL + ["confidence.speckle_area=0"])["confidence"]
    off = confidence.run(off_cfg, lay.root, progress=False)
    assert not off.reused and "speckles_removed" not in off.stats["per_view"][views[0]]
    for v, r in zip(views, removed, strict=True):
        plain = read_exr(lay.conf(v))
        gone = (plain >= 0.5) & (on[v] == 0)
        assert r == pytest.approx(float(gone.mean()))
        np.testing.assert_array_equal(on[v], np.where(gone, 0, plain))
    assert sum(removed) > 0


def test_partners_outside_their_bands_confirm_an_edge_band_but_not_a_fattened_halo(
    tiny_capture, tmp_path
):
    """confidence.edge_band_confirm: every view's MVS depth replaced by its exact truth with a
    3 px halo of the nearer surface around every silhouette (the fattening a window cost makes,
    in every view alike, so the partners' halos agree with one another). The band's pixels
    whose partners confirm them from outside their own bands come back: more coverage than the
    whole band cut, the pixels outside the band and inside its core as before. The halo does
    not: its pixels are supported by the partners' halos only, which lie in their bands."""
    import cv2

    from rigdata.audit.mvs import truth_at_mvs
    from rigdata.geometry.depth_edges import plane_spacing
    from rigdata.io.files import sha256_file
    from rigdata.io.images import read_exr, write_exr
    from rigdata.io.jsonio import read_json, write_json
    from rigdata.stages import confidence
    from rigdata.stages.confidence import near_depth_edge

    res = _tiny_build(tiny_capture, tmp_path / "w")
    lay, truth = WorkLayout(tmp_path / "w"), TruthLayout.of_capture(tiny_capture)
    views = res.mvs.stats["views"]
    mvs_cfg = read_json(lay.record("mvs"))["config"]
    spacing = plane_spacing(mvs_cfg)
    cams = read_json(lay.mvs_cameras)
    true, fat = {}, {}
    for v in views:
        shape = read_exr(lay.depth(v)).shape
        true[v] = truth_at_mvs(read_exr(truth.depth(v)), cams[v], shape).astype(np.float32)
        # the nearer depth spreads 3 px (a min filter over the known depths)
        near = cv2.erode(np.where(true[v] > 0, true[v], 1e9).astype(np.float32), np.ones((7, 7)))
        fat[v] = np.where(true[v] > 0, near, 0).astype(np.float32)
        write_exr(lay.depth(v), fat[v])
    # the MVS's record names the new maps, as if the MVS had made them
    rec = read_json(lay.record("mvs"))
    rec["outputs"] |= {lay.rel(lay.depth(v)): sha256_file(lay.depth(v)) for v in views}
    write_json(lay.record("mvs"), rec)
    wrong = {  # the halo: more than the band's jump off
        v: (fat[v] > 0)
        & (
            np.abs(1 / np.where(fat[v] > 0, fat[v], 1) - 1 / np.where(true[v] > 0, true[v], 1))
            > 4 * spacing
        )
        for v in views
    }

    def build(extra):
        # no speckle filter: a speckle next to the band may join a confirmed segment
        cfg = config.build(None, SMALL + ["confidence.speckle_area=0"] + extra)["confidence"]
        got = confidence.run(cfg, lay.root, force=True, progress=False)
        return got, {v: read_exr(lay.conf(v)) for v in views}

    _, cut = build(["confidence.edge_band_confirm=false"])
    on_res, on = build(["confidence.edge_band_confirm=true", "confidence.edge_band_core_px=2"])
    _, none = build(["confidence.edge_band_px=0"])
    _, core_only = build(["confidence.edge_band_px=2"])  # the core alone cut, no confirmation
    gained = wrong_cut = wrong_on = wrong_none = wrong_core = 0
    for v in views:
        band = near_depth_edge(fat[v], mvs_cfg, 5, 4.0)
        core = near_depth_edge(fat[v], mvs_cfg, 2, 4.0)
        np.testing.assert_array_equal(on[v][~band], cut[v][~band])  # outside the band: as before
        assert not (on[v][core] > 0).any() and not (cut[v][band] > 0).any()
        assert (on[v] <= none[v] + 1e-6).all()  # never above the confidence before the band
        gained += int(((on[v] >= 0.5) & band).sum())
        wrong_cut += int(((cut[v] >= 0.5) & wrong[v]).sum())
        wrong_on += int(((on[v] >= 0.5) & wrong[v]).sum())
        wrong_none += int(((none[v] >= 0.5) & wrong[v]).sum())
        wrong_core += int(((core_only[v] >= 0.5) & wrong[v]).sum())
        stats = on_res.stats["per_view"][v]
        assert stats["edge_band_fraction"] == pytest.approx(float(band.mean()))
        assert 0 <= stats["edge_band_confirmed"] <= 1
    halo = sum(int(w.sum()) for w in wrong.values())
    n = sum(v.size for v in fat.values())
    assert gained > 0.04 * n, gained / n  # the band comes back where the partners confirm it
    assert wrong_none > 0.5 * halo  # without a band the views confirm one another's halos
    # of the pixels the confirmation brings back, at most 3 % are the halo; cutting only the
    # band's core instead lets ten times as many of the halo's pixels through
    assert wrong_on - wrong_cut <= 0.03 * gained, (wrong_cut, wrong_on, gained)
    assert wrong_on < 0.2 * wrong_core, (wrong_on, wrong_core)
