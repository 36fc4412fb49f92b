"""train-reference and evaluate on tiny shards: the loss falls, resume is exact, the table is produced."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from rigdata.cli import main  # noqa: E402
from rigdata.errors import InputError  # noqa: E402
from rigdata.train import evaluate, trainer  # noqa: E402


def test_short_training_halves_the_loss(tiny_shards, tmp_path):
    cfg = trainer.TrainConfig(steps=30, lr=1e-3, log_every=1, checkpoint_every=10, workers=1)
    r = trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)
    tot = [p["total"] for p in r.losses]
    first, last = sum(tot[:3]) / 3, sum(tot[-3:]) / 3
    assert last <= 0.5 * first, (first, last)
    assert (tmp_path / "run/checkpoint.pt").is_file() and (tmp_path / "run/loss.png").is_file()
    logged = [json.loads(line) for line in (tmp_path / "run/log.jsonl").read_text().splitlines()]
    assert len(logged) == 30 and {"dc", "dp", "unref", "ref", "total", "lr", "steps_per_s"} <= set(logged[0])
    assert json.loads((tmp_path / "run/config.json").read_text())["train"]["variant"] == "du2net"
    with pytest.raises(InputError, match="--resume"):  # an existing run is not overwritten
        trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)


def test_resume_gives_the_same_next_step_loss(tiny_shards, tmp_path):
    cfg = trainer.TrainConfig(steps=5, lr=1e-3, lr_drop_at=0.6, log_every=1, checkpoint_every=1, workers=0)
    full = trainer.run(cfg, tiny_shards, tmp_path / "a", progress=False)
    trainer.run(cfg, tiny_shards, tmp_path / "b", progress=False, stop_after=3)
    rest = trainer.run(cfg, tiny_shards, tmp_path / "b", resume=True, progress=False)
    assert rest.step == 5 and [p["step"] for p in rest.losses] == [4, 5]
    for a, b in zip(full.losses[3:], rest.losses):
        assert a["lr"] == b["lr"]
        assert abs(a["total"] - b["total"]) <= 1e-5 * max(1.0, abs(a["total"])), (a, b)


def test_evaluate_and_cli(tiny_shards, tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["-q", "train-reference", str(tiny_shards), "--out", str(tmp_path / "run"),
                               "--steps", "2", "--variant", "dc-only", "--lr", "1e-3"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["-q", "evaluate", "--checkpoint", str(tmp_path / "run/checkpoint.pt"), str(tiny_shards),
                               "--split", "test", "--prediction-dir", str(tmp_path / "pred")])
    assert res.exit_code == 0, res.output
    assert "All Pixels" in res.output and "dc-only*" in res.output
    out = json.loads((tmp_path / "run/eval-test.json").read_text())
    assert out["samples"] >= 1 and set(out["metrics"]) == {"all", "all*", "occ", "occ*"}
    assert out["metrics"]["all*"]["mae"] <= out["metrics"]["all"]["mae"] + 1e-9  # the fit can only help (weighted LSQ)
    assert list((tmp_path / "pred").glob("*.png")) and list((tmp_path / "pred").glob("*.exr"))
    res = runner.invoke(main, ["evaluate", "--checkpoint", str(tmp_path / "nope.pt"), str(tiny_shards)])
    assert res.exit_code == 2 and "no checkpoint" in res.output
    res = runner.invoke(main, ["train-reference", str(tiny_shards), "--out", str(tmp_path / "r2"), "--device", "cuda:7"])
    assert res.exit_code == 2 and ("CUDA" in res.output or "cuda" in res.output)
