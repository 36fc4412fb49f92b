"""Label sources (issue 28): SGBM pseudo-labels with a left-right check, and training on them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from rigdata.cli import main  # noqa: E402
from rigdata.errors import InputError  # noqa: E402
from rigdata.io import shards as shards_io  # noqa: E402
from rigdata.train import trainer  # noqa: E402
from rigdata.train.labels import relabel, sgbm_right  # noqa: E402

DATA = Path("/usr/share/doc/opencv-doc/examples/data")


def test_sgbm_labels_on_a_real_pair_are_mostly_right_where_confident():
    """Middlebury Aloe (real images, real ground truth of the left view), mirrored so that its
    left view is our right one, at half size: the confident pseudo-labels are dense and right."""
    import cv2

    if not (DATA / "aloeGT.png").is_file():
        pytest.skip("opencv-doc's sample data is missing (scripts/setup.sh installs it)")
    half = dict(fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    L = cv2.resize(cv2.imread(str(DATA / "aloeL.jpg"))[..., ::-1], None, **half)
    R = cv2.resize(cv2.imread(str(DATA / "aloeR.jpg"))[..., ::-1], None, **half)
    gt = cv2.imread(str(DATA / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    gt = cv2.resize(gt, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_NEAREST) / 2
    # mirrored: x_left' = x_right' + d holds with left' = flip(R), right' = flip(L)
    d, c = sgbm_right(np.ascontiguousarray(R[:, ::-1]), np.ascontiguousarray(L[:, ::-1]), gt.max())
    d, c = d[:, ::-1], c[:, ::-1]
    assert set(np.unique(c)) <= {0.0, 1.0} and np.all(d[c == 0] == 0)
    have = (gt > 0) & (c > 0)
    err = np.abs(d - gt)[have]
    density = have.sum() / (gt > 0).sum()
    assert density > 0.45 and np.mean(err > 2) < 0.06 and err.mean() < 1.2, (
        density,
        np.mean(err > 2),
        err.mean(),
    )
    # the left-right check removes wrong labels (measured: bad-2 4.4 % without it, 3.0 % with)
    raw = sgbm_right(
        np.ascontiguousarray(R[:, ::-1]),
        np.ascontiguousarray(L[:, ::-1]),
        gt.max(),
        lr_tolerance_px=1e9,
    )[0][:, ::-1]
    have_raw = (gt > 0) & (raw > 0)
    assert np.mean(np.abs(raw - gt)[have_raw] > 2) > 1.25 * np.mean(err > 2)


def test_relabel_replaces_the_right_view_labels_only(tiny_shards):
    s = next(iter(shards_io.webdataset(tiny_shards, "train")))
    assert relabel(s, "rigdata") is s
    r = relabel(s, "sgbm")
    assert r is not s and r["disp_right"].shape == s["disp_right"].shape
    assert not np.array_equal(r["conf_right"], s["conf_right"])
    for k in ("left", "right", "dp_a", "occ_right", "warp_right_dp"):
        assert r[k] is s[k]
    # SGBM on a 150x112 pair is sparse (13-26 % kept) but, where both are confident, agrees
    # with rigdata's labels (measured: 99.9-100 % within 2 px)
    both = (r["conf_right"] > 0) & (s["conf_right"] >= 0.5) & (s["disp_right"] > 0)
    assert both.sum() > 0.03 * both.size
    assert np.mean(np.abs(r["disp_right"] - s["disp_right"])[both] <= 2) > 0.95


def test_training_on_sgbm_labels_runs_records_and_resumes(tiny_shards, tmp_path):
    run = tmp_path / "run"
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "train-reference",
            str(tiny_shards),
            "--out",
            str(run),
            "--steps",
            "4",
            "--labels",
            "sgbm",
            "--log-every",
            "1",
            "--checkpoint-every",
            "2",
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads((run / "config.json").read_text())["train"]["labels"] == "sgbm"
    # resuming keeps the run's labels; another label source is refused
    cfg = trainer.TrainConfig(steps=6, labels="rigdata", log_every=1)
    with pytest.raises(InputError, match="sgbm labels"):
        trainer.run(cfg, tiny_shards, run, resume=True, progress=False)
    r = CliRunner().invoke(
        main,
        ["-q", "train-reference", str(tiny_shards), "--out", str(run), "--resume", "--steps", "6"],
    )
    assert r.exit_code == 0, r.output
    with pytest.raises(Exception, match="labels"):
        trainer.TrainConfig(labels="stereo-magic")


@pytest.fixture(scope="module")
def truth_shards(tiny_shards, tmp_path_factory):
    """The tiny shards' work folders packed again with the simulator's exact disparity."""
    from rigdata.stages import pack

    out = tmp_path_factory.mktemp("truthshards") / "shards"
    works = tiny_shards.parent / "work"
    pack.run(pack.PackConfig(test_fraction=0.34, truth_labels=True), [works], out, progress=False)
    return out


def test_exact_truth_is_packed_and_verified(truth_shards, tiny_shards):
    from rigdata.stages import pack

    assert pack.verify(truth_shards, progress=False) == []
    idx = shards_io.load_index(truth_shards)
    assert "truth_disp_right.npy" in idx["features"]
    assert "truth_disp_right.npy" not in shards_io.load_index(tiny_shards)["features"]
    s = next(iter(shards_io.webdataset(truth_shards, "train")))
    t = s["truth_disp_right"]
    assert t.shape == s["disp_right"].shape and t.dtype == np.float32
    assert (t > 0).mean() > 0.8 and set(s["meta"]["truth_sha256"]) >= {"truth/calibration.json"}
    # rigdata's confident ground truth is close to exact (the audit's figures: ~0.1 px)
    conf = (s["conf_right"] >= 0.5) & (s["disp_right"] > 0) & (t > 0)
    assert conf.mean() > 0.2
    assert np.mean(np.abs(s["disp_right"] - t)[conf] <= 1) > 0.95
    # the labels for training: exact where known
    r = relabel(s, "truth")
    assert np.array_equal(r["disp_right"], t) and np.array_equal(r["conf_right"] > 0, t > 0)
    with pytest.raises(InputError, match="pack.truth_labels"):
        relabel(next(iter(shards_io.webdataset(tiny_shards, "train"))), "truth")
    # a crafted meta.json cannot size SGBM's search beyond the image
    huge = s | {"meta": s["meta"] | {"disparity_px": [0, 1e12]}}
    assert relabel(huge, "sgbm")["disp_right"].max() <= s["left"].shape[1]
    assert (
        relabel(s | {"meta": {"disparity_px": ["x", None]}}, "sgbm")["conf_right"].shape == t.shape
    )


def test_training_on_truth_without_it_is_refused_before_any_step(tiny_shards, tmp_path):
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "train-reference",
            str(tiny_shards),
            "--out",
            str(tmp_path / "r"),
            "--labels",
            "truth",
            "--steps",
            "2",
        ],
    )
    assert r.exit_code == 2 and "pack.truth_labels" in r.output and "Traceback" not in r.output


def test_training_on_exact_truth_runs(truth_shards, tmp_path):
    cfg = trainer.TrainConfig(steps=2, labels="truth", log_every=1, workers=0)
    r = trainer.run(cfg, truth_shards, tmp_path / "run", progress=False)
    assert r.step == 2 and all(np.isfinite(p["total"]) for p in r.losses)


def test_an_index_declaring_unknown_members_is_refused(truth_shards, tmp_path):
    import shutil

    from rigdata.stages import pack

    bad = tmp_path / "bad"
    shutil.copytree(truth_shards, bad)
    idx = json.loads((bad / "index.json").read_text())
    idx["features"]["payload.npy"] = {"format": "npy", "dtype": "float32", "shape": [None]}
    (bad / "index.json").write_text(json.dumps(idx))
    assert any("declares features" in p for p in pack.verify(bad, progress=False))
    with pytest.raises(InputError, match="declares features"):
        shards_io.check_shards(bad)


def test_evaluate_against_exact_truth(truth_shards, tiny_shards, tmp_path):
    cfg = trainer.TrainConfig(steps=2, log_every=1, workers=0)
    trainer.run(cfg, truth_shards, tmp_path / "run", progress=False)
    ck = tmp_path / "run/checkpoint.pt"
    runner = CliRunner()
    r = runner.invoke(
        main,
        [
            "-q",
            "evaluate",
            "--checkpoint",
            str(ck),
            str(truth_shards),
            "--split",
            "train",
            "--against",
            "truth",
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "run/eval-train-truth.json").read_text())
    assert res["against"] == "truth" and res["samples"] == 2
    r2 = runner.invoke(
        main, ["-q", "evaluate", "--checkpoint", str(ck), str(truth_shards), "--split", "train"]
    )
    assert r2.exit_code == 0, r2.output
    plain = json.loads((tmp_path / "run/eval-train.json").read_text())
    # the same model against two references: different numbers, both finite
    assert res["metrics"]["all"]["mae"] != plain["metrics"]["all"]["mae"]
    assert np.isfinite(res["metrics"]["all"]["mae"])
    # shards without the truth: refused, naming the fix
    r3 = runner.invoke(
        main,
        [
            "-q",
            "evaluate",
            "--checkpoint",
            str(ck),
            str(tiny_shards),
            "--split",
            "train",
            "--against",
            "truth",
            "--out",
            str(tmp_path / "x.json"),
        ],
    )
    assert r3.exit_code == 2 and "pack.truth_labels" in r3.output
