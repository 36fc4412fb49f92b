"""``rigdata build-gt``: sfm -> mvs -> confidence for every view of one capture.

Each stage is skipped when its ``stage.json`` matches the resolved config and the
hashes of its inputs; a stage whose config changed is redone, and so is every
stage after it (their inputs, the earlier stage's outputs, change with it).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from rigdata.stages import GROUND_TRUTH, STAGES, confidence, mvs, sfm

__all__ = ["BuildResult", "run"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuildResult:
    sfm: sfm.SfmResult
    mvs: mvs.MvsResult
    confidence: confidence.ConfidenceResult
    seconds: dict


def run(
    configs: dict,
    capture_dir: str | Path,
    work: str | Path,
    calibration: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> BuildResult:
    """The :data:`~rigdata.stages.GROUND_TRUTH` stages of one capture, in order; ``configs``
    maps stage name to its config (see :func:`rigdata.config.build`)."""
    t: dict[str, float] = {}
    res = {}
    for st in STAGES:
        if st.name not in GROUND_TRUTH:
            continue
        t0 = time.perf_counter()
        extra = {"calibration": calibration} if st.name == "sfm" else {}
        res[st.name] = st.run(
            configs[st.name], work, capture=capture_dir, force=force, progress=progress, **extra
        )
        t[st.name] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    for name, r in res.items():
        log.info("%s: %s in %.1f s", name, "reused" if r.reused else "done", t[name])
    return BuildResult(res["sfm"], res["mvs"], res["confidence"], t)
