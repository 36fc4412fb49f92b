"""``rigdata bench train-value --quick``: the whole comparison, at a minute's size."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from rigdata.cli import main  # noqa: E402
from rigdata.io.images import read_exr, read_png  # noqa: E402


def test_quick_train_value_trains_every_source_and_evaluates_against_the_truth(tmp_path):
    out = tmp_path / "tv"
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "bench",
            "train-value",
            "--out",
            str(out),
            "--quick",
            "--variants",
            "dc-only,du2net",
        ],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert set(res["sources"]) == {"rigdata", "sgbm", "truth"} and set(res["variants"]) == {
        "dc-only",
        "du2net",
    }
    # the du2net variant on rigdata's labels is the rigdata source's run, not a second training
    assert not (out / "runs" / "variant-du2net-s0").exists()
    assert res["variants"]["du2net"]["all_mae"] == res["sources"]["rigdata"]["all_mae"]
    assert res["protocol"]["jobs"] == 2  # the default: two runs at once, in worker processes
    assert res["protocol"]["crop"] == [32, 48] and res["protocol"]["lr_schedule"] == "cosine"
    assert res["protocol"]["dc_cost"] == "cosine"  # the cost that learns at this size
    assert res["protocol"]["detach_fit"] is True
    # the floor: one constant per test image; it is a real figure, above 0
    assert res["constant_floor"]["all_mae"] > 0
    assert res["train_captures"] == 2 and res["test_captures"] == 1
    for name in ("rigdata-s0", "sgbm-s0", "truth-s0", "variant-dc-only-s0"):
        run = out / "runs" / name
        ev = json.loads((run / "eval-test-truth.json").read_text())
        assert ev["against"] == "truth" and ev["samples"] == 1
        assert (run / "loss.png").is_file() or (run / "log.jsonl").is_file()
        pngs = list((out / "predictions" / name).glob("*.png"))
        assert pngs
        # right image, ground truth, prediction and the error map side by side
        pic, pred = read_png(pngs[0]), read_exr(pngs[0].with_suffix(".exr"))
        assert pic.shape[1] == 4 * pred.shape[1]
    cfgs = {
        n: json.loads((out / "runs" / n / "config.json").read_text())["train"]
        for n in ("sgbm-s0", "truth-s0")
    }
    assert cfgs["sgbm-s0"]["labels"] == "sgbm" and cfgs["truth-s0"]["labels"] == "truth"
    assert (out / "train-value.json").is_file()
    # the error split by where rigdata's labels are confident: a prediction exact there and
    # 3 px off elsewhere reads 0 and 3
    from rigdata.bench.train_value import LABELLED_CONF, label_regions
    from rigdata.io.images import write_exr
    from rigdata.train.data import loader

    shards, fake = out / "data" / "shards", tmp_path / "fake"
    fake.mkdir()
    for t, r in zip(loader(shards, "test", labels="truth"), loader(shards, "test")):
        lab = r["conf"][0, 0].numpy() >= LABELLED_CONF
        assert lab.any() and (~lab).any()
        pred = t["disp"][0, 0].numpy() + 3.0 * ~lab
        write_exr(fake / f"{t['key'][0]}.exr", pred.astype(np.float32))
    reg = label_regions(shards, fake)
    assert reg["labelled"]["mae"] == pytest.approx(0, abs=1e-6)
    assert reg["unlabelled"]["mae"] == pytest.approx(3, abs=1e-4)
    assert 0 < reg["labelled_share"] < 1
    assert all(np.isfinite(r["metrics"]["labelled"]["mae"]) for r in res["runs"])
    # a rerun reuses every finished run (the first ran two at a time, this one in-process)
    again = CliRunner().invoke(
        main,
        ["-q", "bench", "train-value", "--out", str(out), "--quick"]
        + ["--variants", "dc-only,du2net", "--jobs", "1"],
    )
    assert again.exit_code == 0, again.output
    assert all(
        r["train_seconds"] < 1 for r in json.loads(again.output.strip().splitlines()[-1])["runs"]
    )
    # a run of another DC cost is never reused as this one
    other = CliRunner().invoke(
        main, ["-q", "bench", "train-value", "--out", str(out), "--quick", "--dc-cost", "l1"]
    )
    assert other.exit_code != 0 and "dc_cost is cosine" in other.output
    assert "Traceback" not in other.output


def test_train_value_refuses_unknown_sources_before_any_work(tmp_path):
    r = CliRunner().invoke(
        main,
        ["-q", "bench", "train-value", "--out", str(tmp_path / "tv"), "--sources", "rigdata,magic"],
    )
    assert r.exit_code == 2 and "magic" in r.output and not (tmp_path / "tv").exists()
