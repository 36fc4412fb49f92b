"""The one place where the paths of a work folder, and of a simulated capture's truth, are spelled.

A work folder (``rigdata build-gt CAPTURE -o WORK``) holds one folder per stage, each named
after its stage, its pipeline table and its command (``rigdata rectify`` writes ``WORK/rectify/``
from ``[rectify]``)::

    WORK/sfm/          calibration.json, model/ (COLMAP), preview.png, stage.json
    WORK/mvs/          depth_<view>.exr, cost_<view>.exr, cameras.json, preview.png, stage.json
                       (distinct_<view>.exr, texture_<view>.exr with mvs.distinctiveness)
    WORK/confidence/   conf_<view>.exr, preview.png, stage.json
    WORK/rectify/      left.png right.png disp_*.exr conf_*.exr warp_*.exr warp_right_dp.exr
                       dp_a.png dp_b.png rectification.json preview.png stage.json
    WORK/occlusion/    occ_left.exr occ_right.exr preview.png stage.json
    WORK/logs/         sfm-colmap.log, sfm-attempts.json (kept only while SfM fails)
    WORK/audit.json    what ``rigdata audit`` measured (simulated captures)

``rigdata run -o OUT`` (:class:`RunLayout`): ``OUT/work/<capture>/`` (work folders),
``OUT/shards/``, ``OUT/report.json``, ``OUT/report.html``, ``OUT/run.json``, ``OUT/.lock``.
``rigdata train-reference --out RUN`` (:class:`TrainLayout`): ``RUN/config.json``,
``checkpoint.pt``, ``log.jsonl``, ``eval.jsonl``, ``loss.png``.

Every stage, the audit, the report, pack and the benchmarks take their paths from
:class:`WorkLayout`; stage records name files by :meth:`WorkLayout.rel` (``"sfm/calibration.json"``).
A stage writes into a temporary folder first (:class:`rigdata.stages.common.StageWriter`), and
maps a final path into it with ``StageWriter.out(path)``, so it too spells no file name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "WorkLayout",
    "TruthLayout",
    "RunLayout",
    "ShardsLayout",
    "TrainLayout",
    "STAGES",
    "RECTIFIED_FILES",
]

#: the stages that write a folder of a work folder, in pipeline order
STAGES: tuple[str, ...] = ("sfm", "mvs", "confidence", "rectify", "occlusion")

#: what ``WORK/rectify/`` holds: name -> file (``work.rectified("disp_right")``)
RECTIFIED_FILES: dict[str, str] = {
    "left": "left.png",
    "right": "right.png",
    "disp_left": "disp_left.exr",
    "disp_right": "disp_right.exr",
    "conf_left": "conf_left.exr",
    "conf_right": "conf_right.exr",
    # the confidence before confidence.edge_band_px (written only with a band): what the
    # occlusion stage uses, because every occluded pixel lies next to a depth edge
    "conf_preband_left": "conf_preband_left.exr",
    "conf_preband_right": "conf_preband_right.exr",
    "warp_left": "warp_left.exr",
    "warp_right": "warp_right.exr",
    "warp_right_dp": "warp_right_dp.exr",
    "dp_a": "dp_a.png",
    "dp_b": "dp_b.png",
    "doc": "rectification.json",
}

RECORD = "stage.json"
PREVIEW = "preview.png"


@dataclass(frozen=True)
class WorkLayout:
    """The paths of one work folder ``root``. All properties are paths; nothing is created."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # --- generic ----------------------------------------------------------------------------
    def stage(self, stage: str) -> Path:
        """``WORK/<stage>/``: the folder of a stage (one of :data:`STAGES`)."""
        if stage not in STAGES:
            raise KeyError(f"unknown stage {stage!r} (known: {', '.join(STAGES)})")
        return self.root / stage

    def record(self, stage: str) -> Path:
        """``WORK/<stage>/stage.json``: the stage's record, written last."""
        return self.stage(stage) / RECORD

    def preview(self, stage: str) -> Path:
        """``WORK/<stage>/preview.png``."""
        return self.stage(stage) / PREVIEW

    def rel(self, path: Path) -> str:
        """``path`` relative to the work folder, POSIX style: the key stage records use."""
        return Path(path).relative_to(self.root).as_posix()

    def keyed(self, *paths: Path) -> dict[str, Path]:
        """``{rel(p): p}``: the input table of a stage record."""
        return {self.rel(p): Path(p) for p in paths}

    @property
    def audit(self) -> Path:
        """``WORK/audit.json``: what ``rigdata audit`` measured."""
        return self.root / "audit.json"

    # --- sfm ----------------------------------------------------------------------------------
    @property
    def calibration(self) -> Path:
        """``WORK/sfm/calibration.json`` (schema ``calibration``)."""
        return self.stage("sfm") / "calibration.json"

    @property
    def sfm_model(self) -> Path:
        """``WORK/sfm/model/``: the COLMAP model (``pycolmap.Reconstruction``)."""
        return self.stage("sfm") / "model"

    @property
    def logs(self) -> Path:
        """``WORK/logs/``: evidence kept outside the atomic stage folders."""
        return self.root / "logs"

    @property
    def sfm_log(self) -> Path:
        """COLMAP's and rigdata's log of a failing SfM."""
        return self.logs / "sfm-colmap.log"

    @property
    def sfm_attempts(self) -> Path:
        """Each attempt of a failing SfM: seed, initial pair, result, seconds."""
        return self.logs / "sfm-attempts.json"

    # --- mvs, confidence -------------------------------------------------------------------
    @property
    def mvs_cameras(self) -> Path:
        """``WORK/mvs/cameras.json``: the MVS-size camera of every view."""
        return self.stage("mvs") / "cameras.json"

    def depth(self, view: str) -> Path:
        """``WORK/mvs/depth_<view>.exr``: z-depth in metres, 0 = unknown."""
        return self.stage("mvs") / f"depth_{view}.exr"

    def cost(self, view: str) -> Path:
        """``WORK/mvs/cost_<view>.exr``: the winning plane's cost."""
        return self.stage("mvs") / f"cost_{view}.exr"

    def distinct(self, view: str) -> Path:
        """``WORK/mvs/distinct_<view>.exr``: the cost curve's distinctiveness ``1 - m1 / m2``
        (its two smallest local minima), 0..1; written with ``mvs.distinctiveness``."""
        return self.stage("mvs") / f"distinct_{view}.exr"

    def texture(self, view: str) -> Path:
        """``WORK/mvs/texture_<view>.exr``: the reference image's grey-level standard deviation
        over the ZNCC window (local texture, grey levels); written with ``mvs.distinctiveness``."""
        return self.stage("mvs") / f"texture_{view}.exr"

    def conf(self, view: str) -> Path:
        """``WORK/confidence/conf_<view>.exr``: multi-view consistency confidence, 0..1."""
        return self.stage("confidence") / f"conf_{view}.exr"

    def conf_preband(self, view: str) -> Path:
        """``WORK/confidence/conf_preband_<view>.exr``: the confidence before the band around
        depth edges (``confidence.edge_band_px``) set it to 0; written only with a band."""
        return self.stage("confidence") / f"conf_preband_{view}.exr"

    # --- rectify, occlusion ------------------------------------------------------------------
    def rectified(self, name: str) -> Path:
        """A file of the rectified centre pair, by name (:data:`RECTIFIED_FILES`)."""
        try:
            return self.stage("rectify") / RECTIFIED_FILES[name]
        except KeyError:
            raise KeyError(
                f"no rectified file {name!r} (known: {', '.join(RECTIFIED_FILES)})"
            ) from None

    def occlusion(self, side: str) -> Path:
        """``WORK/occlusion/occ_<side>.exr`` for side ``left`` or ``right``."""
        if side not in ("left", "right"):
            raise KeyError(f"occlusion side must be left or right, not {side!r}")
        return self.stage("occlusion") / f"occ_{side}.exr"


@dataclass(frozen=True)
class TruthLayout:
    """The paths of a simulated capture's ``truth/`` folder (no pipeline stage reads it)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @classmethod
    def of_capture(cls, capture: Path) -> TruthLayout:
        return cls(Path(capture) / "truth")

    @property
    def calibration(self) -> Path:
        """The exact calibration (schema ``calibration``)."""
        return self.root / "calibration.json"

    @property
    def optics(self) -> Path:
        """The simulated optics (dual-pixel defocus model)."""
        return self.root / "optics.json"

    @property
    def scene(self) -> Path:
        """The scene's objects and depth range."""
        return self.root / "scene.json"

    @property
    def preview(self) -> Path:
        return self.root / "preview.png"

    def mask(self, kind: str, view: str) -> Path:
        """The pixels of ``view`` that a realism effect ``kind`` touched (``moving``),
        PNG uint8 0/255 at the view's size (``simulate --realism``)."""
        return self.root / "masks" / f"{kind}_{view}.png"

    def masks(self, view: str) -> dict[str, Path]:
        """kind -> the masks of ``view`` that exist."""
        d = self.root / "masks"
        if not d.is_dir():
            return {}
        return {
            p.name[: -len(f"_{view}.png")]: p
            for p in sorted(d.glob(f"*_{view}.png"))
            if p.is_file() and not p.is_symlink()
        }

    def depth(self, view: str) -> Path:
        """The exact z-depth of ``view`` at image resolution, metres."""
        return self.root / "depth" / f"{view}.exr"


@dataclass(frozen=True)
class RunLayout:
    """The paths of a ``rigdata run -o OUT`` folder."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def work(self, capture: str) -> WorkLayout:
        """The work folder of capture (folder name) ``capture``."""
        return WorkLayout(self.root / "work" / capture)

    @property
    def shards(self) -> Path:
        return self.root / "shards"

    @property
    def report_json(self) -> Path:
        return self.root / "report.json"

    @property
    def report_html(self) -> Path:
        return self.root / "report.html"

    @property
    def summary(self) -> Path:
        """``OUT/run.json``: the last run's summary."""
        return self.root / "run.json"

    @property
    def lock(self) -> Path:
        return self.root / ".lock"


@dataclass(frozen=True)
class ShardsLayout:
    """The paths of a shard folder (``rigdata pack -o SHARDS``)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def index(self) -> Path:
        """``SHARDS/index.json`` (schema ``shard-index``), written last."""
        return self.root / "index.json"

    @property
    def pipeline(self) -> Path:
        """``SHARDS/pipeline.toml``: the index's pipeline block as a pipeline file."""
        return self.root / "pipeline.toml"

    def shard(self, name: str) -> Path:
        return self.root / name


@dataclass(frozen=True)
class TrainLayout:
    """The paths of a trainer's run folder (``rigdata train-reference SHARDS --out RUN``)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        """``RUN/config.json``: the resolved training configuration and the shards' digest."""
        return self.root / "config.json"

    @property
    def checkpoint(self) -> Path:
        """``RUN/checkpoint.pt``: the latest checkpoint (written atomically)."""
        return self.root / "checkpoint.pt"

    @property
    def best(self) -> Path:
        """``RUN/best.pt``: the checkpoint of the best evaluation so far (``eval_every``)."""
        return self.root / "best.pt"

    @property
    def log(self) -> Path:
        """``RUN/log.jsonl``: one line per logged step."""
        return self.root / "log.jsonl"

    @property
    def eval_log(self) -> Path:
        """``RUN/eval.jsonl``: the test split's metrics every ``eval_every`` steps."""
        return self.root / "eval.jsonl"

    @property
    def loss_plot(self) -> Path:
        """``RUN/loss.png``: the loss curves."""
        return self.root / "loss.png"
