"""The pipeline's stages, one module each, and their registry.

A stage is a module ``rigdata.stages.<name>`` that declares, next to its code, ``SPEC``: a
:class:`~rigdata.stages.common.Stage` with its name, its frozen config class, its ``run`` and
the version of its algorithm. Every ``run`` has one signature::

    run(config, work, *, capture=None, force=False, progress=True) -> StageResult

(``sfm.run`` also takes ``calibration=``), writes ``WORK/<name>/`` through
:class:`~rigdata.stages.common.StageWriter` and reuses a current result through
:func:`~rigdata.stages.common.reuse`. :data:`STAGES` lists them in pipeline order: the
configuration (:func:`rigdata.config.stage_configs`), the runner and ``build-gt`` derive
from it; the order is the one of the work folder's layout (:data:`rigdata.io.layout.STAGES`),
checked here. :mod:`rigdata.stages.pack` packs finished work folders (a step with a config,
not a per-capture stage); :mod:`rigdata.stages.build_gt` runs the first three stages.

Layer: ``stages`` imports ``io``, the algorithm packages (``mvs``, ``sim``' geometry, the SfM
backend), ``geometry``, ``checks``, ``errors``; never ``config``, ``runner``, ``bench`` or ``cli``.
"""

from rigdata.io.layout import STAGES as _FOLDERS
from rigdata.stages import confidence, mvs, occlusion, rectify, sfm
from rigdata.stages.common import Stage, StageResult

__all__ = ["STAGES", "Stage", "StageResult", "stage", "algorithms", "GROUND_TRUTH"]

#: the stages in pipeline order
STAGES: tuple[Stage, ...] = (sfm.SPEC, mvs.SPEC, confidence.SPEC, rectify.SPEC, occlusion.SPEC)
#: the stages ``rigdata build-gt`` runs: poses, depth and confidence of every view
GROUND_TRUTH: tuple[str, ...] = ("sfm", "mvs", "confidence")

if tuple(s.name for s in STAGES) != _FOLDERS:  # pragma: no cover - a programming error
    raise RuntimeError(f"stage registry {[s.name for s in STAGES]} != work layout {_FOLDERS}")


def stage(name: str) -> Stage:
    """The registered stage ``name``; KeyError naming the known ones otherwise."""
    for s in STAGES:
        if s.name == name:
            return s
    raise KeyError(f"unknown stage {name!r} (known: {', '.join(s.name for s in STAGES)})")


def algorithms() -> dict[str, str]:
    """Stage name -> the version of its algorithm in this rigdata."""
    return {s.name: s.algorithm for s in STAGES}
