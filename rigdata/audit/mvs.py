"""Every view's MVS depth and confidence against the truth: coverage, the share within one
plane, the errors of the confident pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigdata.geometry.camera import (
    PinholeCamera,
    camera_from_json,
)
from rigdata.io.jsonio import read_json
from rigdata.io.layout import TruthLayout, WorkLayout


def _truth_at(truth_depth: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Truth z-depth sampled (nearest) at the pixel centres of a (H, W) grid covering the same image."""
    H, W = shape
    h, w = truth_depth.shape
    ys = np.clip(np.rint((np.arange(H) + 0.5) * h / H - 0.5), 0, h - 1).astype(int)
    xs = np.clip(np.rint((np.arange(W) + 0.5) * w / W - 0.5), 0, w - 1).astype(int)
    return truth_depth[np.ix_(ys, xs)]


def truth_at_mvs(truth_depth: np.ndarray, mvs_cam: dict, shape: tuple[int, int]) -> np.ndarray:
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
    from rigdata.io.images import read_exr, read_png

    lay, truth = WorkLayout(work), TruthLayout(truth_dir)
    rec = read_json(lay.record("mvs"))
    c = rec["config"]
    spacing = (1 / c["near_m"] - 1 / c["far_m"]) / (c["num_planes"] - 1)
    rows = {}
    mvs_cams = read_json(lay.mvs_cameras) if lay.mvs_cameras.is_file() else {}
    for v in rec["stats"]["views"]:
        d = read_exr(lay.depth(v))
        conf = read_exr(lay.conf(v))
        t = truth_at_mvs(read_exr(truth.depth(v)), mvs_cams.get(v, {}), d.shape)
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
        # the pixels a realism effect touched (truth/masks/<kind>_<view>.png): the same
        # figures on those pixels alone
        for kind, path in truth.masks(v).items():
            mk = _truth_at(read_png(path) > 0, d.shape) & (t > 0)
            mm = m & mk
            rows[v].setdefault("masks", {})[kind] = {
                "pixels": int(mk.sum()),
                "coverage_of_truth": float(mm.sum() / max(1, mk.sum())),
                "within_plane": float(np.mean(inv_err[mm] <= spacing))
                if mm.any()
                else float("nan"),
                "confident": int(mm.sum()),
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
    kinds = sorted({k for r in rows.values() for k in r.get("masks", {})})
    for kind in kinds:  # pooled over the views: pixel-weighted
        ms = [r["masks"][kind] for r in rows.values() if kind in r.get("masks", {})]
        n, c = sum(x["pixels"] for x in ms), sum(x["confident"] for x in ms)
        inp = sum(x["within_plane"] * x["confident"] for x in ms if x["confident"])
        summary[f"mask_{kind}"] = {
            "pixels": n,
            "coverage_of_truth": c / n if n else float("nan"),
            "within_plane": inp / c if c else float("nan"),
        }
    return {"plane_spacing_inv_m": spacing, "views": rows, "summary": summary}
