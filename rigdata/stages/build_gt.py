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

from rigdata.stages import confidence, mvs, sfm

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
    """``configs`` maps stage name to its config (see :func:`rigdata.config.build`)."""
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    s = sfm.run(configs["sfm"], capture_dir, work, calibration=calibration, force=force)
    t["sfm"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = mvs.run(configs["mvs"], capture_dir, work, force=force, progress=progress)
    t["mvs"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    c = confidence.run(configs["confidence"], work, force=force, progress=progress)
    t["confidence"] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    for name, r in (("sfm", s), ("mvs", m), ("confidence", c)):
        log.info("%s: %s in %.1f s", name, "reused" if r.reused else "done", t[name])
    return BuildResult(s, m, c, t)
