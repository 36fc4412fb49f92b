"""Checkpoints of the reference trainer: written atomically, read without unpickling anything
but tensors and plain values, checked before use; and the torch device a run may use.

A checkpoint (``RUN/checkpoint.pt``) holds the model's and the optimiser's state, the step, the
samples consumed, the training configuration, the variant and ``format`` =
``rigdata-du2net-1``. :func:`load_checkpoint` refuses anything else, with a message naming the
file: a pickle with objects (``torch.load(weights_only=True)``), a file over
:data:`CHECKPOINT_LIMIT`, a device or FIFO, an unknown variant, non-finite weights;
:func:`model_from_checkpoint` refuses weights that do not fit the variant.

Layer: ``train`` (imports :mod:`rigdata.train.model`, ``io``, ``errors``); the trainer and
``rigdata evaluate`` both import it, and not each other's internals.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import torch

from rigdata.errors import InputError
from rigdata.io.atomic import describe_os_error, tmp_path
from rigdata.io.files import open_regular
from rigdata.train.model import Du2Net, Variant

__all__ = [
    "CHECKPOINT_LIMIT",
    "save_checkpoint",
    "load_checkpoint",
    "model_from_checkpoint",
    "check_device",
    "torch_device",
    "config_json",
]

#: the largest checkpoint rigdata reads (a Du2Net with its optimiser state is tens of MB)
CHECKPOINT_LIMIT = 2 << 30


def save_checkpoint(path: Path, model, opt, step: int, consumed: int, cfg) -> None:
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


def _save(tmp: Path, model, opt, step: int, consumed: int, cfg) -> None:
    torch.save(
        {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "consumed": consumed,
            "config": config_json(cfg),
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
    from rigdata.train.model import hypotheses

    cfg = ck.get("config") or {}
    try:  # a checkpoint from before these options: the paper's 16 hypotheses, fixed t
        px = float(cfg.get("max_disparity_px", 128.0))
        model = Du2Net(
            ck["variant"],
            max_disp=hypotheses(px),
            learn_temperature=bool(cfg.get("learn_temperature", False)),
            dc_cost=str(cfg.get("dc_cost", "l1")),  # older checkpoints: the paper's l1
            detach_fit=bool(cfg.get("detach_fit", False)),
        ).to(device)
    except (TypeError, ValueError) as e:
        raise InputError(f"the checkpoint's model settings are unusable ({e})", path) from None
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        first = next((ln.strip() for ln in str(e).splitlines()[1:] if ln.strip()), str(e))
        raise InputError(
            f"the weights do not fit a {ck['variant']} model ({first[:200]})", path
        ) from None
    return model


def config_json(cfg) -> dict:
    d = asdict(cfg)
    d["variant"] = str(cfg.variant)
    if "labels" in d:
        d["labels"] = str(cfg.labels)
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


def torch_device(name: str) -> torch.device:
    check_device(name)
    return torch.device(name)
