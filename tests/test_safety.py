"""Regression tests for issue 23 ("nothing written outside rigdata's outputs, nothing silently
mixed, no input that exhausts the machine"): one or more cases of every class the fault
campaign found. Each test names its class and case; ``tests/test_cases.py`` runs the case list
(these and issue 11's) through the command line as a table."""

from __future__ import annotations

import json
import os
import shutil
import struct
import tarfile
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rigdata import config, runner
from rigdata.cli import main
from rigdata.errors import InputError
from rigdata.io import ownership
from rigdata.io.files import read_limited
from rigdata.io.images import read_png, write_png
from rigdata.io.jsonio import read_json, write_json
from rigdata.stages import pack
from tests.test_reliability import _reseal, _snapshot, calibrated, work  # noqa: F401


def cli(*args: str):
    r = CliRunner().invoke(main, ["-q", *map(str, args)])
    assert "Traceback" not in r.output and "internal error" not in r.output, r.output
    return r


def png_header(width: int, height: int, colour: int = 2) -> bytes:
    """A PNG whose header says ``width`` x ``height`` (a decompression bomb's shape): IHDR, a
    tiny IDAT and IEND, so that only a reader that trusts the header allocates the pixels."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


@pytest.fixture
def shards(work, tmp_path) -> Path:  # noqa: F811
    out = tmp_path / "shards"
    pack.run(pack.PackConfig(test_fraction=0.0), [work], out, progress=False)
    return out


@pytest.fixture
def checkpoint(tmp_path) -> Path:
    from rigdata.train import trainer
    from rigdata.train.checkpoint import save_checkpoint
    from rigdata.train.model import Du2Net

    torch = pytest.importorskip("torch")
    model = Du2Net("dc-only")
    opt = torch.optim.Adam(model.parameters())
    p = tmp_path / "run" / "checkpoint.pt"
    p.parent.mkdir()
    save_checkpoint(p, model, opt, 1, 1, trainer.TrainConfig(variant="dc-only", steps=1))
    return p


# ------------------------------------------------------------------ rule 1: names and folders


@pytest.mark.parametrize(
    "bad", ["/etc/passwd", "../x", "a/b", "..", ".hidden", "", "a" * 200, "x."]
)
def test_child_refuses_names_that_are_paths(tmp_path, bad):
    with pytest.raises(InputError, match="not a plain name"):
        ownership.child(tmp_path, bad, "the key")


def test_child_refuses_a_link_out(tmp_path):
    (tmp_path / "k.exr").symlink_to("/etc/passwd")
    with pytest.raises(InputError, match="link"):
        ownership.child(tmp_path, "k", "the key", ".exr")


def test_shard_with_absolute_member_keys_is_refused(shards, tmp_path):
    """Case: member keys that are absolute paths; verify said ok, evaluate wrote there."""
    idx = read_json(shards / "index.json")
    key = idx["shards"][0]["keys"][0]
    target = tmp_path / "outside"

    def edit(members):
        for m, _ in members:
            m.name = m.name.replace(key, f"{target}/evil", 1)
        return members

    _reseal(shards, edit)
    idx = read_json(shards / "index.json")
    idx["shards"][0]["keys"] = [f"{target}/evil"]
    write_json(shards / "index.json", idx)
    r = cli("verify", shards)
    assert r.exit_code == 2 and "keys/0" in r.output and "does not match" in r.output, r.output
    with pytest.raises(InputError, match="invalid shard index"):
        from rigdata.io.shards import check_shards

        check_shards(shards)
    assert not target.exists()


def test_bench_label_cannot_leave_the_bench_folder(tmp_path):
    """Case: bench gt --label ../dataset deleted and replaced a neighbouring folder."""
    (tmp_path / "dataset").mkdir()
    (tmp_path / "dataset" / "mine.txt").write_text("mine")
    for label in ("../dataset", str(tmp_path / "dataset")):
        r = cli(
            "bench",
            "gt",
            "--out",
            tmp_path / "B",
            "--seeds",
            "1",
            "--preset",
            "tiny",
            "--label",
            label,
        )
        assert r.exit_code == 2 and "not a plain name" in r.output, r.output
    assert (tmp_path / "dataset" / "mine.txt").read_text() == "mine"


def test_trainer_never_writes_into_a_user_folder(shards, tmp_path):
    """Case: train-reference --out u overwrote a user's config.json and appended to log.jsonl."""
    u = tmp_path / "u"
    u.mkdir()
    (u / "config.json").write_text("my config")
    (u / "log.jsonl").write_text("my log\n")
    before = _snapshot(u)
    r = cli("train-reference", shards, "--out", u, "--steps", "1", "--variant", "dc-only")
    assert r.exit_code == 2 and "not a rigdata train-run folder" in r.output, r.output
    assert _snapshot(u) == before


def test_sfm_never_overwrites_or_deletes_a_user_log(tiny_copy, tmp_path):
    """Case: build-gt -o d with d/logs/sfm-colmap.log a user's file: overwritten or deleted."""
    d = tmp_path / "d"
    (d / "logs").mkdir(parents=True)
    (d / "logs" / "sfm-colmap.log").write_text("my notes")
    r = cli("sfm", tiny_copy, "-o", d)
    assert r.exit_code == 2 and "logs" in r.output, r.output
    assert (d / "logs" / "sfm-colmap.log").read_text() == "my notes"


def test_pack_force_keeps_a_user_file_in_the_shard_folder(work, shards):  # noqa: F811
    """Case: pack --force deleted a dataset card README.md placed in the shard folder."""
    (shards / "README.md").write_text("dataset card")
    r = cli("pack", work, "-o", shards, "--force")
    assert r.exit_code == 2 and "README.md" in r.output and "did not write" in r.output, r.output
    assert (shards / "README.md").read_text() == "dataset card"


def test_a_user_file_in_a_stage_folder_is_not_deleted(calibrated, work, tmp_path):  # noqa: F811
    w = tmp_path / "w"
    shutil.copytree(work, w)
    (w / "occlusion" / "notes.txt").write_text("mine")
    r = cli("occlusion", w, "--pipeline", calibrated.parent / "pipe.toml", "--force")
    assert r.exit_code == 2 and "notes.txt" in r.output, r.output
    assert (w / "occlusion" / "notes.txt").read_text() == "mine"


def test_simulate_does_not_delete_a_file_added_to_its_capture(tmp_path):
    from rigdata.sim import simulate as sim

    cap = sim.run(tmp_path, count=1, seed=5, preset="tiny", progress=False)[0]
    (cap / "calibration.json").write_text("{}")
    r = cli("simulate", tmp_path, "-n", "1", "-s", "5", "-p", "tiny")
    assert r.exit_code == 2 and "calibration.json" in r.output, r.output
    assert (cap / "calibration.json").read_text() == "{}"


def test_evaluate_out_cannot_replace_the_checkpoint(shards, checkpoint):
    """Case: evaluate --out equal to the checkpoint replaced the model."""
    before = checkpoint.read_bytes()
    r = cli("evaluate", "--checkpoint", checkpoint, shards, "--split", "train", "--out", checkpoint)
    assert r.exit_code == 2 and "checkpoint itself" in r.output, r.output
    mine = checkpoint.parent / "mine.json"
    mine.write_text('{"my": "results"}')
    r = cli("evaluate", "--checkpoint", checkpoint, shards, "--split", "train", "--out", mine)
    assert r.exit_code == 2 and "not a report rigdata wrote" in r.output, r.output
    assert checkpoint.read_bytes() == before and mine.read_text() == '{"my": "results"}'


# ------------------------------------------------------------------ rule 2: provenance


def _other_capture(calibrated, tmp_path, cid="sim-tiny-s99-0000") -> Path:  # noqa: F811
    o = tmp_path / cid
    shutil.copytree(calibrated, o)
    m = read_json(o / "capture.json")
    m["capture_id"] = cid
    write_json(o / "capture.json", m)
    return o


def test_rectify_refuses_another_capture(calibrated, work, tmp_path):  # noqa: F811
    """Case: rectify W --capture OTHER --force packed OTHER's RGB with W's depth."""
    w = tmp_path / "w"
    shutil.copytree(work, w)
    other = _other_capture(calibrated, tmp_path)
    r = cli(
        "rectify", w, "--capture", other, "--force", "--pipeline", calibrated.parent / "pipe.toml"
    )
    assert (
        r.exit_code == 2
        and "sim-tiny-s99-0000" in r.output
        and "was built from capture" in r.output
    )
    assert pack.unpackable_reason(w) is None  # the old, consistent rectified pair stays


def test_an_image_edited_after_the_build_is_not_packed_with_old_depth(calibrated, work, tmp_path):  # noqa: F811
    """Case: an image edited after a build, then only rectify / occlusion / pack rerun."""
    cap = tmp_path / calibrated.name
    shutil.copytree(calibrated, cap)
    w = tmp_path / "w"
    shutil.copytree(work, w)
    img = read_png(cap / "images/p2_wide.png")
    img[:8, :8] = 255 - img[:8, :8]
    write_png(cap / "images/p2_wide.png", img)
    r = cli("rectify", w, "--capture", cap, "--pipeline", calibrated.parent / "pipe.toml")
    assert r.exit_code == 2 and "images/p2_wide.png" in r.output, r.output
    # a record edited by hand to hide it is still caught by pack
    rec = read_json(w / "rectify/stage.json")
    rec["inputs"]["capture/images/p2_wide.png"] = "0" * 64
    write_json(w / "rectify/stage.json", rec)
    assert "images/p2_wide.png" in (pack.unpackable_reason(w) or "")


def test_pack_refuses_one_work_folder_twice(work, tmp_path):  # noqa: F811
    """Case: pack w0 w0 w1 dropped w0 with only a warning."""
    r = cli("pack", work, work, "-o", tmp_path / "s")
    assert r.exit_code == 2 and "given twice" in r.output, r.output
    assert not (tmp_path / "s").exists()


def test_audit_refuses_another_captures_truth(calibrated, work, tmp_path):  # noqa: F811
    """Case: audit W --truth OTHER/truth printed figures."""
    other = _other_capture(calibrated, tmp_path)
    t = read_json(other / "truth/calibration.json")
    t["capture_id"] = "sim-tiny-s99-0000"
    write_json(other / "truth/calibration.json", t)
    r = cli("audit", work, "--truth", other / "truth")
    assert r.exit_code == 2 and "the truth is of capture" in r.output, r.output


def test_stages_of_different_captures_are_not_packed(work, tmp_path):  # noqa: F811
    w = tmp_path / "w"
    shutil.copytree(work, w)
    rec = read_json(w / "mvs/stage.json")
    rec["capture_id"] = "someone-else"
    write_json(w / "mvs/stage.json", rec)
    assert "different captures" in pack.unpackable_reason(w)


# ------------------------------------------------------------------ rule 3: bounded reading


def test_a_decompression_bomb_view_is_refused_from_its_header(tiny_copy):
    """Case: a 30000x30000 PNG as a view: validate decoded it (12 GB); 100000^2: internal error."""
    for side in (30000, 100000):
        (tiny_copy / "images/p0_wide.png").write_bytes(png_header(side, side))
        t0 = time.perf_counter()
        r = cli("validate", tiny_copy)
        assert r.exit_code == 2 and f"{side}x{side}" in r.output, r.output
        assert time.perf_counter() - t0 < 10
    with pytest.raises(InputError, match="megapixels"):
        read_png(tiny_copy / "images/p0_wide.png")


def test_devices_and_fifos_are_refused_not_read(tiny_copy, tmp_path):
    """Case: --calibration /dev/zero, a capture.json or stage.json linked to /dev/zero or a FIFO."""
    r = cli("build-gt", tiny_copy, "-o", tmp_path / "w", "--calibration", "/dev/zero")
    assert r.exit_code == 2 and "/dev/zero" in r.output and "device" in r.output, r.output
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    (tiny_copy / "capture.json").unlink()
    (tiny_copy / "capture.json").symlink_to(fifo)
    t0 = time.perf_counter()
    r = cli("validate", tiny_copy)
    assert r.exit_code == 2 and "FIFO" in r.output, r.output
    assert time.perf_counter() - t0 < 10
    with pytest.raises(InputError, match="limit"):
        read_limited(Path(__file__), 10)


def test_deeply_nested_json_is_refused(tmp_path):
    p = tmp_path / "deep.json"
    p.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(InputError, match="nested deeper"):
        read_json(p)


def test_a_manifest_with_60000_views_is_refused_at_once(tiny_copy):
    m = read_json(tiny_copy / "capture.json")
    m["views"] = m["views"] * 6000
    write_json(tiny_copy / "capture.json", m)
    t0 = time.perf_counter()
    r = cli("validate", tiny_copy)
    assert r.exit_code == 2 and "at most 64" in r.output, r.output
    assert time.perf_counter() - t0 < 20


def test_a_huge_member_in_a_shard_is_refused_before_decoding(shards):
    """Case: a shard with a 30000x30000 left.png (checksum fixed): verify ok, evaluate 5 GB."""
    key = read_json(shards / "index.json")["shards"][0]["keys"][0]

    def edit(members):
        out = []
        for m, data in members:
            if m.name == f"{key}.left.png":
                data = png_header(30000, 30000)
                m.size = len(data)
            out.append((m, data))
        return out

    _reseal(shards, edit)
    r = cli("verify", shards)
    assert r.exit_code == 2 and "left.png" in r.output and "30000" in r.output, r.output
    from rigdata.io.shards import decode_sample

    with tarfile.open(next(shards.glob("*.tar"))) as t:
        raw = {"__key__": key}
        for m in t:
            raw[m.name.partition(".")[2]] = t.extractfile(m).read()
    with pytest.raises(InputError, match="30000"):
        decode_sample(raw)


def test_a_dual_pixel_scale_that_sends_warps_to_infinity_is_refused(tiny_copy):
    """Case: to_image.scale 1e-308 gave an all-inf warp_right_dp, packed."""
    m = read_json(tiny_copy / "capture.json")
    v = next(v for v in m["views"] if "dual_pixel" in v)
    v["dual_pixel"]["to_image"]["scale"] = [1e-308, 1e-308]
    write_json(tiny_copy / "capture.json", m)
    r = cli("validate", tiny_copy)
    assert r.exit_code == 2 and "scale" in r.output, r.output


# ------------------------------------------------------------------ rule 4: bounded settings


@pytest.mark.parametrize(
    "setting,key",
    [
        ("mvs.width=16384", "mvs.width"),
        ("mvs.sigma_spatial=0.0001", "mvs.sigma_spatial"),
        ("mvs.grid_oversample=100000", "mvs.grid_oversample"),
        ("mvs.zncc_window=100001", "mvs.zncc_window"),
        ("mvs.sigma_range=1e-9", "mvs.sigma_range"),
        ("confidence.edge_band_px=1000000000", "confidence.edge_band_px"),
        ("rectify.focal_scale=200", "rectify.focal_scale"),
        ("rectify.width=16384", "rectify.width"),
        ("mvs.num_planes=100000", "mvs.num_planes"),
        ("train.steps=1000000000000", "train.steps"),
    ],
)
def test_absurd_settings_are_refused_naming_the_key(setting, key):
    with pytest.raises(InputError, match=key.replace(".", r"\.")):
        config.build(None, (setting,)) if not setting.startswith("train") else _train(setting)


def _train(setting):
    from rigdata.train.trainer import TrainConfig

    k, v = setting.removeprefix("train.").split("=")
    TrainConfig(**{k: int(v)})


def test_mvs_memory_estimate_refuses_before_work():
    with pytest.raises(InputError, match=r"estimated to need .* GB, over the budget"):
        config.build(None, ("mvs.width=4000", "mvs.height=3000"))
    config.build(None, ())  # the defaults fit


def test_workers_and_threads_are_bounded_by_the_machine(calibrated, tmp_path):  # noqa: F811
    for opt in ("--workers", "--native-threads"):
        r = cli(
            "run",
            "--pipeline",
            calibrated.parent / "pipe.toml",
            calibrated,
            "-o",
            tmp_path / "o",
            opt,
            "100000",
        )
        assert r.exit_code == 2 and opt in r.output and "per core" in r.output, r.output


# ------------------------------------------------------------------ rule 5: every wait bounded


def test_a_scheduler_with_no_workers_fails_within_the_deadline(calibrated, tmp_path):  # noqa: F811
    """Case: run --scheduler to a real Dask scheduler with no workers hung forever."""
    import asyncio

    from distributed import Scheduler

    box: dict = {}
    stop = threading.Event()

    def serve():
        async def main_():
            s = await Scheduler(host="127.0.0.1", port=0, dashboard=False)
            box["addr"] = s.address
            while not stop.is_set():
                await asyncio.sleep(0.1)
            await s.close()

        asyncio.run(main_())

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    for _ in range(100):
        if "addr" in box:
            break
        time.sleep(0.1)
    try:
        t0 = time.perf_counter()
        with pytest.raises(InputError, match="no workers"):
            runner.run(
                calibrated.parent / "pipe.toml",
                [calibrated],
                tmp_path / "o",
                scheduler=box["addr"],
                worker_timeout=2,
                progress=False,
            )
        assert time.perf_counter() - t0 < 30
    finally:
        stop.set()
        th.join(10)


# ------------------------------------------------------------------ rule 6: not numbers


def test_a_nan_checkpoint_is_refused(shards, checkpoint):
    """Case: a checkpoint whose weights are all NaN: evaluate printed MAE nan, bad-d 0.0 %."""
    import torch

    ck = torch.load(checkpoint, weights_only=True)
    for t in ck["model"].values():
        if t.is_floating_point():
            t.fill_(float("nan"))
    torch.save(ck, checkpoint)
    r = cli("evaluate", "--checkpoint", checkpoint, shards, "--split", "train")
    assert r.exit_code == 2 and "NaN" in r.output, r.output


def test_non_finite_maps_are_never_written(tmp_path):
    from rigdata.io.images import write_exr

    with pytest.raises(InputError, match="infinite or NaN"):
        write_exr(tmp_path / "x.exr", np.array([[1.0, np.inf]], np.float32))
    with pytest.raises(InputError, match="infinite or NaN"):
        write_exr(tmp_path / "x.exr", np.array([[1e300]]))  # inf once it is float32
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ internal errors -> messages


def test_checkpoint_edits_and_devices_are_clear_errors(shards, checkpoint):
    import torch

    r = cli("evaluate", "--checkpoint", checkpoint, shards, "--split", "train", "--device", "tpu")
    assert r.exit_code == 2 and "--device tpu" in r.output, r.output
    ck = torch.load(checkpoint, weights_only=True)
    ck["variant"] = "du2net"  # another variant's weights than the name says
    torch.save(ck, checkpoint)
    r = cli("evaluate", "--checkpoint", checkpoint, shards, "--split", "train")
    assert r.exit_code == 2 and "do not fit" in r.output, r.output
    ck["variant"] = "made-up"
    torch.save(ck, checkpoint)
    r = cli("evaluate", "--checkpoint", checkpoint, shards, "--split", "train")
    assert r.exit_code == 2 and "variant" in r.output, r.output


def test_eval_every_without_a_test_split_is_refused_before_training(shards, tmp_path):
    t0 = time.perf_counter()
    r = cli(
        "train-reference",
        shards,
        "--out",
        tmp_path / "run",
        "--steps",
        "50",
        "--eval-every",
        "10",
        "--variant",
        "dc-only",
    )
    assert r.exit_code == 2 and "no test split" in r.output, r.output
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    assert time.perf_counter() - t0 < 30


def test_a_corrupt_log_on_resume_is_no_internal_error(shards, tmp_path):
    run = tmp_path / "run"
    args = ("train-reference", shards, "--out", run, "--steps", "2", "--variant", "dc-only")
    assert cli(*args).exit_code == 0
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 3, "total": "x"\n\x00garbage\n')
    r = cli(*args[:-4], "--steps", "3", "--variant", "dc-only", "--resume")
    assert r.exit_code == 0, r.output


def test_a_full_disk_while_packing_is_one_clear_message(work, tmp_path, monkeypatch, capfd):  # noqa: F811
    import errno

    real = pack._Shards.write

    def full(self, key, members):
        real(self, key, members)
        raise OSError(errno.ENOSPC, "No space left on device", str(self._path))

    monkeypatch.setattr(pack._Shards, "write", full)
    r = cli("pack", work, "-o", tmp_path / "s")
    assert r.exit_code == 2 and "no space left" in r.output, r.output
    import gc

    gc.collect()
    assert "Traceback" not in capfd.readouterr().err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".rigdata-tmp")]


def test_bench_real_refuses_a_linked_work_folder(tmp_path):
    out = tmp_path / "B"
    out.mkdir()
    (out / ".rigdata-output").write_text(json.dumps({"kind": "bench-real"}))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "precious").write_text("mine")
    (out / "work").symlink_to(elsewhere)
    r = cli("bench", "real", "--out", out)
    if (
        shutil.which("true")
        and not Path("/usr/share/doc/opencv-doc/examples/data/aloeL.jpg").exists()
    ):
        pytest.skip("needs opencv-doc's sample data")
    assert r.exit_code == 2 and "work" in r.output, r.output
    assert (elsewhere / "precious").read_text() == "mine"


def test_a_run_folder_from_before_the_marker_resumes(shards, tmp_path):
    """A run folder of an earlier rigdata (the trainer's own files, a rigdata checkpoint, no
    marker) still resumes; a folder with the same names but no checkpoint stays refused."""
    run = tmp_path / "run"
    args = ("train-reference", shards, "--out", run, "--variant", "dc-only")
    assert cli(*args, "--steps", "1").exit_code == 0
    (run / ".rigdata-output").unlink()
    r = cli(*args, "--steps", "2", "--resume")
    assert r.exit_code == 0, r.output
