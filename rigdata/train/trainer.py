"""``rigdata train-reference``: train Du²Net on rigdata shards, with atomic checkpoints and exact resume.

RUN/ holds ``config.json`` (the resolved configuration and the shard index's digest),
``checkpoint.pt`` (the latest: model, optimiser, step, samples consumed; written to a
temporary file and renamed), ``log.jsonl`` (one line per logged step: every loss term,
the learning rate, the gradient norm before clipping, steps/s), ``eval.jsonl`` (with
``eval_every``: the evaluation split's metrics, as ``rigdata evaluate`` computes them, every N
steps), ``best.pt`` (with ``eval_every``: the best evaluation's model) and ``loss.png`` (the
curve) at the end.

Optimisation as the paper: Adam, lr 3e-5, dropped to 3e-6 at 75 % of the steps
(``lr_drop_at``), batch 1; or (``lr_schedule = "cosine"``) a linear warm-up over
``warmup_steps`` then a cosine decay to ``lr * lr_drop_factor`` (Loshchilov & Hutter, SGDR,
2017), for short runs where one drop comes too late to matter.

Early stopping (Prechelt 1998): with ``eval_every``, the evaluation split (``eval_split``, e.g.
the pack's ``val`` split) is scored against ``eval_against`` -- by default the run's own label
source, so that no model sees a label it would not have in practice -- and every evaluation
that lowers the all-pixel MAE (by at least ``MIN_IMPROVEMENT``, 0.1 %) writes ``best.pt``;
after ``early_stop_patience`` evaluations without a lower MAE the run stops (0 = never). A
resumed run re-reads ``eval.jsonl`` and keeps the same best and the same count.

Augmentation (off by default: the paper describes none): ``crop_height`` / ``crop_width``
random crops and ``photometric`` per-view jitter, :func:`rigdata.train.data.augment`.

Gradients are clipped to a total L2 norm of ``grad_clip_norm`` (0 = no clipping; the paper
does not say). The learning rate is a function of the step, so a resumed run follows the same
schedule; the data stream skips what was consumed (see :mod:`rigdata.train.data`), so
``--resume`` continues exactly where a run stopped.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from rigdata.errors import InputError
from rigdata.io import shards as shards_io
from rigdata.io.atomic import MARKER, claim_output_dir, clean_leftovers, write_marker
from rigdata.io.files import JSON_LIMIT, read_limited
from rigdata.io.layout import TrainLayout
from rigdata.train.checkpoint import (
    config_json,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
    torch_device,
)
from rigdata.train.data import stream
from rigdata.train.evaluate import evaluate_model, summary
from rigdata.train.labels import LabelSource
from rigdata.train.losses import total_loss
from rigdata.train.model import Du2Net, Variant, hypotheses

__all__ = ["TrainConfig", "TrainResult", "run", "lr_at", "with_overrides"]

log = logging.getLogger(__name__)
GRAD_CLIP_NORM = 10.0  # default max total gradient norm (see the module docstring)
#: early stopping's min_delta: an evaluation counts as better when its all-pixel MAE is at
#: least this fraction below the best so far (noise-level changes do not reset the count)
MIN_IMPROVEMENT = 1e-3


def _better(mae: float, best: dict | None) -> bool:
    return best is None or mae < best["metrics"]["all"]["mae"] * (1 - MIN_IMPROVEMENT)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    steps: int = 2_000_000
    lr: float = 3e-5
    lr_drop_at: float = 0.75
    lr_drop_factor: float = 0.1
    batch_size: int = 1
    workers: int = 1
    variant: Variant = Variant.DU2NET
    device: str = "cpu"
    seed: int = 0
    shuffle: int = 0  # shuffle buffer (samples); 0 = index order
    log_every: int = 10
    checkpoint_every: int = 500
    huber_delta: float = 1.0
    lambdas: dict = field(default_factory=lambda: {"dp": 1.0, "dc": 10.0, "unref": 1.0, "ref": 1.0})
    split: str = "train"
    grad_clip_norm: float = GRAD_CLIP_NORM
    eval_every: int = 0  # steps between evaluations on eval_split; 0 = never
    eval_split: str = "test"
    # the reference the evaluations during training compare with: "" = the run's own label
    # source (rigdata, sgbm or truth); or one of those
    eval_against: str = ""
    early_stop_patience: int = 0  # evaluations without a lower MAE before stopping; 0 = never
    lr_schedule: str = "step"  # "step" (the paper's drop) or "cosine"
    warmup_steps: int = 0  # linear warm-up (cosine schedule)
    crop_height: int = (
        0  # random training crop of the rectified maps, px (multiple of 8); 0 = whole
    )
    crop_width: int = 0
    photometric: bool = False  # per-view gain / white balance / gamma jitter
    # the DC volume's range, px (paper: 128 = 16 hypotheses of 8 px); 0 = the training split's
    # largest meta.json disparity_px + 10 % (resolved when the run starts, and saved so)
    max_disparity_px: float = 128.0
    learn_temperature: bool = False  # learn t of the DC and DP volumes (model.py)
    # the DC volume's matching cost: "l1" (the paper's) or "cosine" (unit-length features;
    # rigdata.train.model, issue 28: the one of the two that learns stereo at `small` size)
    dc_cost: str = "l1"
    # the affine fit of D_DP takes D_DC as a constant (rigdata.train.model; off: the paper)
    detach_fit: bool = False
    # where the training labels come from (rigdata.train.labels): "rigdata" (the shards' ground
    # truth and C_gt) or "sgbm" (OpenCV SGBM pseudo-labels on the same rectified pairs, its
    # left-right check as the confidence); evaluation always uses the shards' ground truth
    labels: LabelSource = LabelSource.RIGDATA

    def __post_init__(self) -> None:
        from rigdata.checks import check_range

        check_range(
            "train",
            self,
            positive=("steps", "lr", "batch_size", "log_every", "checkpoint_every"),
            non_negative=(
                "grad_clip_norm",
                "eval_every",
                "workers",
                "early_stop_patience",
                "warmup_steps",
                "crop_height",
                "crop_width",
                "max_disparity_px",
            ),
            at_least={"lr_drop_at": 0},
            at_most={
                "lr_drop_at": 1,
                "steps": 100_000_000,
                "lr": 1.0,
                "batch_size": 256,
                "workers": 64,
                "log_every": 100_000_000,
                "checkpoint_every": 100_000_000,
                "eval_every": 100_000_000,
                "early_stop_patience": 1_000_000,
                "warmup_steps": 100_000_000,
                "crop_height": 16_384,
                "crop_width": 16_384,
                "max_disparity_px": 512,
            },
        )
        from rigdata.checks import config_error

        if self.labels not in set(LabelSource):  # a StrEnum: "sgbm" == LabelSource.SGBM
            raise config_error(
                "train", "labels", self.labels, f"must be one of {', '.join(LabelSource)}"
            )
        if self.eval_against and self.eval_against not in set(LabelSource):
            raise config_error(
                "train",
                "eval_against",
                self.eval_against,
                f"must be empty (the run's labels) or one of {', '.join(LabelSource)}",
            )
        from rigdata.train.model import DC_COSTS

        if self.dc_cost not in DC_COSTS:
            raise config_error(
                "train", "dc_cost", self.dc_cost, f"must be one of {', '.join(DC_COSTS)}"
            )
        if self.lr_schedule not in ("step", "cosine"):
            raise config_error("train", "lr_schedule", self.lr_schedule, "must be step or cosine")
        for k in ("crop_height", "crop_width"):
            if getattr(self, k) % 8:
                raise config_error(
                    "train",
                    k,
                    getattr(self, k),
                    "must be a multiple of 8 (the DC features' stride)",
                )
        if self.early_stop_patience and not self.eval_every:
            raise config_error(
                "train",
                "early_stop_patience",
                self.early_stop_patience,
                "needs eval_every (evaluations to count)",
            )

    @property
    def against(self) -> str:
        """The reference of the evaluations during training."""
        return str(self.eval_against or self.labels)


@dataclass
class TrainResult:
    run: Path
    step: int
    losses: list[dict]
    seconds: float
    stopped_early: bool = False  # early stopping ended the run before cfg.steps
    best: dict | None = None  # the evaluation best.pt holds (eval.jsonl's row), with eval_every


def lr_at(cfg: TrainConfig, step: int) -> float:
    """The learning rate of step ``step`` (0-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "cosine":
        import math

        if step < cfg.warmup_steps:
            return cfg.lr * (step + 1) / cfg.warmup_steps
        span = max(cfg.steps - cfg.warmup_steps, 1)
        t = min(max(step - cfg.warmup_steps, 0) / span, 1.0)
        lo = cfg.lr * cfg.lr_drop_factor
        return lo + (cfg.lr - lo) * 0.5 * (1 + math.cos(math.pi * t))
    return cfg.lr * (cfg.lr_drop_factor if step >= int(cfg.lr_drop_at * cfg.steps) else 1.0)


def run(
    cfg: TrainConfig,
    shards: str | Path,
    out: str | Path,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> TrainResult:
    """Train into ``out``; ``stop_after`` ends the call after that many steps (tests, staged runs)
    while the schedule still follows ``cfg.steps``."""
    from tqdm import tqdm

    shards, out = Path(shards), Path(out)
    index = shards_io.load_index(shards)
    dev = torch_device(cfg.device)
    _check_splits(cfg, shards)  # checksums and splits before any step
    if cfg.labels == LabelSource.TRUTH and "truth_disp_right.npy" not in index["features"]:
        raise InputError(  # before the loader's worker would meet it in the first sample
            "--labels truth: these shards hold no exact truth (pack them with --set "
            "pack.truth_labels=true)",
            shards / "index.json",
        )
    if (
        cfg.eval_every
        and cfg.against == LabelSource.TRUTH
        and "truth_disp_right.npy" not in index["features"]
    ):
        raise InputError(
            "evaluations against the exact truth: these shards hold no exact truth (pack them "
            "with --set pack.truth_labels=true)",
            shards / "index.json",
        )
    if not cfg.max_disparity_px:  # from the data, before anything is written
        cfg = replace(cfg, max_disparity_px=_data_range(shards, cfg.split, resume, out))
    torch.manual_seed(cfg.seed)
    # the run folder: new, empty, or one rigdata's trainer made (a user's config.json or
    # log.jsonl is never overwritten or appended to)
    _adopt_legacy_run(out)
    claim_output_dir(out, "train-run", "the training run folder (--out)")
    lay = TrainLayout(out)
    model, opt, step, consumed = _start(cfg, lay, dev, resume)
    out.mkdir(parents=True, exist_ok=True)
    lay.config.write_text(
        json.dumps(
            {
                "train": config_json(cfg),
                "shards": str(shards.resolve()),
                "shards_digest": index["source_digest"],
                "pipeline": index["pipeline"],
            },
            indent=1,
        )
    )
    ck_path = lay.checkpoint
    end = cfg.steps if stop_after is None else min(cfg.steps, step + stop_after)
    data = stream(
        shards,
        cfg.split,
        cfg.batch_size,
        cfg.workers,
        cfg.seed,
        cfg.shuffle,
        consumed,
        cfg.labels,
        (cfg.crop_height, cfg.crop_width),
        cfg.photometric,
    )
    best, since = _eval_history(out, cfg) if resume else (None, 0)
    stopped = bool(cfg.early_stop_patience) and since >= cfg.early_stop_patience
    losses: list[dict] = []
    t0 = time.perf_counter()
    last_t, last_step = t0, step
    bar = tqdm(total=end - step, desc=f"train {cfg.variant}", unit="step", disable=not progress)
    logf = open(lay.log, "a")
    try:
        model.train()
        while step < end and not stopped:
            batch = next(data)
            lr = lr_at(cfg, step)
            for g in opt.param_groups:
                g["lr"] = lr
            parts, gnorm = _step(cfg, model, opt, batch, dev)
            step += 1
            consumed += len(batch["key"])
            parts = {"step": step, **parts, "lr": lr, "grad_norm": float(gnorm)}
            losses.append(parts)
            if step % cfg.log_every == 0 or step == end:
                now = time.perf_counter()
                parts["steps_per_s"] = (step - last_step) / max(now - last_t, 1e-9)
                last_t, last_step = now, step
                logf.write(json.dumps(parts) + "\n")
                logf.flush()
                log.debug("step %d: %s", step, parts)
            bar.set_postfix(loss=f"{parts['total']:.3f}", ref=f"{parts['ref']:.3f}")
            bar.update()
            if step % cfg.checkpoint_every == 0 or step == end:
                save_checkpoint(ck_path, model, opt, step, consumed, cfg)
            if cfg.eval_every and (step % cfg.eval_every == 0 or step == end):
                row = _evaluate(model, shards, cfg.eval_split, step, out, cfg.against)
                if _better(row["metrics"]["all"]["mae"], best):
                    best, since = row, 0
                    save_checkpoint(lay.best, model, opt, step, consumed, cfg)
                else:
                    since += 1
                if cfg.early_stop_patience and since >= cfg.early_stop_patience:
                    stopped = True
                    log.info(
                        "train: early stop at step %d: %d evaluations without a lower MAE "
                        "than step %d's %.3f px",
                        step,
                        since,
                        best["step"],
                        best["metrics"]["all"]["mae"],
                    )
    finally:
        bar.close()
        logf.close()
    if stopped and step < cfg.steps:  # the last state, so that a resume knows where it is
        save_checkpoint(ck_path, model, opt, step, consumed, cfg)
    _plot(out)
    return TrainResult(out, step, losses, time.perf_counter() - t0, stopped, best)


def _data_range(shards: Path, split: str, resume: bool, out: Path) -> float:
    """``max_disparity_px`` = 0: a resumed run's saved value, else the largest confident
    label (``disp_right`` at ``conf_right`` >= 0.5, the shards' own ground truth, whatever the
    run's label source, so every source gets the same range) over the split's first samples
    (:func:`rigdata.io.shards.confident_disparity_max`) + 10 %, at least 8 px; without a
    confident label, the largest ``disparity_px`` of the split's ``meta.json``. The meta range
    spans every known disparity, the unconfident ones too (measured on `small`: 35-54 px where
    the confident labels and the truth end at 19-30 px), and a range twice the data's left the
    DC branch learning nothing (issue 28)."""
    if resume and TrainLayout(out).checkpoint.is_file():
        was = (load_checkpoint(TrainLayout(out).checkpoint).get("config") or {}).get(
            "max_disparity_px"
        )
        if was:
            return float(was)
    hi = shards_io.confident_disparity_max(shards, split)
    if hi is None:
        hi = shards_io.disparity_max(shards, split)
    if hi is None:
        raise InputError(
            f"max_disparity_px = 0: no {split} sample states its disparity range (meta.json "
            "disparity_px): give the range in pixels",
            shards_io.ShardsLayout(shards).index,
        )
    return max(8.0, round(1.1 * hi, 1))


def _eval_history(out: Path, cfg: TrainConfig) -> tuple[dict | None, int]:
    """From a resumed run's ``eval.jsonl``: the best evaluation (lowest all-pixel MAE) and
    how many evaluations came after it, so that early stopping goes on as if never cut."""
    lay = TrainLayout(out)
    if not cfg.eval_every or not lay.eval_log.is_file():
        return None, 0
    best, since = None, 0
    text = read_limited(lay.eval_log, JSON_LIMIT, "eval.jsonl").decode("utf-8", "replace")
    for line in text.splitlines():
        try:
            r = json.loads(line)
            mae = float(r["metrics"]["all"]["mae"])
        except (ValueError, KeyError, TypeError):
            continue  # a line a killed run cut short
        if _better(mae, best):
            best, since = r, 0
        else:
            since += 1
    return best, since


_RUN_NAMES = ("config.json", "checkpoint.pt", "best.pt", "log.jsonl", "eval.jsonl", "loss.png")


def _adopt_legacy_run(out: Path) -> None:
    """A run folder of a rigdata from before run folders carried the marker: only the trainer's
    own file names, and a checkpoint that loads as a rigdata checkpoint. It gets the marker, so
    that ``--resume`` goes on; anything else is left to :func:`claim_output_dir` to refuse."""
    lay = TrainLayout(out)
    if (
        not out.is_dir()
        or out.is_symlink()
        or (out / MARKER).exists()
        or not lay.checkpoint.is_file()
    ):
        return
    if any(p.name not in _RUN_NAMES and not p.name.startswith(".rigdata-") for p in out.iterdir()):
        return
    try:
        load_checkpoint(lay.checkpoint)
    except InputError:
        return
    write_marker(out, "train-run")


def _check_splits(cfg: TrainConfig, shards: Path) -> None:
    """The training split's (and with ``eval_every`` the evaluation split's) shards: there, and
    their checksums and members as the index says; else :class:`InputError` before any step."""
    shards_io.check_shards(shards, cfg.split)
    if not shards_io.shard_paths(shards, cfg.split):
        raise InputError(f"no {cfg.split} shards to train on", shards_io.ShardsLayout(shards).index)
    if cfg.eval_every:
        shards_io.check_shards(shards, cfg.eval_split)
        if not shards_io.shard_paths(shards, cfg.eval_split):
            raise InputError(
                f"--eval-every {cfg.eval_every}: the shards have no {cfg.eval_split} split to "
                "evaluate on (pack with a test or --val-fraction, or leave --eval-every out)",
                shards_io.ShardsLayout(shards).index,
            )


def _start(cfg: TrainConfig, lay: TrainLayout, dev, resume: bool) -> tuple:
    """The model and optimiser to train, fresh or (``resume``) from the run's checkpoint, and
    the step and samples consumed so far."""
    model = Du2Net(
        cfg.variant,
        max_disp=hypotheses(cfg.max_disparity_px),
        learn_temperature=cfg.learn_temperature,
        dc_cost=cfg.dc_cost,
        detach_fit=cfg.detach_fit,
    ).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ck_path = lay.checkpoint
    if resume and not ck_path.is_file():
        raise InputError("--resume: no checkpoint here to resume from", ck_path)
    clean_leftovers(ck_path)  # a checkpoint half written by a killed run
    if not resume:
        if ck_path.exists():
            raise InputError(
                "a run is already here: pass --resume to continue it, or choose another --out",
                ck_path,
            )
        return model, opt, 0, 0
    ck = load_checkpoint(ck_path, str(dev))
    if ck["variant"] != str(cfg.variant):
        raise InputError(f"the checkpoint is a {ck['variant']} model, not {cfg.variant}", ck_path)
    was = (ck.get("config") or {}).get("labels", "rigdata")
    if was != str(cfg.labels):
        raise InputError(f"the run was trained on {was} labels, not {cfg.labels}", ck_path)
    model = model_from_checkpoint(ck, ck_path, str(dev))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    try:
        opt.load_state_dict(ck["optimizer"])
    except (ValueError, KeyError, RuntimeError, TypeError) as e:
        raise InputError(f"the optimiser state does not fit the model ({e})", ck_path) from None
    log.info("train: resuming %s at step %d", ck_path, ck["step"])
    return model, opt, ck["step"], ck["consumed"]


def _step(cfg: TrainConfig, model, opt, batch: dict, dev) -> tuple[dict, torch.Tensor]:
    """One optimisation step: the losses of each output, the gradients clipped (the total norm
    before clipping is returned; ``grad_clip_norm`` 0 disables clipping but still measures it)."""
    o = model(batch)
    loss, parts = total_loss(
        o, batch["disp"].to(dev), batch["conf"].to(dev), cfg.lambdas, cfg.huber_delta
    )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm or float("inf"))
    opt.step()
    return parts, gnorm


def _evaluate(
    model: Du2Net, shards: Path, split: str, step: int, out: Path, against: str = "rigdata"
) -> dict:
    """Evaluate during training (``eval_every``) against ``against``'s labels: one line of
    ``eval.jsonl`` and a log line."""
    per, keys = evaluate_model(model, shards, split, progress=False, against=against)
    row = {
        "step": step,
        "split": split,
        "against": against,
        "samples": len(keys),
        "metrics": summary(per),
    }
    with open(TrainLayout(out).eval_log, "a") as f:
        f.write(json.dumps(row) + "\n")
    m = row["metrics"]["all"]
    log.info(
        "train: step %d, %s split (%d samples): MAE %.3f px, RMSE %.3f px, bad-2 %.1f %%",
        step,
        split,
        len(keys),
        m["mae"],
        m["rmse"],
        100 * m["bad_2"],
    )
    return row


def _plot(out: Path) -> None:
    """loss.png: the logged total and per-term losses against the step."""
    import cv2
    import numpy as np

    rows = []
    lay = TrainLayout(out)
    text = read_limited(lay.log, JSON_LIMIT, "log.jsonl").decode("utf-8", "replace")
    for n, line in enumerate(text.splitlines(), 1):
        try:
            r = json.loads(line) if line.strip() else None
        except ValueError:
            r = None
        if (
            isinstance(r, dict)
            and all(
                isinstance(r.get(k, 0.0), int | float)
                for k in ("step", "total", "dc", "dp", "unref", "ref")
            )
            and "step" in r
        ):
            rows.append(r)
        elif line.strip():  # a line a killed run cut short, or an edit: left out of the picture
            log.warning("train: %s line %d is not a log record; left out of loss.png", lay.log, n)
    if len(rows) < 2:
        return
    W, H, m = 640, 360, 40
    img = np.full((H, W, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in rows], float)
    keys = [k for k in ("total", "dc", "dp", "unref", "ref") if k in rows[0]]
    vals = {k: np.array([r.get(k, np.nan) for r in rows], float) for k in keys}
    lo = min(np.nanmin(np.log10(np.maximum(v, 1e-6))) for v in vals.values())
    hi = max(np.nanmax(np.log10(np.maximum(v, 1e-6))) for v in vals.values())
    colours = {
        "total": (0, 0, 0),
        "dc": (200, 60, 40),
        "dp": (40, 140, 40),
        "unref": (40, 80, 200),
        "ref": (180, 40, 180),
    }
    for i, k in enumerate(keys):
        x = m + (steps - steps.min()) / max(np.ptp(steps), 1) * (W - 2 * m)
        y = H - m - (np.log10(np.maximum(vals[k], 1e-6)) - lo) / max(hi - lo, 1e-6) * (H - 2 * m)
        pts = np.stack([x, y], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, colours[k][::-1], 2 if k == "total" else 1, cv2.LINE_AA)
        cv2.putText(
            img,
            k,
            (W - m - 60, m + 14 * i),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            colours[k][::-1],
            1,
            cv2.LINE_AA,
        )
    cv2.rectangle(img, (m, m), (W - m, H - m), (0, 0, 0), 1)
    cv2.putText(
        img,
        f"loss (log10 {lo:.2f}..{hi:.2f}) vs step {int(steps.min())}..{int(steps.max())}",
        (m, m - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    cv2.imwrite(str(lay.loss_plot), img)


def with_overrides(cfg: TrainConfig, **kw) -> TrainConfig:
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
