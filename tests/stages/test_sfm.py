"""SfM: accuracy on a simulated capture, the --calibration path, clear failures, the audit."""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from rigdata import audit
from rigdata.cli import main
from rigdata.errors import InputError, StageError
from rigdata.geometry.camera import Pose, quat_to_rotmat
from rigdata.io.atomic import write_marker
from rigdata.io.images import read_png, write_png
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.io.layout import WorkLayout
from rigdata.sim import simulate as sim
from rigdata.stages import sfm

KEEP_FLAGGED = sfm.SfmConfig(accept_uncertain=True)


@pytest.fixture(scope="module")
def sfm_capture(tmp_path_factory):
    """A `small` capture (seed 2) and its SfM work folder. Issue 29's bounds flag some good
    `small` solutions: the tests that use this capture are not about those flags, so a flagged
    solution is kept (and its accuracy still checked by the test below)."""
    out = tmp_path_factory.mktemp("sfm")
    cap = sim.run(out / "caps", count=1, seed=2, preset="small", progress=False)[0]
    res = sfm.run(KEEP_FLAGGED, out / "work", capture=cap)
    return cap, res


def test_sfm_small_capture_is_accurate(sfm_capture):
    cap, res = sfm_capture
    doc = read_json(res.calibration)
    assert schema_errors(doc, "calibration") == []
    assert res.stats["registered_views"] == 10 and res.stats["metric"]
    assert res.stats["mean_reprojection_error_px"] < 1.0
    assert res.stats["num_tracks"] > 300
    rep = audit.run(res.work, cap / "truth")
    s = rep.sections["sfm"]["summary"]
    # small (448x336) images: looser than the paper-preset targets (0.1 deg, 2 mm, 0.5 %),
    # which `pytest -m slow` checks on paper captures
    assert s["max_rotation_deg"] < 0.3, s
    assert s["max_centre_mm"] < 15, s
    assert s["max_abs_focal_pct"] < 0.5, s
    assert (res.work / "sfm/preview.png").is_file() and (res.work / "audit.json").is_file()
    # the keypoints were refined (sfm.refine_tracks): most observations moved, by sub-pixels
    tr = doc["stats"]["track_refinement"]
    assert tr["moved"] > 0.8 * tr["aligned"] > 0 and 0.05 < tr["median_shift_px"] < 1.0
    # the refined keypoints fit a third as far off as SIFT's (whose median is 0.15-0.2 px; the
    # model's mean error, SIFT's keypoints at the solution, about 0.3 px)
    assert tr["median_residual_px"] < 0.12
    assert tr["median_residual_px"] < 0.5 * doc["stats"]["mean_reprojection_error_px"]
    assert doc["stats"]["residuals"]["median_px"] == pytest.approx(tr["median_residual_px"])
    # the covariance: every view's standard deviations; per phone its two views' joint (f, cx,
    # cy) covariance, symmetric and positive semi-definite, its blocks the views' own
    unc = doc["stats"]["uncertainty"]
    assert set(unc["views"]) == {v["id"] for v in read_json(cap / "capture.json")["views"]}
    assert len(unc["pairs"]) == 5
    for p in unc["pairs"]:
        C = np.array(p["cov_px2"])
        assert C.shape == (6, 6) and np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > -1e-9
        a, b = p["views"]
        assert np.allclose(C[:3, :3], unc["views"][a]["intrinsics_cov_px2"])
        assert np.allclose(C[3:, 3:], unc["views"][b]["intrinsics_cov_px2"])
        assert 0 < C[0, 0] and abs(C[2, 5]) > 0  # the cross terms are there
    import pycolmap

    rec = pycolmap.Reconstruction(str(res.model_dir))
    assert rec.num_reg_images() == 10 and rec.num_points3D() == res.stats["num_tracks"]


def test_a_capture_whose_phones_shot_apart_is_flagged_not_failed(sfm_capture, tmp_path):
    """The capture's recorded exposure starts (metadata.frames, as import and simulate --realism
    motion write them) spread over 10 ms: SfM passes, with a timing flag naming the views and the
    bound in calibration.json and the stage record; the residuals' row drift is there per view."""
    cap, res = sfm_capture
    st0 = read_json(res.calibration)["stats"]
    assert set(st0["rolling"]["views"]) == set(st0["uncertainty"]["views"])
    assert st0["sync"] is None and st0["timing_flags"] == []  # a clean capture records no times
    shifted = tmp_path / "cap"
    shutil.copytree(cap, shifted)
    man = read_json(shifted / "capture.json")
    offs = {"p0": -4.0, "p1": 1.0, "p2": 0.0, "p3": 6.0, "p4": 2.5}
    man["metadata"]["frames"] = {v["id"]: {"offset_ms": offs[v["phone"]]} for v in man["views"]}
    man["metadata"]["sync"] = {"spread_ms": 10.0, "leader": "p2_wide"}
    (shifted / "capture.json").write_text(json.dumps(man))
    r = sfm.run(KEEP_FLAGGED, tmp_path / "w", capture=shifted)
    st = read_json(r.calibration)["stats"]
    assert st["sync"]["spread_ms"] == pytest.approx(10.0)
    assert any("10 ms apart" in f and "sfm.max_sync_spread_ms" in f for f in st["timing_flags"])
    assert read_json(WorkLayout(tmp_path / "w").record("sfm"))["stats"]["timing_flags"]
    assert not any("max_sync_spread_ms" in f for f in st["flags"])  # not an uncertain solution
    # the views' instants differ, so the moving-object test ran (rigdata.sfm.moving): the scene
    # is static, every cluster moved alike with every other (chi-square <= 3.7 here, the bound
    # 44.8) and no point was left out; the clean capture records no instants, was not tested
    mb = st["moving_bodies"]
    assert mb["bodies"] == [] and mb["points_left_out"] == 0 and mb["rounds"] == 1, mb
    assert mb["last"]["max_alike_chi2"] < 0.5 * mb["last"]["chi2_bound"], mb
    assert mb["instants_ms"] == pytest.approx(10.0, abs=0.01)
    assert "moving_bodies" not in st0 and not any("moving object" in f for f in st["timing_flags"])


def test_a_rig_shaken_during_the_readout_is_flagged(sfm_capture, tmp_path):
    """simulate --realism rolling with a hard shake (the same scene as sfm_capture's): the
    rolling-shutter adjustment finds the rig's turn (near the simulator's) and SfM flags it; with
    the readouts not modelled (sfm.rolling_shutter = false) the residuals drift from the top
    rows to the bottoms instead, and that is flagged. The clean twin records no readouts and is
    not flagged (its chi-square is that of noise)."""
    _, res = sfm_capture
    clean = read_json(res.calibration)["stats"]
    # far above the bound (1e-6): 1.6e-3 with the Cauchy loss, 4.8e-3 with soft-L1
    assert clean["rolling"]["p"] > 1e-4 and "rig_motion" not in clean
    cap = sim.run(
        tmp_path / "caps",
        count=1,
        seed=2,
        preset="small",
        progress=False,
        realism="rolling",
        shake_deg_s=80.0,
    )[0]
    truth = read_json(cap / "truth/optics.json")["rolling_shutter"]["angular_speed_deg_s"]
    r = sfm.run(KEEP_FLAGGED, tmp_path / "w", capture=cap)
    st = read_json(r.calibration)["stats"]
    m = st["rig_motion"]
    cfg = sfm.SfmConfig()
    # the shift is ~4 px (4.11 here, 3.99 on CI's machine: the keypoints differ a little
    # between CPUs); flagged above 2 px, so 1.5x the bound keeps a margin either way
    assert m["p"] < cfg.row_drift_p / 5 and m["max_shift_px"] > 1.5 * cfg.max_readout_shift_px, m
    assert abs(m["angular_deg_s"] - truth) < max(3 * m["angular_sigma_deg_s"], 0.3 * truth), (
        m,
        truth,
    )
    assert any("rolling-shutter readouts" in f for f in st["timing_flags"])
    assert st["sync"]["spread_ms"] == 0.0  # the phones shot together: no sync flag
    assert not any("max_sync_spread_ms" in f for f in st["timing_flags"])
    # the readouts not modelled: the global-shutter solution's residuals drift
    gs = dataclasses.replace(KEEP_FLAGGED, rolling_shutter=False)
    st = read_json(sfm.run(gs, tmp_path / "g", capture=cap).calibration)["stats"]
    # below the bound with a margin (p ~ 1e-62 from the residuals before the point filter with
    # the Cauchy loss; from the filtered ones 8e-7, the drifting rows dropped as outliers; with
    # soft-L1 4e-19)
    assert "rig_motion" not in st and st["rolling"]["worst_drift_px"] > 0.2
    assert st["rolling"]["p"] < sfm.SfmConfig().row_drift_p / 5
    assert any("sfm.row_drift_p" in f for f in st["timing_flags"])


def test_sfm_rerun_is_skipped(sfm_capture):
    cap, res = sfm_capture
    again = sfm.run(KEEP_FLAGGED, res.work, capture=cap)
    assert again.reused


def test_calibration_path(tiny_capture, tmp_path):
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "sfm",
            str(tiny_capture),
            "-o",
            str(tmp_path / "w"),
            "--calibration",
            str(tiny_capture / "truth/calibration.json"),
        ],
    )
    assert r.exit_code == 0, r.output
    rep = audit.run(tmp_path / "w", tiny_capture / "truth")
    s = rep.sections["sfm"]["summary"]
    assert (
        s["max_rotation_deg"] < 1e-6 and s["max_centre_mm"] < 1e-6 and s["max_abs_focal_pct"] < 1e-9
    )
    rec = read_json(tmp_path / "w/sfm/stage.json")
    assert rec["stats"]["source"] == "given calibration"
    import pycolmap

    assert pycolmap.Reconstruction(str(tmp_path / "w/sfm/model")).num_images() == 10


def test_bad_calibration_file_is_rejected(tiny_capture, tmp_path):
    doc = read_json(tiny_capture / "truth/calibration.json")
    bad = copy.deepcopy(doc)
    bad["views"]["p1_tele"]["cam_from_world"]["translation"][2] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match="non-finite"):
        sfm.run(
            sfm.SfmConfig(), tmp_path / "w", capture=tiny_capture, calibration=tmp_path / "nan.json"
        )
    partial = copy.deepcopy(doc)
    del partial["views"]["p3_wide"]
    (tmp_path / "partial.json").write_text(json.dumps(partial))
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "sfm",
            str(tiny_capture),
            "-o",
            str(tmp_path / "w"),
            "--calibration",
            str(tmp_path / "partial.json"),
        ],
    )
    assert r.exit_code == 2 and "p3_wide" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "w/sfm").exists()


def test_textureless_capture_fails_clearly(tiny_copy, tmp_path):
    for p in (tiny_copy / "images").glob("*.png"):
        img = read_png(p)
        write_png(p, np.full_like(img, 128))
    r = CliRunner().invoke(main, ["-q", "sfm", str(tiny_copy), "-o", str(tmp_path / "w")])
    assert r.exit_code == 2, r.output
    assert "SfM failed" in r.output and "blank" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "w/sfm").exists()
    assert not list((tmp_path / "w").glob(".rigdata-tmp-*"))


def test_shuffled_manifest_fails_naming_views(sfm_capture, tmp_path):
    cap, _ = sfm_capture
    bad = tmp_path / cap.name
    shutil.copytree(cap, bad)
    m = json.loads((bad / "capture.json").read_text())
    ims = {v["id"]: v for v in m["views"]}
    ims["p0_wide"]["image"], ims["p4_tele"]["image"] = (
        ims["p4_tele"]["image"],
        ims["p0_wide"]["image"],
    )
    ims["p1_wide"]["image"], ims["p3_tele"]["image"] = (
        ims["p3_tele"]["image"],
        ims["p1_wide"]["image"],
    )
    (bad / "capture.json").write_text(json.dumps(m))
    with pytest.raises(StageError) as ei:
        sfm.run(sfm.SfmConfig(attempts=2), tmp_path / "w", capture=bad)
    msg = str(ei.value)
    # a view, or the phone of a swapped view (the scale check names phones), or the degeneracy
    assert any(
        v in msg
        for v in (
            "p0_wide",
            "p4_tele",
            "p1_wide",
            "p3_tele",
            "phone p0",
            "phone p1",
            "phone p3",
            "phone p4",
            "degenerate",
        )
    ), msg
    assert not (tmp_path / "w/sfm").exists()
    # the evidence stays in the work folder, outside the (never committed) stage folder
    log_text = WorkLayout(tmp_path / "w").sfm_log.read_text()
    assert "attempt 1" in log_text and len(log_text.splitlines()) > 10  # COLMAP's own lines too
    summary = read_json(WorkLayout(tmp_path / "w").sfm_attempts)
    assert (
        summary["capture_id"]
        and len(summary["attempts"]) >= 1
        and all("result" in a for a in summary["attempts"])
    )
    assert str(WorkLayout(tmp_path / "w").sfm_log) in msg


def test_sfm_gives_up_within_its_time_budget(sfm_capture, tmp_path):
    import time

    cap, _ = sfm_capture
    t0 = time.perf_counter()
    # a budget that the features and matching alone use up: no mapping attempt may start
    with pytest.raises(StageError, match="max_seconds"):
        sfm.run(sfm.SfmConfig(max_seconds=1.0, attempts=8), tmp_path / "w", capture=cap)
    assert time.perf_counter() - t0 < 60
    assert "not started" in WorkLayout(
        tmp_path / "w"
    ).sfm_log.read_text() or "max_seconds" in json.dumps(
        read_json(WorkLayout(tmp_path / "w").sfm_attempts)
    )


def test_an_attempt_stopped_by_its_time_limit_says_so(sfm_capture, tmp_path, monkeypatch):
    """A mapping attempt that ran into its time limit is marked: its outcome depends on the
    machine's load, not only on the capture."""
    import time

    cap, _ = sfm_capture

    def slow_mapping(*args, **kwargs):  # what COLMAP's mapper does at max_runtime_seconds
        time.sleep(1.2)
        return None

    monkeypatch.setattr(sfm.mapping, "map_once", slow_mapping)
    with pytest.raises(StageError, match="no mapping attempt passed"):
        sfm.run(sfm.SfmConfig(max_attempt_seconds=1.0, attempts=2), tmp_path / "w", capture=cap)
    att = read_json(WorkLayout(tmp_path / "w").sfm_attempts)["attempts"]
    assert [a.get("time_limited") for a in att] == [True, True]
    assert "stopped at its time limit" in WorkLayout(tmp_path / "w").sfm_log.read_text()


def test_sfm_success_removes_stale_failure_evidence(sfm_capture, tmp_path):
    cap, res = sfm_capture
    w = tmp_path / "w"
    (w / "logs").mkdir(parents=True)
    write_marker(w / "logs", "logs")  # rigdata's own logs folder, as a failed SfM leaves it
    WorkLayout(w).sfm_log.write_text("old failure")
    WorkLayout(w).sfm_attempts.write_text("{}")
    shutil.copytree(res.work / "sfm", w / "sfm")
    sfm.run(KEEP_FLAGGED, w, capture=cap, force=True)
    assert not WorkLayout(w).sfm_log.exists() and not WorkLayout(w).sfm_attempts.exists()


def _rot(axis, deg):
    a = np.radians(deg) / 2
    return quat_to_rotmat([np.cos(a), *(np.sin(a) * np.asarray(axis, float))])


def test_audit_reports_a_known_perturbation(tiny_capture):
    truth = read_json(tiny_capture / "truth/calibration.json")
    est = copy.deepcopy(truth)
    # rotate p3_tele by 0.5 deg about its own y axis, move p0_wide 3 mm along x, +1 % focal on p1_wide
    p = Pose.from_json(est["views"]["p3_tele"]["cam_from_world"])
    est["views"]["p3_tele"]["cam_from_world"] = Pose(
        _rot([0, 1, 0], 0.5) @ p.R, _rot([0, 1, 0], 0.5) @ p.t
    ).to_json()
    p = Pose.from_json(est["views"]["p0_wide"]["cam_from_world"])
    c = p.center + p.R.T @ np.array([0.003, 0, 0])
    est["views"]["p0_wide"]["cam_from_world"] = Pose(p.R, -p.R @ c).to_json()
    est["views"]["p1_wide"]["intrinsics"]["params"][0] *= 1.01
    est["views"]["p1_wide"]["intrinsics"]["params"][1] *= 1.01
    # the estimate lives in another frame: apply one similarity-free rigid change to every view
    G = Pose(
        _rot([0.3, 0.5, 0.8] / np.linalg.norm([0.3, 0.5, 0.8]), 20), np.array([1.0, -2.0, 0.5])
    )
    for v in est["views"].values():
        v["cam_from_world"] = (Pose.from_json(v["cam_from_world"]) @ G.inverse()).to_json()
    res = audit.sfm_errors(est, truth, "p2_wide")["views"]
    assert abs(res["p3_tele"]["rotation_deg"] - 0.5) < 1e-6
    assert res["p3_tele"]["centre_mm"] < 1e-6
    assert abs(res["p0_wide"]["centre_mm"] - 3.0) < 1e-6 and res["p0_wide"]["rotation_deg"] < 1e-6
    assert abs(res["p1_wide"]["focal_pct"] - 1.0) < 1e-9
    assert res["p4_wide"]["rotation_deg"] < 1e-6 and res["p4_wide"]["centre_mm"] < 1e-6


def test_audit_without_stages_fails(tmp_path, tiny_capture):
    r = CliRunner().invoke(
        main, ["-q", "audit", str(tmp_path), "--truth", str(tiny_capture / "truth")]
    )
    assert r.exit_code == 2 and "no finished stage" in r.output


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sfm_paper_targets(tmp_path, seed):
    cap = sim.run(tmp_path / "caps", count=1, seed=seed, preset="paper", progress=False)[0]
    res = sfm.run(sfm.SfmConfig(), tmp_path / "work", capture=cap)
    s = audit.run(res.work, cap / "truth").sections["sfm"]["summary"]
    assert (
        s["max_rotation_deg"] <= 0.1 and s["max_centre_mm"] <= 2.0 and s["max_abs_focal_pct"] <= 0.5
    ), s


@pytest.mark.slow
def test_a_moving_object_is_left_out_of_the_adjustment(tmp_path):
    """A realistic `paper` capture (seed 20700, capture 0000: issue 26's) whose moving object
    holds a quarter of the tracks and, with the phones' exposures 4 ms apart, pulled the poses
    9.3 mm / 0.135 deg off: the moving-object test finds it, its points are left out, and the
    solution is within the paper targets, unflagged. Without the test (sfm.moving_bodies =
    false) it is off and flagged."""
    cap = sim.run(
        tmp_path / "caps", count=1, seed=20700, preset="paper", progress=False, realism="phone"
    )[0]
    res = sfm.run(sfm.SfmConfig(), tmp_path / "work", capture=cap)
    st = read_json(res.calibration)["stats"]
    mb = st["moving_bodies"]
    assert mb["points_left_out"] > 800 and len(mb["bodies"]) == 1, mb
    assert 1.0 < mb["bodies"][0]["speed_mps"] < 2.0, mb  # the simulator's object: 1.4 m/s
    assert any("a moving object" in f for f in st["timing_flags"]) and not st["flags"]
    s = audit.run(res.work, cap / "truth").sections["sfm"]["summary"]
    assert s["max_rotation_deg"] <= 0.1 and s["max_centre_mm"] <= 2.0, s
    off = dataclasses.replace(KEEP_FLAGGED, moving_bodies=False)
    r = sfm.run(off, tmp_path / "off", capture=cap)
    assert read_json(r.calibration)["stats"]["flags"]
    s = audit.run(r.work, cap / "truth").sections["sfm"]["summary"]
    assert s["max_centre_mm"] > 2.0 or s["max_rotation_deg"] > 0.1, s


def test_a_view_mapping_missed_is_registered_through_the_rig(sfm_capture, tmp_path):
    """Mapping without COLMAP rigs can miss a tele; with the rig imposed, its pose follows from its
    wide, and re-triangulation gives it observations (rigdata.rig.register_through_rig)."""
    from rigdata.io.capture import load_capture
    from rigdata.sfm import convert, database, mapping, rig

    cap_dir, _ = sfm_capture
    cap = load_capture(cap_dir)
    cfg = sfm.SfmConfig()
    clog = database.ColmapLog(tmp_path / "log.txt", verbose=False)
    db, img, names = database.prepare_database(cap, cfg, tmp_path, clog)
    rec = mapping.map_once(db, cfg, 0, database.init_pairs(db, cap, names)[0], None, 60, clog)
    assert rec is not None and rec.num_reg_images() == 10
    iid = next(i for i in rec.reg_image_ids() if names[rec.image(i).name] == "p1_tele")
    rec.deregister_frame(rec.image(iid).frame_id)
    rig.scale_to_metric(rec, cap, names)
    assert (
        rig.register_through_rig(rec, cap, names, db) == ["p1_tele"] and rec.num_reg_images() == 10
    )
    rig.refine_with_priors(rec, cap, cfg, names, True, passes=1, max_iterations=15)
    rec = mapping.retriangulate(rec, db, img, tmp_path, cfg, clog)
    rig.refine_with_priors(rec, cap, cfg, names, True)
    err, nobs = mapping.image_errors(rec)[iid]
    assert nobs >= cfg.min_image_observations and err < 1.0, (err, nobs)
    # the tele's pose is its wide's through the prior cam_from_rig
    views = convert.views_from_rec(rec, names)
    want = rig.tele_from_wide(cap, cap.view("p1_tele")) @ views["p1_wide"][1]
    assert np.allclose(views["p1_tele"][1].R, want.R, atol=1e-9) and np.allclose(
        views["p1_tele"][1].t, want.t, atol=1e-9
    )


def test_the_database_is_the_same_on_every_build(sfm_capture, tmp_path):
    """Image ids follow the sorted view names whatever thread extracts first, every image has
    its frame, and two builds on two threads give the same matches and two-view inliers (they
    did not: the ids followed the threads' timing, and the solution with them)."""
    import pycolmap

    from rigdata.io.capture import load_capture
    from rigdata.sfm import database

    cap = load_capture(sfm_capture[0])
    cfg = dataclasses.replace(sfm.SfmConfig(), num_threads=2)
    builds = []
    for k in range(2):
        d = tmp_path / str(k)
        clog = database.ColmapLog(d / "log.txt", verbose=False)
        db_path, _, names = database.prepare_database(cap, cfg, d, clog)
        with pycolmap.Database.open(db_path) as db:
            ims = sorted(db.read_all_images(), key=lambda im: im.image_id)
            assert [im.name for im in ims] == sorted(names)
            assert db.num_frames() == len(ims) and all(im.has_frame_id() for im in ims)
            frames = {f.frame_id: f for f in db.read_all_frames()}
            assert all(im.image_id in [d.id for d in frames[im.frame_id].image_ids] for im in ims)
            pairs = [(a.image_id, b.image_id) for a in ims for b in ims if a.image_id < b.image_id]
            builds.append(
                (
                    [db.read_keypoints(im.image_id)[:, :2].tobytes() for im in ims],
                    [db.read_matches(i, j).tobytes() for i, j in pairs],
                    [db.read_two_view_geometry(i, j).inlier_matches.tobytes() for i, j in pairs],
                )
            )
    assert builds[0] == builds[1]


def test_uncertainty_flags_name_the_view_and_the_figure(tiny_capture):
    from rigdata.io.capture import load_capture

    cap = load_capture(tiny_capture)
    stats = {
        "uncertainty": {"views": {"p1_wide": {"centre_mm": 3.0, "rotation_deg": 0.01}}},
        "initial_scale_ratios": {"p0": 1.0, "p3": 1.4},
        "rig_offsets": {"p4": {"offset_mm": 9.0, "rotation_deg": 0.01}},
        "split": {"views": {"p0_tele": {"centre_mm": 0.5, "rotation_deg": 0.3}}},
        "residuals": {"views": {"p2_wide": {"ratio": 1.9}}},
    }
    off = {
        k: 0.0
        for k in vars(sfm.SfmConfig())
        if k.startswith("max_") and ("sigma" in k or "split" in k or "rig_offset" in k)
    }
    off |= {"max_scale_spread": 0.0, "max_residual_ratio": 0.0}
    assert sfm.uncertainty_flags(stats, sfm.SfmConfig(**off), cap) == []  # every bound off (0)
    # the defaults (calibrated on tuning captures) flag the 3 mm sigma, the 0.3 deg halves, the
    # 1.9x residual ratio; the 1.4 scale ratio (0.4 off the median) is within their 1.5
    assert len(sfm.uncertainty_flags(stats, sfm.SfmConfig(), cap)) == 3
    cfg = sfm.SfmConfig(
        **off
        | dict(
            max_centre_sigma_mm=2.0,
            max_rotation_sigma_deg=0.05,
            max_scale_spread=0.3,
            max_rig_offset_mm=5.0,
            max_split_rotation_deg=0.2,
            max_residual_ratio=1.5,
        )
    )
    flags = sfm.uncertainty_flags(stats, cfg, cap)
    assert len(flags) == 5, flags
    assert any("p1_wide centre sigma: 3 mm > 2 (sfm.max_centre_sigma_mm)" in f for f in flags)
    assert any("phone p3 metric-scale ratio" in f and "0.4" in f for f in flags)
    assert any("p4_tele wide<->tele offset" in f for f in flags)
    assert any("p0_tele rotation, two halves" in f for f in flags)
    assert any("p2_wide median residual" in f for f in flags)
    # a tele's residuals have their own bound (sfm.max_residual_ratio_tele, default 2.0)
    tele = {"residuals": {"views": {"p2_tele": {"ratio": 1.9}, "p3_tele": {"ratio": 2.1}}}}
    flags = sfm.uncertainty_flags(tele, sfm.SfmConfig(), cap)
    assert len(flags) == 1 and "p3_tele" in flags[0] and "sfm.max_residual_ratio_tele" in flags[0]
    # 0: the teles take the wide views' bound; max_residual_ratio = 0 turns both off
    flags = sfm.uncertainty_flags(tele, sfm.SfmConfig(max_residual_ratio_tele=0.0), cap)
    assert len(flags) == 2 and all("(sfm.max_residual_ratio)" in f for f in flags)
    assert sfm.uncertainty_flags(tele, sfm.SfmConfig(max_residual_ratio=0.0), cap) == []


def test_an_uncertain_solution_fails_or_is_kept_flagged(sfm_capture, tmp_path):
    """A bound no solution meets: SfM fails with exit 2 naming the view and the figure, or with
    sfm.accept_uncertain passes, flagged in calibration.json and the stage record."""
    cap, _ = sfm_capture
    w = tmp_path / "w"
    r = CliRunner().invoke(
        main,
        [
            "sfm",
            str(cap),
            "-o",
            str(w),
            "--set",
            "sfm.attempts=2",
            "--set",
            "sfm.max_centre_sigma_mm=0.001",
        ],
    )
    assert r.exit_code == 2, r.output
    assert (
        "uncertain" in r.output
        and "centre sigma" in r.output
        and "sfm.max_centre_sigma_mm" in r.output
    )
    assert "sfm.accept_uncertain" in r.output and "Traceback" not in r.output
    assert not (w / "sfm").exists()
    attempts = read_json(WorkLayout(w).sfm_attempts)["attempts"]
    assert len(attempts) == 2 and all("uncertain: view" in a["result"] for a in attempts)
    # the second attempt starts from another initial pair
    assert attempts[0]["init_pair"] != attempts[1]["init_pair"]
    res = sfm.run(
        sfm.SfmConfig(attempts=1, max_centre_sigma_mm=0.001, accept_uncertain=True), w, capture=cap
    )
    st = read_json(res.calibration)["stats"]
    assert st["uncertain"] is True and st["flags"] and res.stats["flags"] == st["flags"]
    assert read_json(WorkLayout(w).record("sfm"))["stats"]["uncertain"] is True
    # the bound that no solution meets is among the flags; other checks may flag it too (the
    # split cross-check sits near its bound on this capture), each naming its own key
    assert any("sfm.max_centre_sigma_mm" in f for f in st["flags"])
    assert all(re.search(r"\(sfm\.[a-z_]+\)", f) for f in st["flags"])
    # the cross-check figures are in the calibration
    assert set(st["split"]["views"]) == set(st["uncertainty"]["views"])
    assert set(st["rig_offsets"]) == {"p0", "p1", "p2", "p3", "p4"}
    assert st["residuals"]["worst_view"] in st["residuals"]["views"]


def test_the_loss_choices_are_the_adjustments():
    """`sfm.loss`'s choices are the rig adjustment's losses (two lists, one in each layer: the
    config must not import numba to validate a value)."""
    from rigdata.geometry.rig_ba import LOSSES

    assert tuple(sfm.Loss) == LOSSES


def test_the_stage_runs_one_tie_break_attempt_when_a_passing_solution_disagrees(
    tiny_capture, tmp_path, monkeypatch
):
    """The attempt loop of ``_solve``, with scripted mapping attempts: attempt 1 flagged,
    attempt 2 passes but lies 47 mm from it, so attempt 3 runs; where it agrees with attempt 2
    the solution passes, where it agrees with attempt 1 SfM refuses it."""
    from types import SimpleNamespace

    from rigdata.audit.sfm import calibration_views
    from rigdata.io.capture import load_capture

    from ..sfm.test_crosscheck import _moved

    views = calibration_views(read_json(tiny_capture / "truth/calibration.json"))
    wrong = _moved(views, "p3_wide", dz_m=0.047, turn_deg=0.35)

    def prepare(self):
        self.names, self.centre, self.inits = {}, SimpleNamespace(id="p2_wide"), [None] * 4

    class Rec:
        def __init__(self, v):
            self.views = v

        def write(self, path):
            pass

    monkeypatch.setattr(sfm._Session, "prepare", prepare)
    monkeypatch.setattr(sfm.convert, "views_from_rec", lambda rec, names: rec.views)
    cap = load_capture(tiny_capture)
    for third, passes in ((_moved(views, "p1_wide", dz_m=0.001), True), (wrong, False)):
        script = [(wrong, ["view p3_wide centre sigma: 3 mm > 2.5"]), (views, []), (third, [])]
        ran = []

        def attempt(ss, k, left, entry, script=script, ran=ran):
            ran.append(k + 1)
            entry["result"] = "solved (scripted)"
            v, flags = script[k]
            return Rec(v), [], {"mean_reprojection_error_px": 0.3 + 0.01 * k}, list(flags)

        monkeypatch.setattr(sfm, "_attempt", attempt)
        work = WorkLayout(tmp_path / f"w{passes}")
        (work.root / "sfm").mkdir(parents=True)
        (work.root / "logs").mkdir()
        model = work.root / "sfm" / "tmp" / "model"
        model.parent.mkdir()
        if passes:
            got, stats = sfm._solve(cap, sfm.SfmConfig(), model, work)
            assert got is views and stats["flags"] == [] and not stats["uncertain"]
            assert stats["attempt_vote"]["outvoted"]
        else:
            with pytest.raises(StageError, match="two mapping attempts"):
                sfm._solve(cap, sfm.SfmConfig(), model, work)
        assert ran == [1, 2, 3]
        if passes:
            assert stats["attempts"][2] == "attempt 3 (tie-break): solved (scripted)"


def test_no_features_are_taken_inside_an_unknown_mask(sfm_capture, tmp_path):
    """COLMAP extracts no feature where a view's unknown mask is set (its ``mask_path``; a
    glass pane's features sit at the depth of what shows through), and the other views keep
    theirs there."""
    import pycolmap

    from rigdata.io.capture import load_capture
    from rigdata.sfm import database

    cap_dir = tmp_path / "cap"
    shutil.copytree(sfm_capture[0], cap_dir)
    doc = read_json(cap_dir / "capture.json")
    v = next(x for x in doc["views"] if x["id"] == "p0_wide")
    W, H = v["width"], v["height"]
    m = np.zeros((H, W), np.uint8)
    m[:, : W // 2] = 255
    (cap_dir / "masks").mkdir()
    write_png(cap_dir / "masks/p0_wide.png", m)
    v["unknown_mask"] = "masks/p0_wide.png"
    (cap_dir / "capture.json").write_text(json.dumps(doc))
    cap = load_capture(cap_dir)
    clog = database.ColmapLog(tmp_path / "log.txt", verbose=False)
    db_path, _, names = database.prepare_database(cap, sfm.SfmConfig(), tmp_path / "db", clog)
    with pycolmap.Database.open(db_path) as db:
        xs = {names[im.name]: db.read_keypoints(im.image_id)[:, 0] for im in db.read_all_images()}
    assert len(xs["p0_wide"]) > 100 and xs["p0_wide"].min() >= W / 2 - 1, xs["p0_wide"].min()
    assert (xs["p1_wide"] < W / 2 - 1).sum() > 100
