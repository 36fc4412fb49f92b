"""Regression tests for issue 11: nothing outside rigdata's outputs is touched, no pickle runs,
no network wait without a deadline, degenerate input refused before work, caches keyed by code,
input and shard checks. Each test names the case it covers."""

from __future__ import annotations

import copy
import errno
import io
import json
import os
import pickle
import shutil
import socket
import tarfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rigdata import config, runner
from rigdata.cli import main
from rigdata.errors import InputError, StageError
from rigdata.io import atomic
from rigdata.io.calibration import load_calibration
from rigdata.io.capture import check_capture, load_capture
from rigdata.io.images import read_png, write_png
from rigdata.io.jsonio import read_json, write_json
from rigdata.stages import build_gt, occlusion, pack, rectify
from rigdata.stages import sfm as sfm_stage
from tests.pipelines import TINY_CALIBRATED

PIPE = TINY_CALIBRATED.format(test_fraction=0.5)


def _snapshot(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, tiny_capture) -> Path:
    """A copy of the tiny capture with its truth calibration as ``calibration.json``, and the pipeline."""
    root = tmp_path_factory.mktemp("calibrated")
    cap = root / tiny_capture.name
    shutil.copytree(tiny_capture, cap)
    shutil.copy(cap / "truth/calibration.json", cap / "calibration.json")
    (root / "pipe.toml").write_text(PIPE)
    return cap


@pytest.fixture(scope="module")
def work(calibrated, tmp_path_factory) -> Path:
    """A finished work folder (build-gt, rectify, occlusion-mask) of the calibrated tiny capture."""
    w = tmp_path_factory.mktemp("work") / "w"
    cfgs = config.build(calibrated.parent / "pipe.toml")
    build_gt.run(cfgs, calibrated, w, progress=False)
    rectify.run(cfgs["rectify"], w, capture=calibrated)
    occlusion.run(cfgs["occlusion"], w)
    return w


# ---------------------------------------------------------------- never delete what rigdata did not write


def test_pack_refuses_a_user_folder(work, tmp_path):
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "chapter1.tex").write_text("years of work")
    before = _snapshot(thesis)
    r = CliRunner().invoke(main, ["-q", "pack", str(work), "-o", str(thesis)])
    assert r.exit_code == 2 and "not a rigdata shards folder" in r.output, r.output
    assert _snapshot(thesis) == before


def test_pack_refuses_to_replace_the_work_folder(work):
    before = _snapshot(work)
    r = CliRunner().invoke(main, ["-q", "pack", str(work), "-o", str(work)])
    assert r.exit_code == 2 and "work folder" in r.output, r.output
    assert _snapshot(work) == before


def test_pack_into_an_empty_folder_then_again(work, tmp_path):
    out = tmp_path / "shards"
    out.mkdir()
    r1 = pack.run(pack.PackConfig(test_fraction=0.5), [work], out, progress=False)
    assert (out / atomic.MARKER).is_file() and r1.samples == 1
    r2 = pack.run(pack.PackConfig(test_fraction=0.5), [work], out, force=True, progress=False)
    assert r2.samples == 1 and pack.verify(out, progress=False) == []


def test_leftover_temporaries_are_cleaned_but_user_lookalikes_are_not(tmp_path):
    dead = 2**22 + 12345  # above the default pid_max: no such process
    (tmp_path / f".rigdata-tmp-shards-{dead}").mkdir()
    (tmp_path / f".rigdata-old-shards-{dead}").write_text("x")
    users = [".thesis.tmp.tex", ".notes.tmp-1", ".draft.old-2", ".rigdata-tmp-other"]
    for n in users:
        (tmp_path / n).write_text("mine")
    assert atomic.clean_leftovers(tmp_path / "shards") == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(users)
    assert atomic.clean_tree(tmp_path) == 0


def test_run_refuses_a_user_folder_and_leaves_user_files_in_its_own(calibrated, tmp_path):
    user = tmp_path / "home"
    user.mkdir()
    (user / ".bashrc.tmp.1").write_text("mine")
    r = CliRunner().invoke(
        main, ["-q", "run", str(calibrated.parent / "pipe.toml"), str(calibrated), "-o", str(user)]
    )
    assert r.exit_code == 2 and "not a rigdata run folder" in r.output, r.output
    assert _snapshot(user) == {".bashrc.tmp.1": b"mine"}
    out = tmp_path / "out"
    res = runner.run(calibrated.parent / "pipe.toml", [calibrated], out, workers=1, progress=False)
    assert not res.failed, res.failed
    mine = {
        "work/notes/.draft.tmp.txt": b"a",
        "work/.x.tmp-1": b"b",
        ".y.old-2": b"c",
        "shards-notes.txt": b"d",
    }
    for rel, data in mine.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    dead = 2**22 + 54321
    (out / "work" / calibrated.name / f".rigdata-tmp-mvs-{dead}").mkdir()
    runner.run(calibrated.parent / "pipe.toml", [calibrated], out, workers=1, progress=False)
    for rel, data in mine.items():
        assert (out / rel).read_bytes() == data
    assert not (out / "work" / calibrated.name / f".rigdata-tmp-mvs-{dead}").exists()
    # the pipeline as --pipeline, like every other command (the positional form above is an alias)
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "run",
            "--pipeline",
            str(calibrated.parent / "pipe.toml"),
            str(calibrated),
            "-o",
            str(out),
            "--workers",
            "1",
        ],
    )
    assert r.exit_code == 0 and "1 skipped" in r.output, r.output


def test_a_stage_folder_rigdata_did_not_write_is_not_replaced(calibrated, tmp_path):
    w = tmp_path / "w"
    (w / "sfm").mkdir(parents=True)
    (w / "sfm/mine.txt").write_text("mine")
    # refused as a work folder rigdata did not make (issue 23), before the stage folder's own check
    with pytest.raises(InputError, match="not a rigdata work folder .it holds sfm"):
        sfm_stage.run(
            sfm_stage.SfmConfig(calibration_file="calibration.json"), w, capture=calibrated
        )
    assert (w / "sfm/mine.txt").read_text() == "mine"


def test_simulate_does_not_replace_a_user_folder(tmp_path):
    from rigdata.sim import simulate as sim

    d = tmp_path / "sim-tiny-s5-0000"
    d.mkdir()
    (d / "mine.txt").write_text("mine")
    with pytest.raises(InputError, match="not a capture the simulator wrote"):
        sim.run(tmp_path, count=1, seed=5, preset="tiny", progress=False)
    assert (d / "mine.txt").read_text() == "mine"


# ---------------------------------------------------------------- checkpoints load weights only


class _Exploit:
    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (Path.write_text, (Path(self.path), "pwned"))


def test_a_crafted_checkpoint_is_refused_without_running(tmp_path):
    torch = pytest.importorskip("torch")
    from rigdata.train.trainer import load_checkpoint

    marker = tmp_path / "ran.txt"
    ck = tmp_path / "checkpoint.pt"
    torch.save({"format": "rigdata-du2net-1", "payload": _Exploit(str(marker))}, ck)
    with pytest.raises(InputError, match="refuses to unpickle"):
        load_checkpoint(ck)
    assert not marker.exists()
    r = CliRunner().invoke(main, ["-q", "evaluate", "--checkpoint", str(ck), str(tmp_path)])
    assert r.exit_code == 2 and not marker.exists(), r.output
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps(_Exploit(str(marker))))
    with pytest.raises(InputError):
        load_checkpoint(raw)
    assert not marker.exists()


# ---------------------------------------------------------------- every network wait has a deadline


def _serve(kind: str, stop: threading.Event) -> int:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    srv.settimeout(0.2)
    conns = []

    def loop():
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except TimeoutError:
                continue
            conns.append(c)
            if kind == "http":  # answers anything with an HTTP error, as a web server does
                c.settimeout(0.5)
                try:
                    c.recv(1024)
                except OSError:
                    pass
                c.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            elif kind == "garbage":
                c.sendall(b"\xff" * 8)
        srv.close()

    threading.Thread(target=loop, daemon=True).start()
    return srv.getsockname()[1]


@pytest.mark.parametrize("kind", ["silent", "http", "garbage"])
def test_scheduler_that_is_not_dask_fails_within_the_deadline(kind):
    stop = threading.Event()
    port = _serve(kind, stop)
    t0 = time.monotonic()
    try:
        with pytest.raises(InputError, match="127.0.0.1"):
            runner.connect_client(f"tcp://127.0.0.1:{port}", timeout=1.5)
    finally:
        stop.set()
    assert time.monotonic() - t0 < 8


def test_unreachable_scheduler_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(InputError, match="cannot reach"):
        runner.connect_client(f"tcp://127.0.0.1:{port}", timeout=1)
    with pytest.raises(InputError, match="tcp://HOST:PORT"):
        runner.probe_scheduler("http://", 1)


# ---------------------------------------------------------------- configuration range-checked on load


@pytest.mark.parametrize(
    "setting, key",
    [
        (["mvs.num_planes=1"], "mvs.num_planes"),
        (["mvs.num_planes=0"], "mvs.num_planes"),
        (["mvs.num_planes=-4"], "mvs.num_planes"),
        (["mvs.near_m=5", "mvs.far_m=1"], "mvs.near_m"),
        (["mvs.near_m=0"], "mvs.near_m"),
        (["mvs.near_m=nan"], "mvs.near_m"),
        (["mvs.far_m=inf"], "mvs.far_m"),
        (["mvs.sigma_spatial=0"], "mvs.sigma_spatial"),
        (["mvs.width=0"], "mvs.width"),
        (["confidence.sigma_px=0"], "confidence.sigma_px"),
        (["occlusion.delta_px=-1"], "occlusion.delta_px"),
        (["rectify.width=-5", "rectify.height=10"], "rectify.width"),
        (["rectify.min_coverage=2"], "rectify.min_coverage"),
        (["sfm.attempts=0"], "sfm.attempts"),
        (["sfm.max_seconds=0"], "sfm.max_seconds"),
        (["pack.test_fraction=1.5"], "pack.test_fraction"),
    ],
)
def test_nonsense_settings_are_refused_naming_the_key(setting, key):
    with pytest.raises(InputError, match=key.replace(".", r"\.")):
        config.build(None, setting)


def test_nonsense_setting_exits_2_before_any_work(tiny_capture, tmp_path):
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "build-gt",
            str(tiny_capture),
            "-o",
            str(tmp_path / "w"),
            "--set",
            "mvs.near_m=5",
            "--set",
            "mvs.far_m=1",
        ],
    )
    assert r.exit_code == 2 and "mvs.near_m" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "w").exists()


def test_binary_and_invalid_pipeline_files(tmp_path):
    p = tmp_path / "p.toml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe")
    with pytest.raises(InputError, match="not a text file"):
        config.build(p)
    p.write_text("[mvs]\nnum_planes = 1\n")
    with pytest.raises(InputError, match=r"p\.toml: mvs\.num_planes = 1"):
        config.build(p)


# ---------------------------------------------------------------- calibrations that would give confident nonsense


def test_calibration_with_every_camera_at_one_pose_is_refused(calibrated, tmp_path):
    doc = read_json(calibrated / "truth/calibration.json")
    one = doc["views"]["p2_wide"]["cam_from_world"]
    for v in doc["views"].values():
        v["cam_from_world"] = copy.deepcopy(one)
    write_json(tmp_path / "c.json", doc)
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "build-gt",
            str(calibrated),
            "-o",
            str(tmp_path / "w"),
            "--calibration",
            str(tmp_path / "c.json"),
        ],
    )
    assert r.exit_code == 2 and "no baseline" in r.output, r.output
    assert not (tmp_path / "w").exists()


def test_another_captures_calibration_is_refused_unless_allowed(calibrated, tmp_path):
    doc = read_json(calibrated / "truth/calibration.json")
    doc["capture_id"] = "some-other-capture"
    write_json(tmp_path / "c.json", doc)
    cap = load_capture(calibrated)
    with pytest.raises(InputError, match="some-other-capture"):
        load_calibration(tmp_path / "c.json", cap)
    assert len(load_calibration(tmp_path / "c.json", cap, check_capture_id=False)) == len(cap.views)
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "sfm",
            str(calibrated),
            "-o",
            str(tmp_path / "w"),
            "--calibration",
            str(tmp_path / "c.json"),
            "--set",
            "sfm.calibration_any_capture=true",
        ],
    )
    assert r.exit_code == 0, r.output


def test_intrinsics_with_the_wrong_parameter_count(tiny_copy):
    m = json.loads((tiny_copy / "capture.json").read_text())
    m["views"][0]["prior_intrinsics"]["params"] = m["views"][0]["prior_intrinsics"]["params"][
        :3
    ]  # PINHOLE with 3
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    r = CliRunner().invoke(main, ["validate", str(tiny_copy)])
    assert r.exit_code == 2 and "params" in r.output and "Traceback" not in r.output, r.output


# ---------------------------------------------------------------- blank views, non-finite results


def test_a_blank_view_is_flagged_and_left_out(calibrated, tmp_path):
    cap = tmp_path / calibrated.name
    shutil.copytree(calibrated, cap)
    img = read_png(cap / "images/p4_tele.png")
    write_png(cap / "images/p4_tele.png", np.zeros_like(img))
    r = CliRunner().invoke(main, ["validate", str(cap)])
    assert r.exit_code == 0 and "blank" in r.output and "p4_tele" in r.output, r.output
    res = build_gt.run(
        config.build(calibrated.parent / "pipe.toml"), cap, tmp_path / "w", progress=False
    )
    assert "p4_tele" not in res.mvs.depth
    rec = read_json(tmp_path / "w/mvs/stage.json")
    assert any(s["item"] == "p4_tele" and "blank" in s["reason"] for s in rec["skipped"])


def test_non_finite_depth_is_refused(calibrated, tmp_path, monkeypatch):
    from rigdata.stages import mvs

    real = mvs.sweep_view

    def nan_sweep(*a, **k):
        d, b, c = real(*a, **k)
        d = d.copy()
        d[0, 0] = np.nan
        return d, b, c

    monkeypatch.setattr(mvs, "sweep_view", nan_sweep)
    cfgs = config.build(calibrated.parent / "pipe.toml")
    with pytest.raises(StageError, match="non-finite depth"):
        build_gt.run(cfgs, calibrated, tmp_path / "w", progress=False)
    assert not (tmp_path / "w/mvs").exists()


# ---------------------------------------------------------------- caches keyed by code; stale packs


def test_a_record_of_other_code_is_redone(calibrated, tmp_path, caplog):
    w = tmp_path / "w"
    cfg = sfm_stage.SfmConfig(calibration_file="calibration.json")
    sfm_stage.run(cfg, w, capture=calibrated)
    assert sfm_stage.run(cfg, w, capture=calibrated).reused
    rec = read_json(w / "sfm/stage.json")
    rec["algorithm"] = "0"
    write_json(w / "sfm/stage.json", rec)
    caplog.set_level("INFO")
    again = sfm_stage.run(cfg, w, capture=calibrated)
    assert not again.reused and "computed by other code" in caplog.text


def test_pack_refuses_a_stale_work_folder(work, tmp_path):
    w = tmp_path / "w"
    shutil.copytree(work, w)
    (w / "mvs/depth_p2_wide.exr").write_bytes(
        (w / "mvs/depth_p0_wide.exr").read_bytes()
    )  # mvs redone since
    with pytest.raises(InputError, match="nothing to pack.*stale"):
        pack.run(pack.PackConfig(), [w], tmp_path / "shards", progress=False)
    r = CliRunner().invoke(main, ["-q", "pack", str(w), str(work), "-o", str(tmp_path / "s2")])
    assert r.exit_code == 0 and "stale" in r.output, r.output


def test_duplicate_capture_ids_skip_those_samples_not_the_pack(work, tmp_path):
    w2 = tmp_path / "copy"
    shutil.copytree(work, w2)
    with pytest.raises(InputError, match="shares its capture id"):
        pack.run(pack.PackConfig(), [work, w2], tmp_path / "shards", progress=False)


# ---------------------------------------------------------------- validate: the smaller cases


def _manifest(cap: Path) -> dict:
    return json.loads((cap / "capture.json").read_text())


def _errors(cap: Path) -> list[str]:
    return [str(p) for p in check_capture(cap)[1] if p.severity == "error"]


def test_validate_one_image_for_two_views(tiny_copy):
    m = _manifest(tiny_copy)
    m["views"][1]["image"] = m["views"][0]["image"]
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    assert any("same file" in e for e in _errors(tiny_copy))


def test_validate_identical_dual_pixel_halves(tiny_copy):
    m = _manifest(tiny_copy)
    v = next(v for v in m["views"] if "dual_pixel" in v)
    shutil.copy(tiny_copy / v["dual_pixel"]["a"], tiny_copy / v["dual_pixel"]["b"])
    assert any("identical" in e for e in _errors(tiny_copy))
    v["dual_pixel"]["b"] = v["dual_pixel"]["a"]
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    assert any("same file" in e for e in _errors(tiny_copy))


def test_validate_two_wide_views_on_one_phone(tiny_copy):
    m = _manifest(tiny_copy)
    tele = next(v for v in m["views"] if v["camera"] == "tele")
    tele["camera"] = "wide"
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    assert any("more than one wide" in e for e in _errors(tiny_copy))


def test_validate_links_out_of_the_capture(tiny_copy, tmp_path):
    outside = tmp_path / "outside.png"
    shutil.copy(tiny_copy / "images/p0_wide.png", outside)
    (tiny_copy / "images/p0_wide.png").unlink()
    os.symlink(outside, tiny_copy / "images/p0_wide.png")
    assert any("outside the capture" in e for e in _errors(tiny_copy))


def test_validate_capture_id_with_a_newline(tiny_copy):
    m = _manifest(tiny_copy)
    m["capture_id"] += "\n"
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    assert any("capture_id" in e for e in _errors(tiny_copy))


# ---------------------------------------------------------------- verify and the trainer's shard checks


@pytest.fixture
def shards(work, tmp_path) -> Path:
    out = tmp_path / "shards"
    pack.run(pack.PackConfig(test_fraction=0.5), [work], out, progress=False)
    return out


def _reseal(shards: Path, edit) -> None:
    """Rewrite the first shard through ``edit(members) -> members`` and fix its index entry (sha256, size)."""
    idx = read_json(shards / "index.json")
    s = idx["shards"][0]
    p = shards / s["name"]
    with tarfile.open(p) as t:
        members = [(m, t.extractfile(m).read() if m.isfile() else None) for m in t]
    members = edit(members)
    with tarfile.open(p, "w") as t:
        for m, data in members:
            t.addfile(m, io.BytesIO(data) if data is not None else None)
    from rigdata.io.files import sha256_file

    s["sha256"], s["bytes"] = sha256_file(p), p.stat().st_size
    write_json(shards / "index.json", idx)


def test_verify_a_stray_shard_and_a_sample_in_both_splits(shards):
    shutil.copy(next(shards.glob("*.tar")), shards / "train-000099.tar")
    idx = read_json(shards / "index.json")
    cid = (idx["split"]["train"] + idx["split"]["test"])[0]
    idx["split"]["train"] = sorted(set(idx["split"]["train"]) | {cid})
    idx["split"]["test"] = sorted(set(idx["split"]["test"]) | {cid})
    write_json(shards / "index.json", idx)
    probs = pack.verify(shards, progress=False)
    assert any("does not list" in p for p in probs) and any(
        "both the train and the test" in p for p in probs
    ), probs


def test_verify_a_symlink_member(shards):
    def edit(members):
        m = tarfile.TarInfo(members[0][0].name.split(".")[0] + ".link.png")
        m.type, m.linkname = tarfile.SYMTYPE, "/etc/passwd"
        return members + [(m, None)]

    _reseal(shards, edit)
    probs = pack.verify(shards, progress=False)
    assert any("not a regular file" in p for p in probs), probs


def test_trainer_refuses_a_resealed_shard_before_any_step(shards):
    from rigdata.io import shards as shards_io

    def edit(members):
        m = copy.copy(members[0][0])
        m.name = m.name.split(".")[0] + ".extra.bin"
        m.size = 3
        return members + [(m, b"abc")]

    _reseal(shards, edit)
    with pytest.raises(InputError, match="unexpected members"):
        shards_io.check_shards(shards)
    assert any("unexpected members" in p for p in pack.verify(shards, progress=False))


# ---------------------------------------------------------------- environment failures are clear, exit 2


def test_disk_full_is_a_clear_message(calibrated, tmp_path, monkeypatch):
    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "w/x"))

    monkeypatch.setattr(sfm_stage, "write_json", full)
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "sfm",
            str(calibrated),
            "-o",
            str(tmp_path / "w"),
            "--calibration",
            str(calibrated / "calibration.json"),
        ],
    )
    assert r.exit_code == 2 and "no space left" in r.output and "internal error" not in r.output, (
        r.output
    )
    assert not list((tmp_path / "w").glob(".rigdata-tmp-*"))


def test_unwritable_png_is_a_clear_message(tmp_path):
    with pytest.raises(InputError, match="cannot write the PNG"):
        write_png(tmp_path / "x.notanimageformat", np.zeros((2, 2), np.uint8))
