"""SfM against the truth: per-view rotation, centre and focal errors relative to the centre
phone's wide camera, and the lens distortion's coefficients."""

from __future__ import annotations

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import (
    Camera,
    Pose,
    camera_from_json,
    rotation_angle_deg,
)


def calibration_views(doc: dict) -> dict[str, tuple[Camera, Pose]]:
    return {
        v: (camera_from_json(d["intrinsics"]), Pose.from_json(d["cam_from_world"]))
        for v, d in doc["views"].items()
    }


def sfm_errors(est: dict, truth: dict, ref_view: str) -> dict:
    """Per-view SfM errors of calibration ``est`` against ``truth`` (both calibration dicts).

    Poses are compared as ``cam_from_ref`` (``ref_view`` = the centre wide camera).
    Returns ``{"views": {view: {rotation_deg, centre_mm, focal_pct}}, "summary": {...}}``.
    """
    E, T = calibration_views(est), calibration_views(truth)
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
        fe, ft = E[vid][0].pinhole, T[vid][0].pinhole
        focal = 100 * (0.5 * (fe.fx + fe.fy) - 0.5 * (ft.fx + ft.fy)) / (0.5 * (ft.fx + ft.fy))
        pp = float(np.hypot(fe.cx - ft.cx, fe.cy - ft.cy))
        rows[vid] = {
            "registered": True,
            "rotation_deg": rot,
            "centre_mm": centre,
            "focal_pct": focal,
            "principal_point_px": pp,
        } | _distortion_errors(E[vid][0], T[vid][0])
    reg = [r for r in rows.values() if r["registered"]]
    others = [r for v, r in rows.items() if r["registered"] and v != ref_view]
    summary = {
        "registered": f"{len(reg)}/{len(rows)}",
        "max_rotation_deg": max((r["rotation_deg"] for r in others), default=0.0),
        "max_centre_mm": max((r["centre_mm"] for r in others), default=0.0),
        "max_abs_focal_pct": max((abs(r["focal_pct"]) for r in reg), default=0.0),
        "max_principal_point_px": max((r["principal_point_px"] for r in reg), default=0.0),
    }
    if any("distortion" in r for r in reg):
        summary["max_distortion_error"] = max(
            (r["distortion"]["max_error"] for r in reg if "distortion" in r), default=0.0
        )
        summary["distortion_within_target"] = all(
            r["distortion"]["within_target"] for r in reg if "distortion" in r
        )
    return {"reference": ref_view, "views": rows, "summary": summary}


def _distortion_errors(est: Camera, truth: Camera) -> dict:
    """``{"distortion": {...}}`` where either camera has lens distortion, else ``{}``: per
    coefficient (k1, k2, p1, p2) the estimate, the truth and the error; ``max_error`` the
    largest absolute error; ``within_target`` every coefficient within 10 % of the truth or
    0.005 absolute (issue 11's target)."""
    if not (est.is_distorted or truth.is_distorted):
        return {}

    def coeffs(c: Camera) -> dict[str, float]:
        return {n: float(getattr(c, n, 0.0)) for n in ("k1", "k2", "p1", "p2")}

    e, t = coeffs(est), coeffs(truth)
    err = {n: e[n] - t[n] for n in e}
    ok = all(abs(err[n]) <= max(0.005, 0.1 * abs(t[n])) for n in e)
    return {
        "distortion": {
            "model": getattr(est, "model", "PINHOLE"),
            "estimate": e,
            "truth": t,
            "error": err,
            "max_error": float(max(abs(v) for v in err.values())),
            "within_target": bool(ok),
        }
    }


def _ref_view(truth: dict, manifest: dict | None) -> str:
    if manifest:
        c = manifest["rig"]["center_phone"]
        return f"{c}_wide"
    return next(v for v in sorted(truth["views"]) if v.endswith("_wide"))
