"""The reference model: ``rigdata train-reference`` and ``rigdata evaluate``."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("train-reference")
@click.argument("shards", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--out",
    "run_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Run folder: config.json, checkpoint.pt, log.jsonl, loss.png.",
)
@click.option(
    "--steps", type=click.IntRange(1), default=None, help="Training steps (paper: 2,000,000)."
)
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda (cuda:N).")
@click.option(
    "--variant",
    type=click.Choice(["du2net", "dc-only", "rgb-refine"]),
    default="du2net",
    show_default=True,
    help="du2net; dc-only (DC volume only, StereoNet-like); rgb-refine (refinement with RGB only).",
)
@click.option(
    "--labels",
    type=click.Choice(["rigdata", "sgbm", "truth"]),
    default=None,
    help="Training labels: rigdata's ground truth and confidence (the default), or OpenCV SGBM "
    "pseudo-labels on the same rectified pairs (left-right check as the confidence), as a team "
    "without rigdata would make; or truth, the simulator's exact disparity (shards packed with "
    "--set pack.truth_labels=true), the upper bound. `rigdata evaluate` uses the shards' ground "
    "truth (or --against truth); --eval-every scores against these labels unless --eval-against. "
    "--resume keeps the run's.",
)
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly where it stopped.")
@click.option(
    "--lr", type=float, default=None, help="Learning rate (paper: 3e-5, /10 at 75% of the steps)."
)
@click.option("--batch-size", type=click.IntRange(1), default=None, help="Batch size (paper: 1).")
@click.option(
    "--workers",
    type=click.IntRange(0),
    default=None,
    help="DataLoader worker processes (default 1).",
)
@click.option(
    "--checkpoint-every",
    type=click.IntRange(1),
    default=None,
    help="Steps between checkpoints (default 500).",
)
@click.option(
    "--log-every",
    type=click.IntRange(1),
    default=None,
    help="Steps between log lines (default 10).",
)
@click.option("--seed", type=int, default=None)
@click.option(
    "--eval-every",
    type=click.IntRange(0),
    default=None,
    metavar="N",
    help="Evaluate on --eval-split every N steps (and at the end) into RUN/eval.jsonl, and keep "
    "the best evaluation's model as RUN/best.pt; 0 = never (default).",
)
@click.option(
    "--eval-split",
    type=click.Choice(["train", "val", "test"]),
    default=None,
    help="The split --eval-every scores (default test; val: the pack's --val-fraction split, "
    "for early stopping without looking at the test captures).",
)
@click.option(
    "--eval-against",
    type=click.Choice(["rigdata", "sgbm", "truth"]),
    default=None,
    help="The labels --eval-every scores against (default: the run's own --labels).",
)
@click.option(
    "--early-stop",
    "early_stop_patience",
    type=click.IntRange(0),
    default=None,
    metavar="K",
    help="Stop after K evaluations without a lower all-pixel MAE (needs --eval-every; 0 = never, "
    "the default). RUN/best.pt keeps the best model.",
)
@click.option(
    "--lr-schedule",
    type=click.Choice(["step", "cosine"]),
    default=None,
    help="step: the paper's drop to lr/10 at 75 % of the steps (default); cosine: warm-up "
    "(--warmup) then a cosine decay to lr/10.",
)
@click.option(
    "--warmup", "warmup_steps", type=click.IntRange(0), default=None, help="Warm-up steps (cosine)."
)
@click.option(
    "--crop",
    default=None,
    metavar="HxW",
    help="Train on random HxW crops of the rectified maps (multiples of 8; the DP images stay "
    "whole). Default: whole images, as the paper.",
)
@click.option(
    "--augment",
    "photometric",
    is_flag=True,
    default=None,
    help="Per-view photometric jitter (gain, white balance, gamma), as two phones' ISPs differ.",
)
@click.option(
    "--max-disparity",
    "max_disparity_px",
    type=click.FloatRange(0, 512),
    default=None,
    metavar="PX",
    help="The DC cost volume's range in pixels (paper: 128, 16 hypotheses of 8 px); 0 = the "
    "training split's largest meta.json disparity_px + 10 %.",
)
@click.option(
    "--learn-temperature",
    is_flag=True,
    default=None,
    help="Learn the softmax temperature of the DC and DP volumes (from the paper's 0.5).",
)
@click.option(
    "--dc-cost",
    type=click.Choice(["l1", "cosine"]),
    default=None,
    help="The DC cost volume's matching cost: l1 (the paper's, the default) or cosine (the "
    "features scaled to unit length first; learns stereo at sizes a CPU trains, README "
    '"Training that learns stereo on a CPU").',
)
@click.option(
    "--detach-fit",
    is_flag=True,
    default=None,
    help="The affine fit of D_DP to D_DC takes D_DC as a constant (no gradient into the DC "
    "branch through the fit; off: the paper).",
)
@click.option(
    "--grad-clip",
    type=click.FloatRange(0),
    default=None,
    metavar="NORM",
    help="Clip the gradients' total L2 norm to NORM; 0 = no clipping.  [default: 10]",
)
@click.pass_obj
def train_reference(
    obj,
    shards,
    run_dir,
    steps,
    device,
    variant,
    labels,
    resume,
    lr,
    batch_size,
    workers,
    checkpoint_every,
    log_every,
    seed,
    eval_every,
    eval_split,
    eval_against,
    early_stop_patience,
    lr_schedule,
    warmup_steps,
    crop,
    photometric,
    max_disparity_px,
    learn_temperature,
    dc_cost,
    detach_fit,
    grad_clip,
) -> None:
    """Train the bundled Du²Net reference model on rigdata SHARDS (the train split).

    Reads the shards through index.json (checksums verified), webdataset feeding a DataLoader.
    Adam, lr 3e-5 dropping to 3e-6 at 75% of the steps, batch 1, weighted Huber loss on the
    four outputs (lambda_DC = 10), gradients clipped (--grad-clip); or --lr-schedule cosine.
    Optional augmentation: --crop HxW random crops, --augment photometric jitter. With
    --eval-every N a split (--eval-split) is evaluated every N steps (RUN/eval.jsonl), the best
    model kept (RUN/best.pt) and, with --early-stop K, the run stopped after K evaluations
    without improvement. Checkpoints are atomic; --resume continues exactly.
    """
    from rigdata.options import parse_crop
    from rigdata.train import trainer

    crop_hw = parse_crop(crop) if crop else (None, None)
    # what a resume keeps from the run unless given again (a new --steps lengthens the schedule
    # but keeps the run's lr, batch size and seed)
    kept = {
        "steps": steps,
        "lr": lr,
        "batch_size": batch_size,
        "seed": seed,
        "grad_clip_norm": grad_clip,
        "labels": labels,
        "eval_every": eval_every,
        "eval_split": eval_split,
        "eval_against": eval_against,
        "early_stop_patience": early_stop_patience,
        "lr_schedule": lr_schedule,
        "warmup_steps": warmup_steps,
        "crop_height": crop_hw[0],
        "crop_width": crop_hw[1],
        "photometric": photometric,
        "max_disparity_px": max_disparity_px,
        "learn_temperature": learn_temperature,
        "dc_cost": dc_cost,
        "detach_fit": detach_fit,
    }
    cfg = trainer.with_overrides(
        trainer.TrainConfig(),
        device=device,
        variant=variant,
        workers=workers,
        checkpoint_every=checkpoint_every,
        log_every=log_every,
        **kept,
    )
    if resume:  # the checkpoint read once
        from rigdata.train.trainer import load_checkpoint

        was = load_checkpoint(run_dir / "checkpoint.pt", device)["config"]
        cfg = trainer.with_overrides(
            cfg, **{k: was[k] for k, v in kept.items() if v is None and k in was}
        )
    r = trainer.run(cfg, shards, run_dir, resume=resume, progress=obj["progress"])
    last = r.losses[-1] if r.losses else {}
    click.echo(
        f"train-reference: {cfg.variant} at step {r.step}/{cfg.steps}, loss {last.get('total', float('nan')):.4f} "
        f"(ref {last.get('ref', float('nan')):.4f}), {r.seconds:.1f} s"
    )
    click.echo(str(run_dir / "checkpoint.pt"))


@click.command()
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.argument("shards", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--split", default="test", show_default=True, type=click.Choice(["train", "val", "test"])
)
@click.option("--device", default="cpu", show_default=True)
@click.option(
    "--prediction-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Save each predicted disparity (EXR) and a preview (PNG) here.",
)
@click.option(
    "--out",
    "out_json",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="JSON file for the results (default: next to the checkpoint, eval-<split>.json).",
)
@click.option(
    "--against",
    type=click.Choice(["rigdata", "truth"]),
    default="rigdata",
    show_default=True,
    help="The reference: the shards' ground truth weighted by C_gt, or the simulator's exact "
    "disparity (shards packed with --set pack.truth_labels=true), every known pixel.",
)
@click.pass_obj
def evaluate(obj, checkpoint, shards, split, device, prediction_dir, out_json, against) -> None:
    """MAE, RMSE, bad-1.25/2/3 of a checkpoint on a split, weighted by C_gt (all pixels) and
    C_occ (occluded pixels), plain and affine-fitted ("*"), in the paper's table layout."""
    from rigdata.train import evaluate as ev

    out_json = out_json or checkpoint.parent / (
        f"eval-{split}.json" if against == "rigdata" else f"eval-{split}-truth.json"
    )
    res = ev.run(
        checkpoint,
        shards,
        split,
        device,
        prediction_dir,
        out_json,
        progress=obj["progress"],
        against=against,
    )
    click.echo(ev.format_table([res]))
    click.echo(f"written: {out_json}")
