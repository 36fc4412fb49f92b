"""``rigdata train-reference``: train Du²Net on rigdata shards, with atomic checkpoints and exact resume.

RUN/ holds ``config.json`` (the resolved configuration and the shard index's digest),
``checkpoint.pt`` (the latest: model, optimiser, step, samples consumed; written to a
temporary file and renamed), ``log.jsonl`` (one line per logged step: every loss term,
the learning rate, the gradient norm before clipping, steps/s), ``eval.jsonl`` (with
``eval_every``: the test split's metrics, as ``rigdata evaluate`` computes them, every N steps)
and ``loss.png`` (the curve) at the end.

Optimisation as the paper: Adam, lr 3e-5, dropped to 3e-6 at 75 % of the steps
(``lr_drop_at``), batch 1. Gradients are clipped to a total L2 norm of ``grad_clip_norm``
(0 = no clipping; the paper does not say). The learning rate is a function of the step, so a resumed
run follows the same schedule; the data stream skips what was consumed (see
:mod:`rigdata.train.data`), so ``--resume`` continues exactly where a run stopped.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from rigdata.errors import InputError
from rigdata.io import shards as shards_io
from rigdata.io.atomic import claim_output_dir, clean_leftovers, describe_os_error, tmp_path
from rigdata.io.files import JSON_LIMIT, open_regular, read_limited
from rigdata.train.data import stream
from rigdata.train.losses import total_loss
from rigdata.train.model import Du2Net, Variant

__all__ = [
    "TrainConfig",
    "TrainResult",
    "run",
    "load_checkpoint",
    "save_checkpoint",
    "model_from_checkpoint",
    "check_device",
]

log = logging.getLogger(__name__)
#: the largest checkpoint rigdata reads (a Du2Net with its optimiser state is tens of MB)
CHECKPOINT_LIMIT = 2 << 30
GRAD_CLIP_NORM = 10.0  # default max total gradient norm (see the module docstring)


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

    def __post_init__(self) -> None:
        from rigdata.checks import check_range

        check_range(
            "train",
            self,
            positive=("steps", "lr", "batch_size", "log_every", "checkpoint_every"),
            non_negative=("grad_clip_norm", "eval_every", "workers"),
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
            },
        )


@dataclass
class TrainResult:
    run: Path
    step: int
    losses: list[dict]
    seconds: float


def lr_at(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * (cfg.lr_drop_factor if step >= int(cfg.lr_drop_at * cfg.steps) else 1.0)


def save_checkpoint(path: Path, model, opt, step: int, consumed: int, cfg: TrainConfig) -> None:
    """Write the checkpoint to a temporary beside ``path`` and rename it into place: a full disk
    leaves the previous checkpoint whole and gives :class:`InputError`."""
    tmp = tmp_path(path)
    try:
        _save(tmp, model, opt, step, consumed, cfg)
    except Exception as e:
        tmp.unlink(missing_ok=True)
        why = describe_os_error(e) if isinstance(e, OSError) else None
        raise InputError(
            "cannot write the checkpoint ("
            + (why or f"{type(e).__name__}: {str(e)[:160]}; is the disk full?")
            + "); the previous checkpoint is kept",
            path,
        ) from None
    os.replace(tmp, path)


def _save(tmp: Path, model, opt, step: int, consumed: int, cfg: TrainConfig) -> None:
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "consumed": consumed,
            "config": _cfg_json(cfg),
            "variant": str(cfg.variant),
            "format": "rigdata-du2net-1",
        },
        tmp,
    )


def load_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)``: only tensors and plain types
    (dicts, lists, numbers, strings) are accepted, so a crafted pickle cannot run code; it is
    refused as "not a rigdata checkpoint" without being executed."""
    import pickle

    path = Path(path)
    if not path.is_file():
        raise InputError("no checkpoint", path)
    try:
        with open_regular(path) as f:  # a regular file only (no device, no FIFO), bounded
            size = os.fstat(f.fileno()).st_size
            if size > CHECKPOINT_LIMIT:
                raise InputError(
                    f"{size / 2**30:.1f} GiB: larger than any Du2Net checkpoint (limit "
                    f"{CHECKPOINT_LIMIT >> 30} GiB); refused before reading",
                    path,
                )
            ck = torch.load(f, map_location=device, weights_only=True)
    except InputError:
        raise
    except pickle.UnpicklingError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        # torch's message advises weights_only=False; rigdata never does that: keep the line naming the object
        first = next(
            (ln for ln in lines if "GLOBAL" in ln or ln.startswith("WeightsUnpickler")),
            lines[-1] if lines else type(e).__name__,
        )
        raise InputError(
            "not a rigdata checkpoint: it holds objects other than tensors and plain values, which "
            f"rigdata refuses to unpickle ({first[:160]})",
            path,
        ) from None
    except Exception as e:
        raise InputError(
            f"unreadable checkpoint ({type(e).__name__}: {str(e)[:200]})", path
        ) from None
    if not isinstance(ck, dict) or ck.get("format") != "rigdata-du2net-1":
        raise InputError("not a rigdata Du2Net checkpoint", path)
    for k, typ in (
        ("model", dict),
        ("optimizer", dict),
        ("step", int),
        ("consumed", int),
        ("config", dict),
        ("variant", str),
    ):
        if not isinstance(ck.get(k), typ):
            raise InputError(
                f"not a rigdata Du2Net checkpoint: {k!r} is missing or not a {typ.__name__}", path
            )
    known = [str(v) for v in Variant]
    if ck["variant"] not in known:
        raise InputError(
            f"not a rigdata Du2Net checkpoint: variant {ck['variant']!r} is not one of {known}",
            path,
        )
    for name, t in ck["model"].items():
        if not isinstance(t, torch.Tensor):
            raise InputError(
                f"not a rigdata Du2Net checkpoint: weight {name!r} is not a tensor", path
            )
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise InputError(
                f"weight {name!r} holds NaN or infinite values: the model cannot give numbers; "
                "refused (train again, or resume from an earlier checkpoint)",
                path,
            )
    return ck


def model_from_checkpoint(ck: dict, path: str | Path, device: str = "cpu") -> Du2Net:
    """The Du2Net of a checkpoint read by :func:`load_checkpoint`; a weight of another name or
    shape than the variant has is :class:`InputError` naming the checkpoint."""
    model = Du2Net(ck["variant"]).to(device)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        first = next((ln.strip() for ln in str(e).splitlines()[1:] if ln.strip()), str(e))
        raise InputError(
            f"the weights do not fit a {ck['variant']} model ({first[:200]})", path
        ) from None
    return model


def _cfg_json(cfg: TrainConfig) -> dict:
    d = asdict(cfg)
    d["variant"] = str(cfg.variant)
    return d


def check_device(name: str) -> None:
    """``--device``: ``cpu``, ``cuda`` or ``cuda:N`` with that device present; else
    :class:`InputError` naming the option."""
    import re

    if not re.fullmatch(r"cpu|cuda(:\d{1,2})?", str(name)):
        raise InputError(f"--device {name}: must be cpu, cuda or cuda:N")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError(f"--device {name}: no CUDA device here (torch {torch.__version__})")
        n = int(name.partition(":")[2] or 0)
        if n >= torch.cuda.device_count():
            raise InputError(
                f"--device {name}: this machine has {torch.cuda.device_count()} CUDA devices"
            )


def _device(name: str) -> torch.device:
    check_device(name)
    return torch.device(name)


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
    dev = _device(cfg.device)
    shards_io.check_shards(shards, cfg.split)  # checksums before any step
    if not shards_io.shard_paths(shards, cfg.split):
        raise InputError(f"no {cfg.split} shards to train on", shards_io.ShardsLayout(shards).index)
    torch.manual_seed(cfg.seed)
    if cfg.eval_every:  # and a split to evaluate on, before any step
        shards_io.check_shards(shards, cfg.eval_split)
        if not shards_io.shard_paths(shards, cfg.eval_split):
            raise InputError(
                f"--eval-every {cfg.eval_every}: the shards have no {cfg.eval_split} split to "
                "evaluate on (pack with a test fraction, or leave --eval-every out)",
                shards_io.ShardsLayout(shards).index,
            )
    # the run folder: new, empty, or one rigdata's trainer made (a user's config.json or
    # log.jsonl is never overwritten or appended to)
    claim_output_dir(out, "train-run", "the training run folder (--out)")
    model = Du2Net(cfg.variant).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    if resume and not (out / "checkpoint.pt").is_file():
        raise InputError("--resume: no checkpoint here to resume from", out / "checkpoint.pt")
    step, consumed = 0, 0
    ck_path = out / "checkpoint.pt"
    clean_leftovers(ck_path)  # a checkpoint half written by a killed run
    if resume:
        ck = load_checkpoint(ck_path, str(dev))
        if ck["variant"] != str(cfg.variant):
            raise InputError(
                f"the checkpoint is a {ck['variant']} model, not {cfg.variant}", ck_path
            )
        model = model_from_checkpoint(ck, ck_path, str(dev))
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        try:
            opt.load_state_dict(ck["optimizer"])
        except (ValueError, KeyError, RuntimeError, TypeError) as e:
            raise InputError(f"the optimiser state does not fit the model ({e})", ck_path) from None
        step, consumed = ck["step"], ck["consumed"]
        log.info("train: resuming %s at step %d", ck_path, step)
    elif ck_path.exists():
        raise InputError(
            "a run is already here: pass --resume to continue it, or choose another --out", ck_path
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(
            {
                "train": _cfg_json(cfg),
                "shards": str(shards.resolve()),
                "shards_digest": index["source_digest"],
                "pipeline": index["pipeline"],
            },
            indent=1,
        )
    )
    end = cfg.steps if stop_after is None else min(cfg.steps, step + stop_after)
    data = stream(shards, cfg.split, cfg.batch_size, cfg.workers, cfg.seed, cfg.shuffle, consumed)
    losses: list[dict] = []
    t0 = time.perf_counter()
    last_t, last_step = t0, step
    bar = tqdm(total=end - step, desc=f"train {cfg.variant}", unit="step", disable=not progress)
    logf = open(out / "log.jsonl", "a")
    try:
        model.train()
        while step < end:
            batch = next(data)
            lr = lr_at(cfg, step)
            for g in opt.param_groups:
                g["lr"] = lr
            o = model(batch)
            loss, parts = total_loss(
                o, batch["disp"].to(dev), batch["conf"].to(dev), cfg.lambdas, cfg.huber_delta
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            # the total norm before clipping is logged; inf disables clipping but still measures it
            gnorm = torch.nn.utils.clip_grad_norm_(
                model.parameters(), cfg.grad_clip_norm or float("inf")
            )
            opt.step()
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
                _evaluate(model, shards, cfg.eval_split, step, out)
    finally:
        bar.close()
        logf.close()
    _plot(out)
    return TrainResult(out, step, losses, time.perf_counter() - t0)


def _evaluate(model: Du2Net, shards: Path, split: str, step: int, out: Path) -> dict:
    """Evaluate during training (``eval_every``): one line of ``eval.jsonl`` and a log line."""
    from rigdata.train.evaluate import evaluate_model, summary

    per, keys = evaluate_model(model, shards, split, progress=False)
    row = {"step": step, "split": split, "samples": len(keys), "metrics": summary(per)}
    with open(out / "eval.jsonl", "a") as f:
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
    text = read_limited(out / "log.jsonl", JSON_LIMIT, "log.jsonl").decode("utf-8", "replace")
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
            log.warning(
                "train: %s line %d is not a log record; left out of loss.png", out / "log.jsonl", n
            )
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
    cv2.imwrite(str(out / "loss.png"), img)


def with_overrides(cfg: TrainConfig, **kw) -> TrainConfig:
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
