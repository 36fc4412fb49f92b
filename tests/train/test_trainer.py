"""train-reference and evaluate on tiny shards: the loss falls, resume is exact, the table is produced."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from rigdata.cli import main  # noqa: E402
from rigdata.errors import InputError  # noqa: E402
from rigdata.train import evaluate, trainer  # noqa: E402
from rigdata.train.checkpoint import load_checkpoint  # noqa: E402
from rigdata.train.model import Du2Net  # noqa: E402


def test_short_training_halves_the_loss(tiny_shards, tmp_path):
    cfg = trainer.TrainConfig(steps=30, lr=1e-3, log_every=1, checkpoint_every=10, workers=1)
    r = trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)
    tot = [p["total"] for p in r.losses]
    first, last = sum(tot[:3]) / 3, sum(tot[-3:]) / 3
    assert last <= 0.5 * first, (first, last)
    assert (tmp_path / "run/checkpoint.pt").is_file() and (tmp_path / "run/loss.png").is_file()
    logged = [json.loads(line) for line in (tmp_path / "run/log.jsonl").read_text().splitlines()]
    assert len(logged) == 30 and {
        "dc",
        "dp",
        "unref",
        "ref",
        "total",
        "lr",
        "steps_per_s",
        "grad_norm",
    } <= set(logged[0])
    assert json.loads((tmp_path / "run/config.json").read_text())["train"]["variant"] == "du2net"
    with pytest.raises(InputError, match="--resume"):  # an existing run is not overwritten
        trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)


def test_resume_gives_the_same_next_step_loss(tiny_shards, tmp_path):
    cfg = trainer.TrainConfig(
        steps=5, lr=1e-3, lr_drop_at=0.6, log_every=1, checkpoint_every=1, workers=0
    )
    full = trainer.run(cfg, tiny_shards, tmp_path / "a", progress=False)
    trainer.run(cfg, tiny_shards, tmp_path / "b", progress=False, stop_after=3)
    rest = trainer.run(cfg, tiny_shards, tmp_path / "b", resume=True, progress=False)
    assert rest.step == 5 and [p["step"] for p in rest.losses] == [4, 5]
    for a, b in zip(full.losses[3:], rest.losses):
        assert a["lr"] == b["lr"]
        assert abs(a["total"] - b["total"]) <= 1e-5 * max(1.0, abs(a["total"])), (a, b)


def test_evaluate_and_cli(tiny_shards, tmp_path):
    runner = CliRunner()
    res = runner.invoke(
        main,
        [
            "-q",
            "train-reference",
            str(tiny_shards),
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "2",
            "--variant",
            "dc-only",
            "--lr",
            "1e-3",
        ],
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        main,
        [
            "-q",
            "evaluate",
            "--checkpoint",
            str(tmp_path / "run/checkpoint.pt"),
            str(tiny_shards),
            "--split",
            "test",
            "--prediction-dir",
            str(tmp_path / "pred"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "All Pixels" in res.output and "dc-only*" in res.output
    out = json.loads((tmp_path / "run/eval-test.json").read_text())
    assert out["samples"] >= 1 and set(out["metrics"]) == {"all", "all*", "occ", "occ*"}
    for m in out[
        "metrics"
    ].values():  # what holds for any model (the fit's own guarantee: test_metrics.py)
        assert (
            m["mae"] >= 0
            and m["rmse"] >= m["mae"] - 1e-9
            and m["bad_1.25"] >= m["bad_2"] >= m["bad_3"] >= 0
        )
    assert list((tmp_path / "pred").glob("*.png")) and list((tmp_path / "pred").glob("*.exr"))
    res = runner.invoke(
        main, ["evaluate", "--checkpoint", str(tmp_path / "nope.pt"), str(tiny_shards)]
    )
    assert res.exit_code == 2 and "no checkpoint" in res.output
    res = runner.invoke(
        main,
        ["train-reference", str(tiny_shards), "--out", str(tmp_path / "r2"), "--device", "cuda:7"],
    )
    assert res.exit_code == 2 and ("CUDA" in res.output or "cuda" in res.output)


def test_eval_every_evaluates_the_test_split_during_training(tiny_shards, tmp_path):
    cfg = trainer.TrainConfig(
        steps=5,
        lr=1e-3,
        log_every=1,
        checkpoint_every=5,
        workers=0,
        eval_every=2,
        variant="dc-only",
    )
    trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run/eval.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 5] and all(
        r["split"] == "test" and r["samples"] >= 1 for r in rows
    )
    # the same figures as `rigdata evaluate` of the final checkpoint
    final = evaluate.run(tmp_path / "run/checkpoint.pt", tiny_shards, "test", progress=False)
    assert abs(final["metrics"]["all"]["mae"] - rows[-1]["metrics"]["all"]["mae"]) < 1e-6
    with pytest.raises(InputError, match="eval_every"):
        trainer.TrainConfig(eval_every=-1)


def test_gradient_clipping_limits_the_update(tiny_shards, tmp_path):
    """Clipped to a total norm far below Adam's eps, the first update is far smaller than lr;
    unclipped it is about lr (Adam's first step is lr * sign(g))."""

    def first_step(clip: float, where: str) -> float:
        cfg = trainer.TrainConfig(
            steps=1,
            lr=1e-3,
            lr_drop_at=1.0,
            log_every=1,
            checkpoint_every=1,
            workers=0,
            grad_clip_norm=clip,
            variant="dc-only",
        )
        torch.manual_seed(0)
        before = Du2Net("dc-only").state_dict()
        trainer.run(cfg, tiny_shards, tmp_path / where, progress=False)
        after = load_checkpoint(tmp_path / where / "checkpoint.pt")["model"]
        return max(
            float((after[k] - before[k]).abs().max())
            for k in before
            if before[k].is_floating_point()
        )

    free, clipped = first_step(0.0, "free"), first_step(1e-12, "clipped")
    assert 0.5e-3 < free <= 1.01e-3 and clipped < 0.05 * free, (free, clipped)
    logged = json.loads((tmp_path / "clipped/log.jsonl").read_text().splitlines()[0])
    assert logged["grad_norm"] > 1e-6  # the norm before clipping is what is logged
