"""rigdata run on a real Dask LocalCluster, kill -9 and resume, failures, packing, verify, DataLoader."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rigdata import config, runner
from rigdata.errors import InputError
from rigdata.io import shards as shards_io
from rigdata.io.images import read_exr, read_png
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.io.layout import ShardsLayout, WorkLayout
from rigdata.sim import simulate as sim
from rigdata.stages import occlusion, pack
from tests.pipelines import TINY_CALIBRATED

PIPE = TINY_CALIBRATED.format(test_fraction=0.4)
# files whose bytes legitimately differ between runs (timings, absolute paths)
VOLATILE = {"stage.json", "report.html", "report.json", "run.json", ".lock"}


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runcaps")
    for c in sim.run(root / "caps", count=4, seed=21, preset="tiny", progress=False):
        shutil.copy(c / "truth/calibration.json", c / "calibration.json")
    (root / "pipe.toml").write_text(PIPE)
    return root


@pytest.fixture(scope="module")
def reference(captures, tmp_path_factory) -> runner.RunResult:
    """An uninterrupted run on 2 workers."""
    return runner.run(
        captures / "pipe.toml",
        [captures / "caps"],
        tmp_path_factory.mktemp("ref") / "out",
        workers=2,
        progress=False,
    )


def _files(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in VOLATILE
    }


def test_run_on_local_cluster(reference):
    r = reference
    assert r.counts() == {"done": 4, "skipped": 0, "failed": 0}
    assert r.pack is not None and r.pack.samples == 4
    idx = read_json(r.out / "shards/index.json")
    assert schema_errors(idx, "shard-index") == []
    assert len(idx["split"]["train"]) + len(idx["split"]["test"]) == 4
    assert pack.verify(r.out / "shards", progress=False) == []
    rep = read_json(r.out / "report.json")
    assert rep["totals"]["packed"] == 4 and all(c["status"] == "done" for c in rep["captures"])
    html = (r.out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 4  # self-contained thumbnails


def test_local_workers_keep_glibcs_dynamic_mmap_threshold():
    # Dask's MALLOC_TRIM_THRESHOLD_ switches it off and doubles a training step (runner.py)
    client, cluster, n, threads = runner.local_cluster(1, 1)
    try:
        env = client.run(
            lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ["OMP_NUM_THREADS"])
        )
        assert list(env.values()) == [(None, "1")]
    finally:
        client.close()
        cluster.close()


def test_rerun_skips_everything(reference, captures):
    r = runner.run(
        captures / "pipe.toml", [captures / "caps"], reference.out, workers=2, progress=False
    )
    assert r.counts() == {"done": 0, "skipped": 4, "failed": 0}
    assert r.pack.reused


def test_killed_and_rerun_matches_uninterrupted(reference, captures, tmp_path):
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "rigdata.cli",
        "-q",
        "run",
        str(captures / "pipe.toml"),
        str(captures / "caps"),
        "-o",
        str(out),
        "--workers",
        "2",
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 120
    # kill it mid-run: once some capture has finished MVS but the run is not through
    while time.time() < deadline and not list((out / "work").glob("*/mvs/stage.json")):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "shards/index.json").exists(), "the run finished before it could be killed"
    time.sleep(1.0)
    # no orphan worker goes on writing after the run died
    snapshot = _files(out)
    time.sleep(2.0)
    assert _files(out) == snapshot
    r = runner.run(captures / "pipe.toml", [captures / "caps"], out, workers=2, progress=False)
    assert r.counts()["failed"] == 0
    # what had finished before the kill was reused, not redone
    assert any(v == "reused" for o in r.outcomes for v in o.stages.values())
    assert not [p for p in out.rglob("*") if p.name.startswith((".rigdata-tmp-", ".rigdata-old-"))]
    ref = _files(reference.out)
    got = _files(out)
    assert sorted(got) == sorted(ref)
    diff = [k for k in ref if ref[k] != got[k]]
    assert diff == [], diff[:5]


def test_a_corrupt_capture_fails_alone(captures, tmp_path):
    caps = tmp_path / "caps"
    shutil.copytree(captures / "caps", caps)
    bad = sorted(caps.iterdir())[1]
    (bad / "images/p1_wide.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    r = runner.run(captures / "pipe.toml", [caps], tmp_path / "out", workers=2, progress=False)
    assert r.counts() == {"done": 3, "skipped": 0, "failed": 1}
    (f,) = r.failed
    assert f.capture_id == bad.name and "p1_wide.png" in f.reason
    assert r.pack.samples == 3
    from click.testing import CliRunner

    from rigdata.cli import main

    res = CliRunner().invoke(
        main,
        [
            "-q",
            "run",
            str(captures / "pipe.toml"),
            str(caps),
            "-o",
            str(tmp_path / "out"),
            "--workers",
            "1",
        ],
    )
    assert res.exit_code == 2 and f"failed {bad.name}" in res.output


def test_joins_an_existing_cluster(reference, captures, tmp_path, monkeypatch):
    """--scheduler: the same code path on a cluster started elsewhere (here, a LocalCluster)."""
    from dask.distributed import LocalCluster

    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        r = runner.run(
            captures / "pipe.toml",
            [captures / "caps"],
            tmp_path / "out",
            scheduler=cluster.scheduler_address,
            progress=False,
        )
    assert r.counts() == {"done": 4, "skipped": 0, "failed": 0}
    assert _files(tmp_path / "out" / "shards") == _files(reference.out / "shards")
    monkeypatch.setattr(runner, "CONNECT_TIMEOUT_S", 3)
    with pytest.raises(InputError, match="cannot reach"):
        runner.run(
            captures / "pipe.toml",
            [captures / "caps"],
            tmp_path / "out2",
            scheduler="tcp://127.0.0.1:9",
            progress=False,
        )


def test_second_run_on_same_out_is_refused(captures, tmp_path):
    with runner.RunLock(tmp_path / "out"):
        with pytest.raises(InputError, match="another rigdata run"):
            runner.run(
                captures / "pipe.toml",
                [captures / "caps"],
                tmp_path / "out",
                workers=1,
                progress=False,
            )


def test_shards_through_webdataset_and_dataloader(reference):
    torch = pytest.importorskip("torch")
    sh = reference.out / "shards"
    n = 0
    for split in ("train", "test"):
        if not shards_io.shard_paths(sh, split):
            continue
        ds = shards_io.webdataset(sh, split)
        dl = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
        for s in dl:
            work = reference.out / "work" / s["meta"]["capture_id"]
            np.testing.assert_array_equal(
                np.asarray(s["disp_right"]), read_exr(WorkLayout(work).rectified("disp_right"))
            )
            np.testing.assert_array_equal(
                np.asarray(s["occ_left"]), read_exr(work / "occlusion/occ_left.exr")
            )
            np.testing.assert_array_equal(
                np.asarray(s["warp_right_dp"]),
                read_exr(WorkLayout(work).rectified("warp_right_dp")),
            )
            np.testing.assert_array_equal(
                np.asarray(s["left"]), read_png(WorkLayout(work).rectified("left"))
            )
            np.testing.assert_array_equal(
                np.asarray(s["dp_a"]), read_png(WorkLayout(work).rectified("dp_a"))
            )
            assert s["meta"]["split"] == split
            n += 1
    assert n == 4


def test_pack_is_reproducible_and_verify_catches_a_flipped_byte(reference, tmp_path):
    works = [reference.out / "work"]
    a = pack.run(
        pack.PackConfig(test_fraction=0.4, shard_size_mb=0.5), works, tmp_path / "a", progress=False
    )
    b = pack.run(
        pack.PackConfig(test_fraction=0.4, shard_size_mb=0.5),
        works,
        tmp_path / "b",
        force=True,
        progress=False,
    )
    assert len(a.shards) > 2  # the size cap rolls shards
    assert [p.read_bytes() for p in a.shards] == [p.read_bytes() for p in b.shards]
    assert pack.verify(tmp_path / "a", progress=False) == []
    victim = a.shards[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x01
    victim.write_bytes(bytes(data))
    problems = pack.verify(tmp_path / "a", progress=False)
    assert any("sha256 mismatch" in p and victim.name in p for p in problems)
    from click.testing import CliRunner

    from rigdata.cli import main

    res = CliRunner().invoke(main, ["-q", "verify", str(tmp_path / "a")])
    assert res.exit_code == 2 and "sha256" in res.output
    with pytest.raises(InputError):
        shards_io.check_shards(tmp_path / "a")


def test_split_is_deterministic_by_hash():
    ids = [f"cap-{i:04d}" for i in range(2000)]
    s1 = [pack.split_of(i, 0.25) for i in ids]
    assert s1 == [pack.split_of(i, 0.25) for i in ids]
    frac = s1.count("test") / len(ids)
    assert 0.22 < frac < 0.28
    assert pack.sample_key("a.b.c") == "a_b_c"


def test_index_pipeline_is_a_pipeline_file_that_reproduces_the_build(reference, captures, tmp_path):
    import tomllib

    from rigdata.stages.common import config_dict

    shards = reference.out / "shards"
    index = read_json(shards / "index.json")
    toml_text = ShardsLayout(shards).pipeline.read_text()
    doc = tomllib.loads(toml_text)
    assert schema_errors(doc, "pipeline") == []
    assert {k: v for k, v in doc.items() if k != "pipeline"} == index["pipeline"]
    # the pipeline file gives the very configuration the captures were built with
    (tmp_path / "p.toml").write_text(toml_text)
    rebuilt = config.build(tmp_path / "p.toml")
    used = config.build(captures / "pipe.toml")
    assert {s: config_dict(c) for s, c in rebuilt.items()} == {
        s: config_dict(c) for s, c in used.items()
    }
    assert set(index["pipeline"]) == {"sfm", "mvs", "confidence", "rectify", "occlusion", "pack"}
    # verify notices a pipeline.toml that no longer says what the index says
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    ShardsLayout(copy).pipeline.write_text(toml_text.replace("delta_px = 1.0", "delta_px = 3.0"))
    assert any("pipeline" in p for p in pack.verify(copy, progress=False))


def test_pack_refuses_work_folders_built_with_different_settings(reference, tmp_path):
    works = sorted(p for p in (reference.out / "work").iterdir() if p.is_dir())
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(works[0], a)
    shutil.copytree(works[1], b)
    occlusion.run(occlusion.OcclusionConfig(delta_px=2.0), b)  # b's occlusion/ with another Delta
    with pytest.raises(InputError, match=r"occlusion\.delta_px") as ei:
        pack.run(pack.PackConfig(), [a, b], tmp_path / "s", progress=False)
    assert str(a) in str(ei.value) and str(b) in str(ei.value)
    # refused before any shard: at most the claimed, empty output folder is there
    assert not (tmp_path / "s" / "index.json").exists() and not list((tmp_path / "s").glob("*.tar"))


def test_an_uncertain_calibration_is_flagged_in_the_samples_and_the_report(reference, tmp_path):
    """A capture whose SfM was kept by sfm.accept_uncertain: pack's meta.json and the report say so."""
    import tarfile

    from rigdata.report import capture_row
    from rigdata.stages import pack as pack_stage

    works = sorted(p for p in (reference.out / "work").iterdir() if p.is_dir())
    w = tmp_path / "work" / works[0].name
    shutil.copytree(works[0], w)
    rec_path = w / "sfm/stage.json"
    rec = read_json(rec_path)
    flag = "view p4_wide centre sigma: 3.1 mm > 2.5 (sfm.max_centre_sigma_mm)"
    timing = "the views' exposures start 9.5 ms apart (...) > 1 (sfm.max_sync_spread_ms): ..."
    rec["stats"] |= {"uncertain": True, "flags": [flag], "timing_flags": [timing]}
    rec_path.write_text(json.dumps(rec))
    res = pack_stage.run(pack_stage.PackConfig(), [w], tmp_path / "shards", progress=False)
    assert res.samples == 1
    idx = read_json(tmp_path / "shards/index.json")
    with tarfile.open(tmp_path / "shards" / idx["shards"][0]["name"]) as tar:
        meta = json.loads(
            next(
                tar.extractfile(m) for m in tar.getmembers() if m.name.endswith("meta.json")
            ).read()
        )
    assert meta["sfm"]["uncertain"] is True and meta["sfm"]["flags"] == [flag]
    assert meta["sfm"]["timing_flags"] == [timing]
    assert "expected_vertical_error" in meta
    row = capture_row(
        {
            "capture_id": rec["capture_id"],
            "status": "done",
            "reason": None,
            "seconds": 1.0,
            "work": str(w),
        },
        idx,
    )
    assert row["sfm"]["uncertain"] is True and row["sfm"]["flags"] == [flag]
    assert row["sfm"]["timing_flags"] == [timing]
    # the reference run's samples: given calibrations, never uncertain
    rep = read_json(reference.out / "report.json")
    assert rep["totals"]["sfm_uncertain"] == 0 and rep["totals"]["sfm_timing"] == 0
