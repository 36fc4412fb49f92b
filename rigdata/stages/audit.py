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

from rigdata import __version__
from rigdata.errors import InputError
from rigdata.geometry.camera import (
    Camera,
    PinholeCamera,
    Pose,
    camera_from_json,
    rotation_angle_deg,
)
from rigdata.io.capture import MANIFEST
from rigdata.io.jsonio import read_json, write_json
from rigdata.io.layout import STAGES, TruthLayout, WorkLayout
from rigdata.io.ownership import check_replaceable_json
from rigdata.stages.common import provenance_problems

__all__ = ["AuditReport", "sfm_errors", "run", "format_table"]

log = logging.getLogger(__name__)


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


def _calib_views(doc: dict) -> dict[str, tuple[Camera, Pose]]:
    return {
        v: (camera_from_json(d["intrinsics"]), Pose.from_json(d["cam_from_world"]))
        for v, d in doc["views"].items()
    }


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


def _truth_at(truth_depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Truth z-depth sampled (nearest) at the pixel centres of a (H, W) grid covering the same image."""
    H, W = shape
    h, w = truth_depth.shape
    ys = np.clip(np.rint((np.arange(H) + 0.5) * h / H - 0.5), 0, h - 1).astype(int)
    xs = np.clip(np.rint((np.arange(W) + 0.5) * w / W - 0.5), 0, w - 1).astype(int)
    return truth_depth[np.ix_(ys, xs)]


def _truth_at_mvs(truth_depth: np.ndarray, mvs_cam: dict, shape: tuple[int, int]) -> np.ndarray:
    """Truth z-depth (on the image's own, distorted grid) at the pixels of an MVS depth map:
    where the MVS undistorted the view (``undistorted_from`` in ``mvs/cameras.json``), through
    that lens, as the MVS sampled the image; else :func:`_truth_at` (a resize). Nearest."""
    if "undistorted_from" not in mvs_cam:
        return _truth_at(truth_depth, shape)
    lens = camera_from_json(mvs_cam["undistorted_from"])
    mvs = PinholeCamera.from_json(mvs_cam)
    s = np.array([lens.width / mvs.width, lens.height / mvs.height])
    native_pin = (mvs.pixel_grid() + 0.5) * s - 0.5
    xy = lens.distort_pixels(native_pin)
    h, w = truth_depth.shape
    xi = np.rint(xy[..., 0]).astype(np.int64)
    yi = np.rint(xy[..., 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    return np.where(inside, truth_depth[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)], 0.0)


def mvs_errors(work: Path, truth_dir: Path, conf_threshold: float = 0.5) -> dict:
    """MVS + confidence against truth depth, per view and averaged.

    coverage: fraction of pixels with confidence >= 0.5; within_plane: of those, the
    fraction with |1/z - 1/z_true| <= one plane spacing; absrel: mean |z - z_true| / z_true
    over confident pixels; informativeness: mean absrel of the more confident half of the
    pixels with depth against that of the less confident half (ratio < 0.5 is the target).
    """
    from rigdata.io.images import read_exr

    lay, truth = WorkLayout(work), TruthLayout(truth_dir)
    rec = read_json(lay.record("mvs"))
    c = rec["config"]
    spacing = (1 / c["near_m"] - 1 / c["far_m"]) / (c["num_planes"] - 1)
    rows = {}
    mvs_cams = read_json(lay.mvs_cameras) if lay.mvs_cameras.is_file() else {}
    for v in rec["stats"]["views"]:
        d = read_exr(lay.depth(v))
        conf = read_exr(lay.conf(v))
        t = _truth_at_mvs(read_exr(truth.depth(v)), mvs_cams.get(v, {}), d.shape)
        valid = (t > 0) & (d > 0)
        rel = np.where(valid, np.abs(d - t) / np.where(t > 0, t, 1), np.nan)
        inv_err = np.where(
            valid, np.abs(1 / np.where(d > 0, d, 1) - 1 / np.where(t > 0, t, 1)), np.nan
        )
        m = valid & (conf >= conf_threshold)
        order = np.argsort(-conf[valid], kind="stable")
        rv = rel[valid][order]
        half = len(rv) // 2
        top, rest = (
            float(np.mean(rv[:half])) if half else float("nan"),
            float(np.mean(rv[half:])) if half else float("nan"),
        )
        rows[v] = {
            "coverage": float(m.mean()),
            "coverage_of_truth": float(m.sum() / max(1, (t > 0).sum())),
            "within_plane": float(np.mean(inv_err[m] <= spacing)) if m.any() else 0.0,
            "absrel": float(np.mean(rel[m])) if m.any() else float("nan"),
            "absrel_all": float(np.nanmean(rel)),
            "absrel_confident_half": top,
            "absrel_other_half": rest,
            "informativeness_ratio": top / rest if rest else float("nan"),
        }
    keys = [
        "coverage",
        "coverage_of_truth",
        "within_plane",
        "absrel",
        "absrel_all",
        "informativeness_ratio",
    ]
    summary = {k: float(np.nanmean([r[k] for r in rows.values()])) for k in keys}
    return {"plane_spacing_inv_m": spacing, "views": rows, "summary": summary}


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


def _sample_bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(
        img.astype(np.float32),
        xy[..., 0].astype(np.float32),
        xy[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def _truth_correspondence(
    xy_src: np.ndarray,
    z_src_truth: np.ndarray,
    cam_s: Camera,
    pose_s: Pose,
    cam_o: Camera,
    pose_o: Pose,
    depth_o_truth: np.ndarray,
    H_o: np.ndarray,
    vis_tol: float = 0.01,
    est_cam_o: Camera | None = None,
):
    """Follow the true 3D point seen at source pixels ``xy_src`` into the other view.

    ``cam_s``, ``cam_o`` are the true cameras (lens distortion included: ``xy_src`` and the
    other view's pixels are on the images' own, distorted grids); ``est_cam_o`` the camera the
    rectification used for the other view (its undistortion precedes ``H_o^-1``; None = the
    source pixels are already pinhole pixels of ``H_o``).
    Returns the other view's rectified pixel (H, W, 2), whether the point is visible there
    (inside, and not behind a closer surface by more than ``vis_tol`` relative depth), and
    whether it is inside the other source image at all.
    """
    from rigdata.geometry.rectify import resample_depth

    X = pose_s.inverse().apply(
        cam_s.unproject(xy_src.astype(np.float64), z_src_truth.astype(np.float64))
    )
    uv, z = cam_o.project(pose_o.apply(X))
    inside = (
        (z > 0)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= cam_o.width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= cam_o.height - 0.5)
    )
    z_there, _ = resample_depth(depth_o_truth, uv.astype(np.float32))
    visible = inside & (z_there > 0) & (z_there >= (1 - vis_tol) * z)
    uv_p = est_cam_o.undistort_pixels(uv) if est_cam_o is not None else uv
    p = np.concatenate([uv_p, np.ones(uv.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(H_o).T
    with np.errstate(divide="ignore", invalid="ignore"):
        p_rect = p[..., :2] / p[..., 2:3]
    return p_rect, visible, inside


def _residual_shift(
    a: np.ndarray, b: np.ndarray, valid: np.ndarray, r: int = 2
) -> tuple[float, float]:
    """Sub-pixel shift (x, y) of ``b`` relative to ``a``: NCC at integer shifts -r..r along each
    axis (interior pixels valid in both), refined by a parabola through the best and its neighbours."""

    def ncc(dx: int, dy: int) -> float:
        sh = np.roll(b, (-dy, -dx), axis=(0, 1))
        vm = valid & np.roll(valid, (-dy, -dx), axis=(0, 1))
        vm[:r], vm[-r:], vm[:, :r], vm[:, -r:] = False, False, False, False
        return float(np.corrcoef(a[vm], sh[vm])[0, 1]) if vm.sum() > 100 else -1.0

    out = []
    for axis in (0, 1):
        c = [ncc(k, 0) if axis == 0 else ncc(0, k) for k in range(-r, r + 1)]
        i = int(np.argmax(c))
        off = 0.0
        if 0 < i < 2 * r:
            den = c[i - 1] - 2 * c[i] + c[i + 1]
            off = 0.5 * (c[i - 1] - c[i + 1]) / den if den < 0 else 0.0
        out.append(i - r + off)
    return out[0], out[1]


def _weighted(err: np.ndarray, w: np.ndarray) -> dict:
    s = float(w.sum())
    if s <= 0:
        return {"mae_px": float("nan"), "bad1": float("nan"), "bad2": float("nan"), "weight": 0.0}
    a = np.abs(err)
    return {
        "mae_px": float((a * w).sum() / s),
        "bad1": float(((a > 1) * w).sum() / s),
        "bad2": float(((a > 2) * w).sum() / s),
        "weight": s,
    }


SPARSIFICATION_LEVELS = (0.99, 0.98, 0.95)


def sparsification(
    err: np.ndarray,
    conf: np.ndarray,
    n_truth: int,
    tol_px: float = 1.0,
    levels: tuple[float, ...] = SPARSIFICATION_LEVELS,
) -> dict[str, float]:
    """How much usable ground truth there is at a given trust: for each level ``a``, the
    largest coverage (fraction of the ``n_truth`` pixels with truth) whose most confident
    pixels are at least ``a`` within ``tol_px``. ``err`` (N,) and ``conf`` (N,) are the pixels
    with a disparity (conf > 0); the order is by confidence, most confident first (ties by
    position). 0 when even the most confident pixel is wrong."""
    out = {}
    keep = conf > 0
    err, conf = err[keep], conf[keep]
    order = np.argsort(-conf, kind="stable")
    good = np.cumsum(np.abs(err[order]) <= tol_px)
    frac = good / np.arange(1, len(order) + 1)
    for a in levels:
        ok = np.flatnonzero(frac >= a)
        out[f"coverage_at_{round(100 * a)}"] = (
            float((ok[-1] + 1) / n_truth) if len(ok) and n_truth else 0.0
        )
    return out


def rectified_errors(work: Path, truth_dir: Path, maps: dict | None = None) -> dict:
    """The rectified pair, its disparity, dual-pixel alignment and occlusion against truth.

    For every rectified pixel of one view, the true 3D point seen at its source pixel
    (truth depth, truth calibration) is projected into the other true camera and
    through the other estimated rectification (H^-1): that gives the truth
    correspondence. Rows: its vertical offset (RMS over pixels visible in both views),
    the disparity error of ``disp_<side>`` against the truth correspondence (MAE, bad-1,
    bad-2, weighted by ``conf_<side>``), the dual-pixel sum sampled through W_r against
    the rectified right image (normalised cross-correlation, and the residual shift: the
    sub-pixel peak of the NCC over small integer shifts, px), and the occlusion masks against true occlusion (points
    inside the other rectified view but hidden there by a closer surface).

    ``maps``, when given, receives per side the (H, W) arrays ``err`` (disparity error, px),
    ``known`` (truth and an estimate), ``conf`` and ``occluded`` (true occlusion).
    """

    from rigdata.io.images import read_exr, read_png

    lay, tl = WorkLayout(work), TruthLayout(truth_dir)
    doc = read_json(lay.rectified("doc"))
    truth = _calib_views(read_json(tl.calibration))
    W, H = doc["width"], doc["height"]
    out: dict = {"views": {}}
    sides = {"left": doc["left"], "right": doc["right"]}
    occ_true = {}
    for side, other in (("right", "left"), ("left", "right")):
        s, o = sides[side], sides[other]
        xy = read_exr(lay.rectified(f"warp_{side}"))
        cam_s, pose_s = truth[s["view"]]
        cam_o, pose_o = truth[o["view"]]
        from rigdata.geometry.rectify import resample_depth

        z_s, _ = resample_depth(read_exr(tl.depth(s["view"])), xy)
        p_o, vis, _inside = _truth_correspondence(
            xy,
            z_s,
            cam_s,
            pose_s,
            cam_o,
            pose_o,
            read_exr(tl.depth(o["view"])),
            np.asarray(o["rect_to_source_homography"]),
            est_cam_o=camera_from_json(o["source_intrinsics"])
            if "source_intrinsics" in o
            else None,
        )
        grid = np.stack(
            np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), axis=-1
        )
        valid = z_s > 0
        in_other = (
            valid & (p_o[..., 0] >= 0) & (p_o[..., 0] < W) & (p_o[..., 1] >= 0) & (p_o[..., 1] < H)
        )
        both = vis & in_other
        dy = p_o[..., 1] - grid[..., 1]
        d_true = (p_o[..., 0] - grid[..., 0]) * (1 if side == "right" else -1)
        disp = read_exr(lay.rectified(f"disp_{side}"))
        conf = read_exr(lay.rectified(f"conf_{side}"))
        known = valid & (disp > 0)
        row = {
            "vertical_rms_px": float(np.sqrt(np.mean(dy[both] ** 2)))
            if both.any()
            else float("nan"),
            "vertical_max_px": float(np.max(np.abs(dy[both]))) if both.any() else float("nan"),
            "true_disparity_px": [float(np.min(d_true[valid])), float(np.max(d_true[valid]))]
            if valid.any()
            else [0, 0],
        }
        row |= {
            "conf_weighted": _weighted(disp - d_true, np.where(known, conf, 0)),
            "confident": _weighted(disp - d_true, (known & (conf >= 0.5)).astype(np.float64)),
            # coverage: of the pixels with truth, those with a disparity at C >= 0.5
            "coverage": float((known & (conf >= 0.5)).sum() / max(1, valid.sum())),
            "sparsification": sparsification((disp - d_true)[known], conf[known], int(valid.sum())),
        }
        out["views"][side] = row
        occ_true[side] = in_other & ~vis
        if maps is not None:
            maps[side] = {
                "err": (disp - d_true).astype(np.float32),
                "known": known,
                "conf": conf,
                "occluded": occ_true[side],
            }
    # dual-pixel alignment
    if doc.get("dual_pixel"):
        a = read_png(lay.rectified("dp_a")).astype(np.float32)
        b = read_png(lay.rectified("dp_b")).astype(np.float32)
        xy_dp = read_exr(lay.rectified("warp_right_dp"))
        dp_sum = _sample_bilinear(a + b, xy_dp)
        right = read_png(lay.rectified("right")).astype(np.float32)
        g = right[..., 1] if right.ndim == 3 else right
        m = (dp_sum > 0) & (g > 0)
        ncc = float(np.corrcoef(dp_sum[m], g[m])[0, 1]) if m.sum() > 100 else float("nan")
        sx, sy = _residual_shift(np.where(m, dp_sum, 0), np.where(m, g, 0), m)
        out["dual_pixel"] = {
            "ncc": ncc,
            "shift_px": [float(sx), float(sy)],
            "shift_norm_px": float(np.hypot(sx, sy)),
        }
    if lay.record("occlusion").is_file():
        occ = {}
        for side in ("left", "right"):
            c = read_exr(lay.occlusion(side))
            t = occ_true[side]
            pred = c > 0
            occ[side] = {
                "predicted_fraction": float(pred.mean()),
                "true_fraction": float(t.mean()),
                "precision": float(t[pred].mean()) if pred.any() else float("nan"),
                "precision_c025": float(t[c >= 0.25].mean()) if (c >= 0.25).any() else float("nan"),
                "precision_weighted": float((c * t).sum() / c.sum())
                if c.sum() > 0
                else float("nan"),
                "recall": float(pred[t].mean()) if t.any() else float("nan"),
                "recall_c025": float((c >= 0.25)[t].mean()) if t.any() else float("nan"),
            }
        out["occlusion"] = occ
    out["summary"] = {
        "vertical_rms_px": float(
            np.sqrt(np.mean([r["vertical_rms_px"] ** 2 for r in out["views"].values()]))
        ),
        "disparity_mae_confident_px": float(
            np.mean([r["confident"]["mae_px"] for r in out["views"].values()])
        ),
        "disparity_mae_weighted_px": float(
            np.mean([r["conf_weighted"]["mae_px"] for r in out["views"].values()])
        ),
    }
    if "occlusion" in out:
        out["summary"]["occlusion_precision"] = float(
            np.nanmean([r["precision"] for r in out["occlusion"].values()])
        )
        out["summary"]["occlusion_recall"] = float(
            np.nanmean([r["recall"] for r in out["occlusion"].values()])
        )
    return out


def format_rectified(s: dict) -> list[str]:
    lines = [
        "",
        "Rectified pair vs truth (truth correspondences through the estimated rectification)",
    ]
    lines.append(
        f"{'view':<6} {'vert RMS':>9} {'vert max':>9} {'MAE conf>=.5':>12} {'bad1':>6} {'bad2':>6} "
        f"{'MAE w(C)':>9} {'bad1 w':>7} {'bad2 w':>7}"
    )
    for v, r in s["views"].items():
        c, w = r["confident"], r["conf_weighted"]
        lines.append(
            f"{v:<6} {r['vertical_rms_px']:>9.4f} {r['vertical_max_px']:>9.3f} {c['mae_px']:>12.3f} "
            f"{c['bad1']:>6.3f} {c['bad2']:>6.3f} {w['mae_px']:>9.3f} {w['bad1']:>7.3f} {w['bad2']:>7.3f}"
        )
    if "dual_pixel" in s:
        d = s["dual_pixel"]
        lines.append(
            f"dual pixels through W_r vs rectified right: NCC {d['ncc']:.4f}, residual shift "
            f"({d['shift_px'][0]:+.3f}, {d['shift_px'][1]:+.3f}) px"
        )
    if "occlusion" in s:
        lines.append(
            f"{'occl.':<6} {'precision':>9} {'C>=.25':>7} {'prec w(C)':>9} {'recall':>7} {'predicted':>9} {'true':>7}"
        )
        for v, r in s["occlusion"].items():
            lines.append(
                f"{v:<6} {r['precision']:>9.3f} {r['precision_c025']:>7.3f} "
                f"{r['precision_weighted']:>9.3f} {r['recall']:>7.3f} "
                f"{r['predicted_fraction']:>9.4f} {r['true_fraction']:>7.4f}"
            )
    return lines
