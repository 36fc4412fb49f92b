"""The checks every configuration uses: a leaf module (it imports only :mod:`rigdata.errors`).

Each stage's frozen config dataclass calls :func:`check_range` (and :func:`check_device`)
from its ``__post_init__``, so that no config object can hold nonsense; a violation is a
:class:`ConfigError` that names its stage and key (``e.stage``, ``e.key``). The bounds
:func:`check_range` enforces are recorded in :data:`BOUNDS`, from which
:func:`rigdata.config.pipeline_schema` writes them into ``schemas/pipeline.schema.json``.
:class:`Backend` is the one enum of every ``<stage>.backend`` setting.

Layer: the lowest, beside ``errors``; everything may import it.
"""

from __future__ import annotations

import dataclasses
import math
from enum import StrEnum
from typing import Any

from rigdata.errors import InputError

__all__ = [
    "ConfigError",
    "Backend",
    "BOUNDS",
    "config_error",
    "check_range",
    "check_device",
    "check_torch_device",
]


class ConfigError(InputError):
    """A configuration value out of range: ``stage`` and ``key`` name it."""

    def __init__(self, message: str, stage: str, key: str):
        self.stage, self.key = stage, key
        super().__init__(message)


class Backend(StrEnum):
    """How a stage's kernels run: the optimised CPU kernels, the unoptimised reference path (kept
    to measure against, ``rigdata bench gt --time``), or torch on ``<stage>.device``."""

    NUMBA = "numba"
    REFERENCE = "reference"
    TORCH = "torch"


def config_error(stage: str, key: str, value: Any, why: str) -> ConfigError:
    """The error for a configuration value out of range: names the key."""
    return ConfigError(f"{stage}.{key} = {value!r}: {why}", stage, key)


def check_device(stage: str, device: str, backend: str) -> None:
    """``<stage>.device``: "cpu", "cuda" or "cuda:N", and other than "cpu" only with
    ``<stage>.backend = "torch"``. Raises :class:`InputError` naming the key."""
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise config_error(stage, "device", device, 'must be "cpu", "cuda" or "cuda:N"')
    if device != "cpu" and backend != "torch":
        raise config_error(
            stage, "device", device, f'runs the torch backend: set {stage}.backend = "torch"'
        )


#: stage -> key -> JSON Schema bounds, as :func:`check_range` enforces them
BOUNDS: dict[str, dict[str, dict[str, float]]] = {}


def check_range(
    stage: str,
    cfg: Any,
    positive: tuple[str, ...] = (),
    non_negative: tuple[str, ...] = (),
    at_least: dict[str, float] | None = None,
    at_most: dict[str, float] | None = None,
) -> None:
    """Range checks of a stage config, called from its ``__post_init__`` so that no config
    object can hold nonsense: every float finite, and the named fields positive, >= 0, or
    within bounds. Raises :class:`InputError` naming ``stage.key``. The bounds are also
    recorded (:data:`BOUNDS`), so that the pipeline schema states them."""
    b = BOUNDS.setdefault(stage, {})
    for k in positive:
        b.setdefault(k, {})["exclusiveMinimum"] = 0
    for k in non_negative:
        b.setdefault(k, {})["minimum"] = 0
    for k, lo in (at_least or {}).items():
        b.setdefault(k, {})["minimum"] = lo
    for k, hi in (at_most or {}).items():
        b.setdefault(k, {})["maximum"] = hi
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise config_error(stage, f.name, v, "must be a finite number")
    for k in positive:
        if not getattr(cfg, k) > 0:
            raise config_error(stage, k, getattr(cfg, k), "must be positive")
    for k in non_negative:
        if not getattr(cfg, k) >= 0:
            raise config_error(stage, k, getattr(cfg, k), "must be >= 0")
    for k, lo in (at_least or {}).items():
        if not getattr(cfg, k) >= lo:
            raise config_error(stage, k, getattr(cfg, k), f"must be >= {lo:g}")
    for k, hi in (at_most or {}).items():
        if not getattr(cfg, k) <= hi:
            raise config_error(stage, k, getattr(cfg, k), f"must be <= {hi:g}")


def check_torch_device(device: str, key: str = "mvs.device") -> None:
    """Refuse, before any work, a torch backend that cannot run: torch missing (the ``train``
    extra) or a CUDA device that this machine does not have (``key``: the setting named)."""
    try:
        import torch
    except ImportError:
        raise InputError(
            f'{key.split(".")[0]}.backend = "torch" needs torch: pip install torch==2.13.0 '
            "(the train extra)"
        ) from None
    if device.startswith("cuda"):
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        want = int(device.split(":")[1]) if ":" in device else 0
        if want >= n:
            raise InputError(
                f"{key} = {device!r}: this machine has {n} CUDA device(s); "
                f'use {key} = "cpu" or the numba backend'
            )
