"""``rigdata audit``: compare what each finished stage wrote with the simulator's truth.

Rows are added per stage that has a ``stage.json`` in WORK. SfM rows are
measured relative to the centre phone's wide camera (the frame a
reconstruction is free to choose is removed that way): for each view, the
rotation error of ``cam_from_ref`` in degrees, the camera-centre error in
millimetres (in the reference camera's frame, metric) and the focal-length
error in percent. The table is printed and a JSON copy written to
``WORK/audit.json``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import PinholeCamera, Pose, rotation_angle_deg
from rigdata.io.jsonio import read_json, write_json

__all__ = ["AuditReport", "sfm_errors", "run", "format_table"]

log = logging.getLogger(__name__)


@dataclass
class AuditReport:
    work: Path
    sections: dict[str, dict] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"work": str(self.work), "sections": self.sections}


def _calib_views(doc: dict) -> dict[str, tuple[PinholeCamera, Pose]]:
    return {v: (PinholeCamera.from_json(d["intrinsics"]), Pose.from_json(d["cam_from_world"])) for v, d in doc["views"].items()}


def sfm_errors(est: dict, truth: dict, ref_view: str) -> dict:
    """Per-view SfM errors of calibration ``est`` against ``truth`` (both calibration dicts).

    Poses are compared as ``cam_from_ref`` (``ref_view`` = the centre wide camera).
    Returns ``{"views": {view: {rotation_deg, centre_mm, focal_pct}}, "summary": {...}}``.
    """
    E, T = _calib_views(est), _calib_views(truth)
    if ref_view not in E:
        raise InputError(f"the reference view {ref_view} is not in the estimated calibration")
    rows = {}
    for vid in sorted(T):
        if vid not in E:
            rows[vid] = {"registered": False}
            continue
        rel_e = E[vid][1] @ E[ref_view][1].inverse()
        rel_t = T[vid][1] @ T[ref_view][1].inverse()
        rot = rotation_angle_deg(rel_e.R @ rel_t.R.T)
        centre = float(np.linalg.norm(rel_e.center - rel_t.center) * 1000)
        fe, ft = E[vid][0], T[vid][0]
        focal = 100 * (0.5 * (fe.fx + fe.fy) - 0.5 * (ft.fx + ft.fy)) / (0.5 * (ft.fx + ft.fy))
        pp = float(np.hypot(fe.cx - ft.cx, fe.cy - ft.cy))
        rows[vid] = {"registered": True, "rotation_deg": rot, "centre_mm": centre, "focal_pct": focal, "principal_point_px": pp}
    reg = [r for r in rows.values() if r["registered"]]
    others = [r for v, r in rows.items() if r["registered"] and v != ref_view]
    summary = {
        "registered": f"{len(reg)}/{len(rows)}",
        "max_rotation_deg": max((r["rotation_deg"] for r in others), default=0.0),
        "max_centre_mm": max((r["centre_mm"] for r in others), default=0.0),
        "max_abs_focal_pct": max((abs(r["focal_pct"]) for r in reg), default=0.0),
        "max_principal_point_px": max((r["principal_point_px"] for r in reg), default=0.0),
    }
    return {"reference": ref_view, "views": rows, "summary": summary}


def _ref_view(truth: dict, manifest: dict | None) -> str:
    if manifest:
        c = manifest["rig"]["center_phone"]
        return f"{c}_wide"
    return next(v for v in sorted(truth["views"]) if v.endswith("_wide"))


def run(work: str | Path, truth_dir: str | Path) -> AuditReport:
    work, truth_dir = Path(work), Path(truth_dir)
    tcal = truth_dir / "calibration.json"
    if not tcal.is_file():
        raise InputError("no truth calibration here (is this a simulated capture's truth/ folder?)", tcal)
    truth = read_json(tcal)
    man_path = truth_dir.parent / "capture.json"
    manifest = read_json(man_path) if man_path.is_file() else None
    rep = AuditReport(work)
    done = [p.parent.name for p in sorted(work.glob("*/stage.json"))]
    if not done:
        raise InputError("no finished stage to audit (no */stage.json)", work)
    if "sfm" in done:
        est = read_json(work / "sfm" / "calibration.json")
        rep.sections["sfm"] = sfm_errors(est, truth, _ref_view(truth, manifest))
        rep.sections["sfm"]["stats"] = {k: v for k, v in est.get("stats", {}).items() if k in
                                        ("mean_reprojection_error_px", "num_tracks", "registered_views", "metric")}
    if "mvs" in done and "confidence" in done:
        rep.sections["mvs"] = mvs_errors(work, truth_dir)
    write_json(work / "audit.json", rep.to_json())
    return rep


def _truth_at(truth_depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Truth z-depth sampled (nearest) at the pixel centres of a (H, W) grid covering the same image."""
    H, W = shape
    h, w = truth_depth.shape
    ys = np.clip(np.rint((np.arange(H) + 0.5) * h / H - 0.5), 0, h - 1).astype(int)
    xs = np.clip(np.rint((np.arange(W) + 0.5) * w / W - 0.5), 0, w - 1).astype(int)
    return truth_depth[np.ix_(ys, xs)]


def mvs_errors(work: Path, truth_dir: Path, conf_threshold: float = 0.5) -> dict:
    """MVS + confidence against truth depth, per view and averaged.

    coverage: fraction of pixels with confidence >= 0.5; within_plane: of those, the
    fraction with |1/z - 1/z_true| <= one plane spacing; absrel: mean |z - z_true| / z_true
    over confident pixels; informativeness: mean absrel of the more confident half of the
    pixels with depth against that of the less confident half (ratio < 0.5 is the target).
    """
    from rigdata.io.images import read_exr

    rec = read_json(work / "mvs" / "stage.json")
    c = rec["config"]
    spacing = (1 / c["near_m"] - 1 / c["far_m"]) / (c["num_planes"] - 1)
    rows = {}
    for v in rec["stats"]["views"]:
        d = read_exr(work / "mvs" / f"depth_{v}.exr")
        conf = read_exr(work / "confidence" / f"conf_{v}.exr")
        t = _truth_at(read_exr(truth_dir / "depth" / f"{v}.exr"), d.shape)
        valid = (t > 0) & (d > 0)
        rel = np.where(valid, np.abs(d - t) / np.where(t > 0, t, 1), np.nan)
        inv_err = np.where(valid, np.abs(1 / np.where(d > 0, d, 1) - 1 / np.where(t > 0, t, 1)), np.nan)
        m = valid & (conf >= conf_threshold)
        order = np.argsort(-conf[valid], kind="stable")
        rv = rel[valid][order]
        half = len(rv) // 2
        top, rest = float(np.mean(rv[:half])) if half else float("nan"), float(np.mean(rv[half:])) if half else float("nan")
        rows[v] = {
            "coverage": float(m.mean()),
            "within_plane": float(np.mean(inv_err[m] <= spacing)) if m.any() else 0.0,
            "absrel": float(np.mean(rel[m])) if m.any() else float("nan"),
            "absrel_all": float(np.nanmean(rel)),
            "absrel_confident_half": top,
            "absrel_other_half": rest,
            "informativeness_ratio": top / rest if rest else float("nan"),
        }
    keys = ["coverage", "within_plane", "absrel", "absrel_all", "informativeness_ratio"]
    summary = {k: float(np.nanmean([r[k] for r in rows.values()])) for k in keys}
    return {"plane_spacing_inv_m": spacing, "views": rows, "summary": summary}


def format_table(rep: AuditReport) -> str:
    lines = []
    if "sfm" in rep.sections:
        s = rep.sections["sfm"]
        lines.append(f"SfM vs truth (relative to {s['reference']})")
        lines.append(f"{'view':<10} {'rot [deg]':>10} {'centre [mm]':>12} {'focal [%]':>10} {'pp [px]':>8}")
        for v, r in s["views"].items():
            if not r["registered"]:
                lines.append(f"{v:<10} {'not registered':>42}")
                continue
            lines.append(f"{v:<10} {r['rotation_deg']:>10.4f} {r['centre_mm']:>12.3f} {r['focal_pct']:>+10.3f} {r['principal_point_px']:>8.2f}")
        m = s["summary"]
        lines.append(f"{'max':<10} {m['max_rotation_deg']:>10.4f} {m['max_centre_mm']:>12.3f} {m['max_abs_focal_pct']:>10.3f} "
                     f"{m['max_principal_point_px']:>8.2f}   registered {m['registered']}")
        st = s.get("stats", {})
        if st:
            lines.append("   ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in st.items()))
    if "mvs" in rep.sections:
        s = rep.sections["mvs"]
        lines.append("")
        lines.append(f"MVS + confidence vs truth (confident = conf >= 0.5; plane spacing {s['plane_spacing_inv_m']:.4f} 1/m)")
        lines.append(f"{'view':<10} {'coverage':>9} {'in 1 plane':>10} {'absrel':>8} {'absrel all':>10} {'top/rest':>9}")
        for v, r in list(s["views"].items()) + [("mean", s["summary"])]:
            lines.append(f"{v:<10} {r['coverage']:>9.3f} {r['within_plane']:>10.3f} {r['absrel']:>8.4f} "
                         f"{r['absrel_all']:>10.4f} {r['informativeness_ratio']:>9.3f}")
    return "\n".join(lines)
