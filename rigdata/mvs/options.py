"""The choices of the MVS settings, and the settings a sweep reads.

:class:`SweepSettings` is what :func:`rigdata.mvs.sweep.sweep_view` needs of a configuration;
the stage's frozen ``MvsConfig`` (``[mvs]``) satisfies it, so the algorithm does not import
its stage. ``backend`` is the shared :class:`rigdata.checks.Backend`.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Protocol

from rigdata.checks import Backend

__all__ = ["MatchCost", "CostFilter", "SweepSettings"]


class MatchCost(StrEnum):
    SAD = "sad"  # absolute difference of intensities (the paper)
    ZNCC = "zncc"  # 128 (1 - ZNCC) over a small window: gain and offset invariant


class CostFilter(StrEnum):
    FAST = "fast"
    EXACT = "exact"
    NONE = "none"


class SweepSettings(Protocol):
    """The settings of one sweep (see ``rigdata.stages.mvs.MvsConfig`` for their meaning);
    sizes in pixels, depths in metres, costs in grey levels."""

    num_planes: int
    near_m: float
    far_m: float
    filter: CostFilter
    sigma_spatial: float
    sigma_range: float
    grid_oversample: int
    subplane: bool
    invalid_cost: float
    min_views: int
    best_views_fraction: float
    cost: MatchCost
    zncc_window: int
    zncc_eps: float
    shiftable_window: bool
    distinctiveness: bool
    sgm_paths: int
    sgm_p1: float
    sgm_p2: float
    sgm_grad: float
    backend: Backend
    device: str
    torch_memory_gb: float
    view_threads: int
