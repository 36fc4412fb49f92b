"""The rectified centre pair against the truth: disparity errors (bad-2, MAE) of the confident
pixels, sparsification, the warps' and the dual-pixel grid's alignment, occlusion precision and
recall."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigdata.audit.sfm import calibration_views
from rigdata.geometry.camera import (
    camera_from_json,
)
from rigdata.geometry.truth import truth_correspondence
from rigdata.io.jsonio import read_json
from rigdata.io.layout import TruthLayout, WorkLayout

__all__ = ["rectified_errors", "sparsification", "truth_correspondence"]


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


#: the trust levels of the sparsification curve (the share of confident pixels within 1 px)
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
    lay, tl = WorkLayout(work), TruthLayout(truth_dir)
    doc = read_json(lay.rectified("doc"))
    truth = calibration_views(read_json(tl.calibration))
    W, H = doc["width"], doc["height"]
    fb_px_m = float(doc.get("focal_px", 0.0)) * float(doc.get("baseline_m", 0.0))
    out: dict = {"views": {}}
    sides = {"left": doc["left"], "right": doc["right"]}
    occ_true = {}
    for side, other in (("right", "left"), ("left", "right")):
        row, occ_true[side], side_maps = _side_errors(
            lay, tl, truth, sides[side], sides[other], side, W, H, fb_px_m
        )
        out["views"][side] = row
        if maps is not None:
            maps[side] = side_maps
    if doc.get("dual_pixel"):
        out["dual_pixel"] = _dual_pixel_alignment(lay)
    if lay.record("occlusion").is_file():
        out["occlusion"] = _occlusion_errors(lay, occ_true)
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


#: a pixel is truly occluded in the other view where a surface at least this much disparity
#: (px) nearer hides it there; nearer by less is its own surface, resampled at a grazing angle
#: or at the junction of two surfaces (half of supplement B.2's Delta of 1 px; before issue 27's
#: stop 42 any surface 1 % nearer in depth counted, which on far floors is 0.02 px)
OCCLUDER_MIN_PX = 0.5


def _side_errors(lay, tl, truth, s: dict, o: dict, side: str, W: int, H: int, fb_px_m: float = 0.0):
    """One rectified view (``s``, the other ``o``) against the truth correspondence: its row
    of figures, its true occlusion (H, W) bool and its error maps. ``fb_px_m``: the pair's
    focal length (px) x baseline (m), for :data:`OCCLUDER_MIN_PX` (0: any surface 1 % nearer
    in depth hides)."""
    from rigdata.geometry.rectify import resample_depth
    from rigdata.io.images import read_exr, read_png

    xy = read_exr(lay.rectified(f"warp_{side}"))
    cam_s, pose_s = truth[s["view"]]
    cam_o, pose_o = truth[o["view"]]
    z_s, _ = resample_depth(read_exr(tl.depth(s["view"])), xy)
    follow = dict(
        xy_src=xy,
        z_src_truth=z_s,
        cam_s=cam_s,
        pose_s=pose_s,
        cam_o=cam_o,
        pose_o=pose_o,
        depth_o_truth=read_exr(tl.depth(o["view"])),
        H_o=np.asarray(o["rect_to_source_homography"]),
        est_cam_o=camera_from_json(o["source_intrinsics"]) if "source_intrinsics" in o else None,
    )
    p_o, vis, _inside = truth_correspondence(**follow)
    # true occlusion: hidden behind a surface at least OCCLUDER_MIN_PX of disparity nearer
    _, vis_occ, _ = truth_correspondence(**follow, occluder_min_px=OCCLUDER_MIN_PX, fb_px_m=fb_px_m)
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
        "vertical_rms_px": float(np.sqrt(np.mean(dy[both] ** 2))) if both.any() else float("nan"),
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
    # the pixels a realism effect touched, through the warp into the rectified view: the
    # confident figures on those pixels alone
    for kind, path in tl.masks(s["view"]).items():
        mk = read_png(path) > 0
        xi = np.rint(xy[..., 0]).astype(np.int64)
        yi = np.rint(xy[..., 1]).astype(np.int64)
        inside = (xi >= 0) & (yi >= 0) & (xi < mk.shape[1]) & (yi < mk.shape[0])
        on = inside & mk[np.clip(yi, 0, mk.shape[0] - 1), np.clip(xi, 0, mk.shape[1] - 1)]
        conf_on = known & (conf >= 0.5) & on
        row.setdefault("masks", {})[kind] = {
            "pixels": int((on & valid).sum()),
            "coverage": float(conf_on.sum() / max(1, (on & valid).sum())),
            "confident": _weighted(disp - d_true, conf_on.astype(np.float64)),
        }
    occluded = in_other & ~vis_occ
    side_maps = {
        "err": (disp - d_true).astype(np.float32),
        "known": known,
        "conf": conf,
        "occluded": occluded,
    }
    return row, occluded, side_maps


def _dual_pixel_alignment(lay) -> dict:
    """The dual-pixel sum sampled through W_r against the rectified right image: normalised
    cross-correlation and the residual shift (px)."""
    from rigdata.io.images import read_exr, read_png

    a = read_png(lay.rectified("dp_a")).astype(np.float32)
    b = read_png(lay.rectified("dp_b")).astype(np.float32)
    xy_dp = read_exr(lay.rectified("warp_right_dp"))
    dp_sum = _sample_bilinear(a + b, xy_dp)
    right = read_png(lay.rectified("right")).astype(np.float32)
    g = right[..., 1] if right.ndim == 3 else right
    m = (dp_sum > 0) & (g > 0)
    ncc = float(np.corrcoef(dp_sum[m], g[m])[0, 1]) if m.sum() > 100 else float("nan")
    sx, sy = _residual_shift(np.where(m, dp_sum, 0), np.where(m, g, 0), m)
    return {
        "ncc": ncc,
        "shift_px": [float(sx), float(sy)],
        "shift_norm_px": float(np.hypot(sx, sy)),
    }


#: the C_occ thresholds of the occlusion masks' precision/recall curve
OCC_THRESHOLDS = (0.1, 0.25, 0.5, 0.75, 0.9)


def _occlusion_errors(lay, occ_true: dict) -> dict:
    """Each view's C_occ against true occlusion: precision and recall (C_occ > 0 and >= 0.25),
    and both at every threshold of :data:`OCC_THRESHOLDS` (``curve``)."""
    from rigdata.io.images import read_exr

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
            "precision_weighted": float((c * t).sum() / c.sum()) if c.sum() > 0 else float("nan"),
            "recall": float(pred[t].mean()) if t.any() else float("nan"),
            "recall_c025": float((c >= 0.25)[t].mean()) if t.any() else float("nan"),
            # precision and recall at each threshold of OCC_THRESHOLDS: [t, P, R]
            "curve": [
                [
                    th,
                    float(t[c >= th].mean()) if (c >= th).any() else float("nan"),
                    float((c >= th)[t].mean()) if t.any() else float("nan"),
                ]
                for th in OCC_THRESHOLDS
            ],
        }
    return occ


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
