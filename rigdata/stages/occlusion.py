"""Occlusion stage: C_occ for both rectified views (paper supplement B.2).

The equations, restated for rigdata's positive disparities, are in
:mod:`rigdata.geometry.occlusion`. Outputs in ``WORK/occlusion/``:
``occ_left.exr``, ``occ_right.exr`` (0..1), ``preview.png``, ``stage.json``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigdata.checks import check_range
from rigdata.errors import InputError
from rigdata.geometry.occlusion import occlusion_confidence
from rigdata.io.images import read_exr, read_png, write_exr, write_png
from rigdata.io.layout import WorkLayout
from rigdata.stages.common import Stage, StageResult, StageWriter, reuse

__all__ = ["OcclusionConfig", "OcclusionResult", "run"]

log = logging.getLogger(__name__)
STAGE = "occlusion"
#: the version of this stage's algorithm: bump it on any change of what it computes
#: (2: the pre-band confidence, occluder_margin_px; 3: occluder_rows_px, near_margin_px)
ALGORITHM = "3"


@dataclass(frozen=True, kw_only=True)
class OcclusionConfig:
    """``[occlusion]``: ``delta_px`` is the paper's Delta, the left/right consistency tolerance (px);
    ``occluder_margin_px`` how many pixels beyond ``x'`` the occluder must also be consistent
    and in front, ``occluder_rows_px`` how many rows above and below it must be too, and
    ``near_margin_px`` how many pixels inside its strip (away from the occluding edge) a pixel
    must lie (:mod:`rigdata.geometry.occlusion`; all 0 = the paper's test)."""

    delta_px: float = 1.0
    # rigdata's defaults (issue 27's tuning captures, docs/measurements.md); the paper's test
    # (du2net.toml) has all three at 0
    occluder_margin_px: int = 3
    occluder_rows_px: int = 1
    near_margin_px: int = 2

    def __post_init__(self) -> None:
        check_range(
            "occlusion",
            self,
            positive=("delta_px",),
            non_negative=("occluder_margin_px", "occluder_rows_px", "near_margin_px"),
            at_most={
                "occluder_margin_px": 64,
                "occluder_rows_px": 64,
                "near_margin_px": 64,
                "delta_px": 64,
            },
        )


@dataclass(frozen=True, kw_only=True)
class OcclusionResult(StageResult):
    occ: dict[str, Path]


def run(
    config: OcclusionConfig,
    work: str | Path,
    *,
    capture: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> OcclusionResult:
    """C_occ of both rectified views into ``WORK/occlusion`` (from ``WORK/rectify``; ``capture``
    is not read)."""
    work = Path(work)
    lay = WorkLayout(work)
    if not lay.record("rectify").is_file():
        raise InputError("no rectified pair: run `rigdata rectify` first", lay.record("rectify"))
    # the confidence before the band around depth edges where the pipeline has one: every
    # occluded pixel lies next to a depth edge, so the band would leave no occlusion at all
    # (C_occ is its own confidence, measured against true occlusion by the audit)
    pre = all(lay.rectified(f"conf_preband_{s}").is_file() for s in ("left", "right"))
    cn = "conf_preband" if pre else "conf"
    names = ["disp_left", "disp_right", f"{cn}_left", f"{cn}_right"]
    inputs = lay.keyed(*(lay.rectified(n) for n in names))
    paths = {s: lay.occlusion(s) for s in ("left", "right")}
    if rec := reuse(SPEC, work, config, inputs, force):
        return OcclusionResult(work=work, occ=paths, stats=rec["stats"], reused=True)
    d_l, d_r, c_l, c_r = (read_exr(lay.rectified(n)) for n in names)
    margins = (config.occluder_margin_px, config.occluder_rows_px, config.near_margin_px)
    with StageWriter(SPEC, work, config, inputs) as w:
        occ = {
            "right": occlusion_confidence(d_r, d_l, c_r, c_l, "right", config.delta_px, *margins),
            "left": occlusion_confidence(d_l, d_r, c_l, c_r, "left", config.delta_px, *margins),
        }
        for s, m in occ.items():
            write_exr(w.out(paths[s]), m)
        write_png(w.out(lay.preview(STAGE)), _preview(occ, lay))
        stats = {f"occluded_fraction_{s}": float((m > 0).mean()) for s, m in occ.items()}
        stats |= {
            f"confident_occluded_fraction_{s}": float((m >= 0.25).mean()) for s, m in occ.items()
        }
        rec = w.commit(stats)
    log.info(
        "occlusion: %.2f%% of the right view, %.2f%% of the left view occluded in the other (C_occ > 0)",
        100 * stats["occluded_fraction_right"],
        100 * stats["occluded_fraction_left"],
    )
    return OcclusionResult(work=work, occ=paths, stats=rec["stats"])


def _preview(occ: dict, lay: WorkLayout) -> np.ndarray:
    from rigdata.viz.previews import label, tile_grid, titled, to_rgb8

    tiles = []
    for s in ("left", "right"):
        img = to_rgb8(read_png(lay.rectified(s))).astype(np.float32) * 0.6
        m = occ[s]
        img[..., 0] = np.where(m > 0, 255 * (0.4 + 0.6 * m), img[..., 0])
        img[..., 1] = np.where(m > 0, img[..., 1] * 0.3, img[..., 1])
        tiles.append(
            label(
                img.astype(np.uint8),
                f"{s}: occluded in the other view (red, brighter = higher C_occ)",
            )
        )
    return titled(
        tile_grid(tiles, cols=2, width=min(640, tiles[0].shape[1])),
        "occlusion confidence C_occ (supplement B.2)",
    )


SPEC = Stage(STAGE, OcclusionConfig, run, ALGORITHM)
