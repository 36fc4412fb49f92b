"""``rigdata audit``: compare what each finished stage wrote with the simulator's truth.

One module per what it audits: :mod:`rigdata.audit.sfm` (poses, intrinsics, lenses),
:mod:`rigdata.audit.mvs` (every view's depth and confidence), :mod:`rigdata.audit.rectified`
(the centre pair's disparity, warps, dual pixels and occlusion). Layer: above ``stages`` (it
reads work folders and checks their provenance); below ``bench`` and ``cli``.

Rows are added per stage that has a ``stage.json`` in WORK. SfM rows are
measured relative to the centre phone's wide camera (the frame a
reconstruction is free to choose is removed that way): for each view, the
rotation error of ``cam_from_ref`` in degrees, the camera-centre error in
millimetres (in the reference camera's frame, metric) and the focal-length
error in percent. The table is printed and a JSON copy written to
``WORK/audit.json``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigdata import __version__
from rigdata.audit.mvs import mvs_errors
from rigdata.audit.rectified import format_rectified, rectified_errors, sparsification
from rigdata.audit.sfm import _ref_view, sfm_errors
from rigdata.errors import InputError
from rigdata.io.capture import MANIFEST
from rigdata.io.jsonio import read_json, write_json
from rigdata.io.layout import STAGES, TruthLayout, WorkLayout
from rigdata.io.ownership import check_replaceable_json
from rigdata.stages.common import provenance_problems

__all__ = [
    "AuditReport",
    "run",
    "format_table",
    "sfm_errors",
    "mvs_errors",
    "rectified_errors",
    "sparsification",
]


@dataclass
class AuditReport:
    work: Path
    sections: dict[str, dict] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "created_by": f"rigdata {__version__} audit",
            "work": str(self.work),
            "sections": self.sections,
        }


def run(work: str | Path, truth_dir: str | Path) -> AuditReport:
    work, truth_dir = Path(work), Path(truth_dir)
    lay = WorkLayout(work)
    tcal = TruthLayout(truth_dir).calibration
    if not tcal.is_file():
        raise InputError(
            "no truth calibration here (is this a simulated capture's truth/ folder?)", tcal
        )
    truth = read_json(tcal)
    man_path = truth_dir.parent / MANIFEST
    manifest = read_json(man_path) if man_path.is_file() else None
    rep = AuditReport(work)
    done = [s for s in STAGES if lay.record(s).is_file()]
    if not done:
        raise InputError("no finished stage to audit (no */stage.json)", work)
    _check_same_capture(work, done, truth, tcal)
    check_replaceable_json(lay.audit, "WORK/audit.json")  # before any work
    if "sfm" in done:
        est = read_json(lay.calibration)
        rep.sections["sfm"] = sfm_errors(est, truth, _ref_view(truth, manifest))
        rep.sections["sfm"]["stats"] = {
            k: v
            for k, v in est.get("stats", {}).items()
            if k in ("mean_reprojection_error_px", "num_tracks", "registered_views", "metric")
        }
    if "mvs" in done and "confidence" in done:
        rep.sections["mvs"] = mvs_errors(work, truth_dir)
    if "rectify" in done:
        rep.sections["rectified"] = rectified_errors(work, truth_dir)
    write_json(lay.audit, _no_nan(rep.to_json()))
    return rep


def _check_same_capture(work: Path, done: list[str], truth: dict, tcal: Path) -> None:
    """The truth must be the work folder's capture's, and the stages one chain
    (:func:`~rigdata.stages.common.provenance_problems`): else no figure is printed."""
    recs = {st: read_json(WorkLayout(work).record(st)) for st in done}
    probs = provenance_problems(work, recs)
    if probs:
        raise InputError(f"cannot audit: {probs[0]}", work)
    tid = truth.get("capture_id") if isinstance(truth, dict) else None
    ids = {r.get("capture_id") for r in recs.values() if r.get("capture_id")}
    if tid is None:
        raise InputError(
            "the truth calibration names no capture_id: cannot check it is this capture's", tcal
        )
    if ids and ids != {tid}:
        raise InputError(
            f"the truth is of capture {tid!r}, the work folder of {', '.join(sorted(map(repr, ids)))}: "
            "give the truth/ folder of the capture this work folder was built from",
            tcal,
        )


def _no_nan(x):
    """JSON has no NaN: a figure that is undefined (no pixel to measure it on) is written null."""
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_no_nan(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def format_table(rep: AuditReport) -> str:
    lines = []
    if "sfm" in rep.sections:
        s = rep.sections["sfm"]
        lines.append(f"SfM vs truth (relative to {s['reference']})")
        lens = any("distortion" in r for r in s["views"].values())
        lines.append(
            f"{'view':<10} {'rot [deg]':>10} {'centre [mm]':>12} {'focal [%]':>10} {'pp [px]':>8}"
            + (f" {'k1 est/true':>17} {'k2 est/true':>17} {'ok':>3}" if lens else "")
        )
        for v, r in s["views"].items():
            if not r["registered"]:
                lines.append(f"{v:<10} {'not registered':>42}")
                continue
            row = (
                f"{v:<10} {r['rotation_deg']:>10.4f} {r['centre_mm']:>12.3f} {r['focal_pct']:>+10.3f} "
                f"{r['principal_point_px']:>8.2f}"
            )
            if "distortion" in r:
                d = r["distortion"]
                row += (
                    "".join(
                        f" {d['estimate'][k]:>+8.4f}/{d['truth'][k]:<+8.4f}" for k in ("k1", "k2")
                    )
                    + f" {'yes' if d['within_target'] else 'NO':>3}"
                )
            lines.append(row)
        m = s["summary"]
        lines.append(
            f"{'max':<10} {m['max_rotation_deg']:>10.4f} {m['max_centre_mm']:>12.3f} {m['max_abs_focal_pct']:>10.3f} "
            f"{m['max_principal_point_px']:>8.2f}   registered {m['registered']}"
            + (
                f"; distortion max error {m['max_distortion_error']:.4f}"
                if "max_distortion_error" in m
                else ""
            )
        )
        st = s.get("stats", {})
        if st:
            lines.append(
                "   ".join(
                    f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in st.items()
                )
            )
    if "mvs" in rep.sections:
        s = rep.sections["mvs"]
        lines.append("")
        lines.append(
            f"MVS + confidence vs truth (confident = conf >= 0.5; plane spacing {s['plane_spacing_inv_m']:.4f} 1/m)"
        )
        lines.append(
            f"{'view':<10} {'coverage':>9} {'in 1 plane':>10} {'absrel':>8} {'absrel all':>10} {'top/rest':>9}"
        )
        for v, r in list(s["views"].items()) + [("mean", s["summary"])]:
            lines.append(
                f"{v:<10} {r['coverage']:>9.3f} {r['within_plane']:>10.3f} {r['absrel']:>8.4f} "
                f"{r['absrel_all']:>10.4f} {r['informativeness_ratio']:>9.3f}"
            )
    if "rectified" in rep.sections:
        lines += format_rectified(rep.sections["rectified"])
    return "\n".join(lines)
