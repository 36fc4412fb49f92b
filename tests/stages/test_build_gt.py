"""build-gt: stage outputs and records, caching and invalidation, MVS/confidence accuracy, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rigdata import audit, config
from rigdata.cli import main
from rigdata.errors import InputError
from rigdata.io.files import sha256_file
from rigdata.io.images import read_exr, read_png, write_png
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.mvs.sweep import sweep_view
from rigdata.stages import build_gt, mvs

ROOT = Path(__file__).resolve().parents[2]
FAST = ROOT / "pipelines" / "fast.toml"


@pytest.fixture(scope="module")
def built(tmp_path_factory, small_capture):
    work = tmp_path_factory.mktemp("bgt") / "work"
    cfgs = config.build(FAST)
    r = build_gt.run(
        cfgs,
        small_capture,
        work,
        calibration=small_capture / "truth/calibration.json",
        progress=False,
    )
    return small_capture, work, r


def test_outputs_and_records(built):
    cap, work, r = built
    for stage in ("sfm", "mvs", "confidence"):
        rec = read_json(work / stage / "stage.json")
        assert schema_errors(rec, "stage-record") == []
        assert (work / stage / "preview.png").is_file()
        for rel in rec["outputs"]:
            assert (work / rel).is_file(), rel
    man = read_json(cap / "capture.json")
    for v in man["views"]:
        d = read_exr(work / f"mvs/depth_{v['id']}.exr")
        c = read_exr(work / f"confidence/conf_{v['id']}.exr")
        assert d.shape == c.shape == (v["height"], v["width"])  # fast.toml keeps the native size
        assert d.dtype == np.float32 and (d > 0).mean() > 0.9
        assert c.min() >= 0 and c.max() <= 1


def test_accuracy_against_truth(built):
    cap, work, _ = built
    s = audit.run(work, cap / "truth").sections["mvs"]["summary"]
    # regression guards for small captures at 64 planes, far below the paper-preset
    # targets (coverage 60 %, 95 % within a plane), which `rigdata audit` reports there
    assert s["coverage"] > 0.3, s
    assert s["within_plane"] > 0.75, s
    assert s["informativeness_ratio"] < 0.7, s


def test_rerun_skips_and_config_change_redoes_later_stages(built, tmp_path):
    cap, work0, _ = built
    work = tmp_path / "w"
    shutil.copytree(work0, work)
    calib = cap / "truth/calibration.json"
    r = build_gt.run(config.build(FAST), cap, work, calibration=calib, progress=False)
    assert r.sfm.reused and r.mvs.reused and r.confidence.reused
    r = build_gt.run(
        config.build(FAST, ["mvs.num_planes=48"]), cap, work, calibration=calib, progress=False
    )
    assert r.sfm.reused and not r.mvs.reused and not r.confidence.reused
    assert read_json(work / "mvs/stage.json")["config"]["num_planes"] == 48
    r = build_gt.run(
        config.build(FAST, ["mvs.num_planes=48", "confidence.sigma_px=2"]),
        cap,
        work,
        calibration=calib,
        progress=False,
    )
    assert r.sfm.reused and r.mvs.reused and not r.confidence.reused


def test_unregistered_view_is_skipped_explicitly(built, tmp_path):
    cap, work0, _ = built
    work = tmp_path / "w"
    shutil.copytree(work0 / "sfm", work / "sfm")
    doc = read_json(work / "sfm/calibration.json")
    del doc["views"]["p4_tele"]
    (work / "sfm/calibration.json").write_text(json.dumps(doc))
    # as if SfM had written it so (a calibration edited behind its record is refused as stale)
    rec = read_json(work / "sfm/stage.json")
    rec["outputs"]["sfm/calibration.json"] = sha256_file(work / "sfm/calibration.json")
    (work / "sfm/stage.json").write_text(json.dumps(rec))
    r = mvs.run(config.build(FAST, ["mvs.num_planes=16"])["mvs"], work, capture=cap, progress=False)
    assert "p4_tele" not in r.depth
    rec = read_json(work / "mvs/stage.json")
    assert rec["skipped"] == [{"item": "p4_tele", "reason": "not registered by SfM: no depth"}]
    assert not (work / "mvs/depth_p4_tele.exr").exists()


def test_wrong_image_size_is_a_clear_error(tiny_copy, tmp_path):
    p = tiny_copy / "images/p2_tele.png"
    img = read_png(p)
    write_png(p, np.ascontiguousarray(img[:-10]))
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "build-gt",
            str(tiny_copy),
            "-o",
            str(tmp_path / "w"),
            "--calibration",
            str(tiny_copy / "truth/calibration.json"),
            "--pipeline",
            str(FAST),
        ],
    )
    assert r.exit_code == 2 and "p2_tele.png" in r.output and "160x110" in r.output
    assert not (tmp_path / "w/mvs").exists()


def test_bad_overrides_are_rejected():
    with pytest.raises(InputError, match="unknown key mvs.planes"):
        config.build(FAST, ["mvs.planes=3"])
    with pytest.raises(InputError, match="not a valid int"):
        config.build(FAST, ["mvs.num_planes=many"])
    with pytest.raises(InputError, match="not one of"):
        config.build(FAST, ["mvs.filter=median"])
    with pytest.raises(InputError, match="unknown stage"):
        config.build(None, ["warp.x=1"])


def test_exact_and_fast_filters_agree_on_a_small_sweep(tiny_capture):
    """The shipped fast filter against the exact reference, same inputs (few planes)."""
    from rigdata.io.calibration import load_calibration
    from rigdata.io.capture import load_capture

    cap = load_capture(tiny_capture)
    calib = load_calibration(tiny_capture / "truth/calibration.json", cap)
    base = config.build(FAST, ["mvs.num_planes=32", "mvs.subplane=false"])["mvs"]
    cams = mvs.mvs_cameras(cap, calib, base)
    gray = {
        v.id: mvs.prepare_gray(read_png(v.image), (cams[v.id].width, cams[v.id].height))
        for v in cap.views
    }
    srcs = [(gray[s], cams[s], calib[s][1]) for s in gray if s != "p2_wide"]
    idx = {}
    for f in ("fast", "exact"):
        cfg = config.build(FAST, ["mvs.num_planes=32", "mvs.subplane=false", f"mvs.filter={f}"])[
            "mvs"
        ]
        _, _, idx[f] = sweep_view(gray["p2_wide"], cams["p2_wide"], calib["p2_wide"][1], srcs, cfg)
    assert np.mean(np.abs(idx["fast"] - idx["exact"]) <= 1) > 0.9


def test_pipeline_files_are_valid():
    for p in sorted((ROOT / "pipelines").glob("*.toml")):
        cfgs = config.build(p)
        assert set(cfgs) >= {"sfm", "mvs", "confidence"}
    paper = config.build(ROOT / "pipelines/du2net.toml")["mvs"]
    assert (paper.width, paper.height, paper.num_planes, paper.near_m, paper.far_m) == (
        1008,
        756,
        256,
        0.2,
        100.0,
    )
    assert (paper.sigma_spatial, paper.sigma_range, paper.subplane) == (3.0, 12.5, False)


def test_an_unknown_mask_leaves_its_pixels_unknown(built, tmp_path):
    """A view's unknown mask (glass marked by hand): no depth and no confidence on its pixels,
    the rest of the view as before, the fraction in the record; a changed mask redoes the MVS
    (it is one of the stage's inputs)."""
    cap0, work0, _ = built
    cap = tmp_path / cap0.name
    shutil.copytree(cap0, cap)
    work = tmp_path / "w"
    shutil.copytree(work0, work)
    doc = read_json(cap / "capture.json")
    v = next(x for x in doc["views"] if x["id"] == "p2_wide")
    m = np.zeros((v["height"], v["width"]), np.uint8)
    m[: v["height"] // 3, : v["width"] // 2] = 255
    (cap / "masks").mkdir()
    write_png(cap / "masks/p2_wide.png", m)
    v["unknown_mask"] = "masks/p2_wide.png"
    (cap / "capture.json").write_text(json.dumps(doc))
    calib = cap / "truth/calibration.json"
    r = build_gt.run(config.build(FAST), cap, work, calibration=calib, progress=False)
    assert not r.mvs.reused and not r.confidence.reused
    d, d0 = read_exr(work / "mvs/depth_p2_wide.exr"), read_exr(work0 / "mvs/depth_p2_wide.exr")
    c = read_exr(work / "confidence/conf_p2_wide.exr")
    on = m > 0  # fast.toml keeps the native size: the mask's grid is the depth's
    assert not (d[on] > 0).any() and not (c[on] > 0).any()
    assert np.array_equal(d[~on], d0[~on]) and (c[~on] >= 0.5).mean() > 0.3
    st = read_json(work / "mvs/stage.json")["stats"]["per_view"]
    assert abs(st["p2_wide"]["unknown_mask_fraction"] - on.mean()) < 1e-3
    assert "unknown_mask_fraction" not in st["p1_wide"]
    m[:] = 0
    write_png(cap / "masks/p2_wide.png", m)
    r = build_gt.run(config.build(FAST), cap, work, calibration=calib, progress=False)
    assert not r.mvs.reused and (read_exr(work / "mvs/depth_p2_wide.exr")[on] > 0).mean() > 0.9


def test_an_unknown_mask_follows_the_lens_onto_the_mvs_grid(tmp_path):
    """Through a distorted lens the mask lands where the audit's own lens mapping of it does,
    and covers a little more (conservative: each grid pixel any part of which is masked), at
    the native and at a doubled MVS size; a view without a mask has none."""
    from rigdata.audit.mvs import truth_at_mvs
    from rigdata.io.calibration import load_calibration
    from rigdata.io.capture import load_capture
    from rigdata.sim import simulate as sim

    c = sim.run(
        tmp_path,
        count=1,
        seed=4,
        preset="tiny",
        progress=False,
        distortion="phone",
        realism="mirror,transparent",
        unknown_masks=("transparent", "mirror"),
    )[0]
    cap, calib = load_capture(c), load_calibration(c / "truth/calibration.json")
    for size in (["mvs.width=0", "mvs.height=0"], ["mvs.width=320", "mvs.height=240"]):
        cams = mvs.mvs_cameras(cap, calib, config.build(None, size)["mvs"])
        for v in cap.views:
            lens = calib[v.id][0]
            assert lens.is_distorted
            got = mvs.unknown_on_grid(v, lens, cams[v.id])
            doc = cams[v.id].to_json() | {"undistorted_from": lens.to_json()}
            mask = read_png(v.unknown_mask).astype(np.float32)
            want = truth_at_mvs(mask, doc, got.shape) > 0
            assert want.sum() > 100 and not (want & ~got).any(), v.id
            assert got.sum() < 1.3 * want.sum() + 0.02 * got.size, (v.id, got.sum(), want.sum())
    plain = sim.run(tmp_path / "p", count=1, seed=4, preset="tiny", progress=False)[0]
    v = load_capture(plain).views[0]
    assert mvs.unknown_on_grid(v, calib[v.id][0], cams[v.id]) is None
