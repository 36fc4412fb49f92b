"""rectify and occlusion-mask stages: outputs, truth-calibrated accuracy, dual-pixel maps, bad input."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rigdata import audit, config
from rigdata.cli import main
from rigdata.errors import InputError
from rigdata.io.capture import load_capture
from rigdata.io.images import read_exr, read_png
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.io.layout import WorkLayout
from rigdata.stages import build_gt, occlusion, rectify

ROOT = Path(__file__).resolve().parents[2]
FAST = ROOT / "pipelines" / "fast.toml"


@pytest.fixture(scope="module")
def rectified(tmp_path_factory, small_capture):
    work = tmp_path_factory.mktemp("rect") / "work"
    cfgs = config.build(FAST)
    build_gt.run(
        cfgs,
        small_capture,
        work,
        calibration=small_capture / "truth/calibration.json",
        progress=False,
    )
    r = rectify.run(cfgs["rectify"], work)
    o = occlusion.run(cfgs["occlusion"], work)
    return small_capture, work, r, o


def test_outputs(rectified):
    cap, work, r, o = rectified
    rd = WorkLayout(work).stage("rectify")
    doc = read_json(rd / "rectification.json")
    W, H = doc["width"], doc["height"]
    for name in ("left.png", "right.png"):
        assert read_png(rd / name).shape == (H, W, 3)
    for name in ("disp_left", "disp_right", "conf_left", "conf_right"):
        a = read_exr(rd / f"{name}.exr")
        assert (
            a.shape == (H, W) and a.dtype == np.float32 and np.all(np.isfinite(a)) and a.min() >= 0
        )
    for name in ("warp_left", "warp_right", "warp_right_dp"):
        assert read_exr(rd / f"{name}.exr").shape == (H, W, 2)
    for s in ("left", "right"):
        occ = read_exr(work / "occlusion" / f"occ_{s}.exr")
        assert occ.shape == (H, W) and 0 <= occ.min() and occ.max() <= 1
        # C_occ is a product of confidences: never above the pixel's own before the band
        # around depth edges (which would hide every occluded pixel); the band only lowers it
        pre = read_exr(rd / f"conf_preband_{s}.exr")
        assert np.all(occ <= pre + 1e-6)
        assert np.all(read_exr(rd / f"conf_{s}.exr") <= pre + 1e-6)
    for stage in ("rectify", "occlusion"):
        rec = read_json(work / stage / "stage.json")
        assert schema_errors(rec, "stage-record") == []
        assert (work / stage / "preview.png").is_file()
    assert doc["left"]["view"].endswith("_tele") and doc["right"]["view"].endswith("_wide")
    assert doc["conventions"]["disparity"].startswith("positive")
    d = read_exr(rd / "disp_right.exr")
    assert (d > 0).mean() > 0.9 and d.max() < W


def test_dual_pixels_are_not_warped_and_wr_is_given_in_their_grid(rectified):
    cap, work, _, _ = rectified
    rd = WorkLayout(work).stage("rectify")
    wide = load_capture(cap).phone_view("p2", "wide")
    assert (rd / "dp_a.png").read_bytes() == wide.dual_pixel.a.read_bytes()
    assert (rd / "dp_b.png").read_bytes() == wide.dual_pixel.b.read_bytes()
    wr, wr_dp = read_exr(rd / "warp_right.exr"), read_exr(rd / "warp_right_dp.exr")
    np.testing.assert_allclose(wide.dual_pixel.to_image(wr_dp.astype(np.float64)), wr, atol=1e-3)


def test_against_truth(rectified):
    cap, work, _, _ = rectified
    s = audit.run(work, cap / "truth").sections["rectified"]
    # truth calibration: the rectification is exact up to float precision
    assert s["summary"]["vertical_rms_px"] < 0.05
    # the dual-pixel sum, sampled through W_r, lines up with the rectified right image
    assert s["dual_pixel"]["ncc"] > 0.95 and s["dual_pixel"]["shift_norm_px"] < 0.15
    # regression guard for the small preset's coarse MVS (the paper preset is audited by `rigdata audit`)
    assert s["summary"]["disparity_mae_confident_px"] < 3.0
    assert 0 < s["occlusion"]["right"]["predicted_fraction"] < 0.2


def test_true_disparity_gives_precise_occlusion(rectified):
    """With truth disparity, the B.2 set finds true occlusions almost without false positives."""
    from rigdata.geometry.occlusion import occlusion_set
    from rigdata.geometry.rectify import resample_depth

    cap, work, _, _ = rectified
    doc = read_json(WorkLayout(work).rectified("doc"))
    truth = audit.sfm.calibration_views(read_json(cap / "truth/calibration.json"))
    W = doc["width"]
    d, t, t_half = {}, {}, {}
    for side, other in (("right", "left"), ("left", "right")):
        s, o = doc[side], doc[other]
        xy = read_exr(WorkLayout(work).rectified(f"warp_{side}"))
        z, _ = resample_depth(read_exr(cap / f"truth/depth/{s['view']}.exr"), xy)
        p, vis, _ = audit.rectified.truth_correspondence(
            xy,
            z,
            *truth[s["view"]],
            *truth[o["view"]],
            read_exr(cap / f"truth/depth/{o['view']}.exr"),
            np.asarray(o["rect_to_source_homography"]),
        )
        _, vis_half_px, _ = audit.rectified.truth_correspondence(
            xy,
            z,
            *truth[s["view"]],
            *truth[o["view"]],
            read_exr(cap / f"truth/depth/{o['view']}.exr"),
            np.asarray(o["rect_to_source_homography"]),
            occluder_min_px=audit.rectified.OCCLUDER_MIN_PX,
            fb_px_m=doc["focal_px"] * doc["baseline_m"],
        )
        x = np.arange(W)[None, :]
        d[side] = np.where(z > 0, (p[..., 0] - x) * (1 if side == "right" else -1), 0)
        inside = (p[..., 0] >= 0) & (p[..., 0] < W) & (z > 0)
        t[side] = inside & ~vis
        t_half[side] = inside & ~vis_half_px
    for side, other in (("right", "left"), ("left", "right")):
        m, _ = occlusion_set(d[side], d[other], side)
        assert m.sum() > 100
        assert t[side][m].mean() > 0.9
        # the audit's true occlusion (hidden by a surface >= 0.5 px of disparity nearer) only
        # drops pixels, those hidden by a hair (resampled grazing surfaces); B.2 finds more of it
        assert not (t_half[side] & ~t[side]).any()
        assert t_half[side][m].mean() > 0.9
        assert m[t_half[side]].mean() > m[t[side]].mean()


def test_rerun_is_skipped(rectified):
    cap, work, _, _ = rectified
    cfgs = config.build(FAST)
    assert rectify.run(cfgs["rectify"], work).reused
    assert occlusion.run(cfgs["occlusion"], work).reused


def test_cli_and_missing_prerequisites(tmp_path, rectified):
    cap, work, _, _ = rectified
    runner = CliRunner()
    r = runner.invoke(main, ["rectify", str(work), "--pipeline", str(FAST)])
    assert r.exit_code == 0, r.output
    assert "reused" in r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = runner.invoke(main, ["rectify", str(empty)])
    assert r.exit_code == 2 and "build-gt" in r.output and "Traceback" not in r.output
    r = runner.invoke(main, ["occlusion-mask", str(empty)])
    assert r.exit_code == 2 and "rectify" in r.output


def test_missing_centre_view_is_a_clear_error(tmp_path, rectified):
    cap, work, _, _ = rectified
    cap2 = tmp_path / "cap"
    shutil.copytree(cap, cap2)
    man = json.loads((cap2 / "capture.json").read_text())
    man["views"] = [v for v in man["views"] if v["id"] != "p2_tele"]
    (cap2 / "capture.json").write_text(json.dumps(man))
    with pytest.raises(InputError, match="p2"):
        rectify.run(config.build(FAST)["rectify"], work, capture=cap2)


def test_crop_too_large_is_refused(rectified):
    cap, work, _, _ = rectified
    cfg = config.build(FAST, ["rectify.width=2000", "rectify.height=1500"])["rectify"]
    with pytest.raises(InputError, match="inside the left view"):
        rectify.run(cfg, work)


def _edit_calibration(lay: WorkLayout, calib: dict) -> None:
    """Rewrite calibration.json as if sfm had written it: every record that names its old hash
    (sfm's output, the later stages' inputs) is given the new one, so that the provenance
    checks, which refuse an edited file, accept it."""
    old = hashlib.sha256(lay.calibration.read_bytes()).hexdigest()
    lay.calibration.write_text(json.dumps(calib))
    new = hashlib.sha256(lay.calibration.read_bytes()).hexdigest()
    for rec_path in lay.root.glob("*/stage.json"):
        rec = json.loads(rec_path.read_text())
        for part in ("inputs", "outputs"):
            rec[part] = {k: new if v == old else v for k, v in rec.get(part, {}).items()}
        rec_path.write_text(json.dumps(rec))


def test_expected_vertical_error(tmp_path, rectified):
    """A given calibration carries no covariance: a note. One with SfM's covariance of the
    centre pair's intrinsics gets the propagated figures, larger for a larger covariance, in
    rectification.json and the stage record; a malformed one is refused, naming the file."""
    cap, work, _, _ = rectified
    doc = read_json(WorkLayout(work).stage("rectify") / "rectification.json")
    assert "note" in doc["expected_vertical_error"]
    w2 = tmp_path / "work"
    shutil.copytree(work, w2)
    lay = WorkLayout(w2)
    tele, wide = doc["left"]["view"], doc["right"]["view"]
    cfg = config.build(FAST)["rectify"]
    figures = []
    for s in (1.0, 2.0):
        calib = json.loads(lay.calibration.read_text())
        cov = np.diag([4.0, 1.0, 1.0, 2.0, 0.5, 0.5]) * s**2
        pairs = [{"views": [wide, tele], "cov_px2": cov.tolist()}]
        calib.setdefault("stats", {})["uncertainty"] = {"pairs": pairs}
        _edit_calibration(lay, calib)
        rectify.run(cfg, w2, force=True)
        ve = read_json(lay.stage("rectify") / "rectification.json")["expected_vertical_error"]
        assert (
            ve == read_json(lay.stage("rectify") / "stage.json")["stats"]["expected_vertical_error"]
        )
        assert 0 < ve["centre_px"] <= ve["rms_px"] <= ve["max_px"] < 50
        figures.append(ve["rms_px"])
    assert figures[1] == pytest.approx(2 * figures[0], rel=1e-6)
    calib["stats"]["uncertainty"]["pairs"][0]["cov_px2"] = [1.0, 2.0]
    _edit_calibration(lay, calib)
    with pytest.raises(InputError, match="6x6"):
        rectify.run(cfg, w2, force=True)
