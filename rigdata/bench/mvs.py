"""``rigdata bench mvs``: the exact joint bilateral filter (``cv2.ximgproc``) against the fast
bilateral grid, in one process on the same cost slices of a ``paper`` capture at the paper's
settings (1008x756, 256 planes, 9 neighbours, sigma 3 px / 12.5):

* speed: seconds per full-size (1008x756) slice for each filter (the exact one on
  ``--exact-slices`` slices, the fast one on every plane), and their ratio;
* agreement: on a centre crop (``--crop``, default 320x240, so the exact filter
  can run on all 256 planes), the fraction of pixels whose exact argmin is
  unambiguous (the best filtered cost is at least ``--margin`` (relative) below the
  best cost outside +-1 plane) that the fast filter puts within +-1 plane;
* the wall time of a whole ``build-gt`` of the capture (SfM included).

The last line printed is a JSON object with all figures.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from rigdata.io.layout import TruthLayout

log = logging.getLogger(__name__)
#: the paper's pipeline, which the benchmark measures
PAPER_PIPELINE = Path(__file__).resolve().parents[2] / "pipelines" / "du2net.toml"


def _sweep_both(
    srcs, ref, rc, cfg, planes, grid_full, grid_crop, guide, crop, exact_slices, vol_exact, vol_fast
):
    """Every plane's SAD cost slice, filtered by the fast grid (full size, and the crop into
    ``vol_fast``) and by the exact filter (``exact_slices`` full-size slices timed, and the crop
    into ``vol_exact``). Returns the seconds ``(fast, exact full, exact crop, cost)`` and the
    number of full-size exact slices."""
    import cv2

    from rigdata.geometry.planesweep import inverse_depth_planes, plane_homography
    from rigdata.mvs.bilateral import exact_joint_bilateral
    from rigdata.mvs.sad import accumulate_sad, mean_cost

    x0, y0, cw, ch = crop
    H, W = ref.shape
    acc = np.zeros((H, W), np.float32)
    cnt = np.zeros((H, W), np.int32)
    seen = np.zeros((H, W), np.bool_)
    cost = np.empty((H, W), np.float32)
    t_fast = t_exact_full = t_exact_crop = t_cost = 0.0
    exact_done = 0
    for k, d in enumerate(inverse_depth_planes(planes, cfg.near_m, cfg.far_m)):
        t0 = time.perf_counter()
        for img, cam, rel in srcs:
            Hm = plane_homography(rc, cam, rel, float(d))
            w = cv2.warpPerspective(
                img, Hm, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0
            )
            accumulate_sad(ref, w, acc, cnt)
        mean_cost(
            acc,
            cnt,
            np.float32(cfg.invalid_cost),
            cost,
            seen,
            max(1, min(cfg.min_views, len(srcs))),
        )
        t_cost += time.perf_counter() - t0
        t0 = time.perf_counter()
        grid_full.filter(cost)
        t_fast += time.perf_counter() - t0
        if exact_done < exact_slices and k % max(1, planes // exact_slices) == 0:
            t0 = time.perf_counter()
            exact_joint_bilateral(cost, guide, cfg.sigma_spatial, cfg.sigma_range)
            t_exact_full += time.perf_counter() - t0
            exact_done += 1
        c = np.ascontiguousarray(cost[y0 : y0 + ch, x0 : x0 + cw])
        t0 = time.perf_counter()
        vol_exact[k] = exact_joint_bilateral(
            c, guide[y0 : y0 + ch, x0 : x0 + cw], cfg.sigma_spatial, cfg.sigma_range
        )
        t_exact_crop += time.perf_counter() - t0
        vol_fast[k] = grid_crop.filter(c)
    return t_fast, t_exact_full, t_exact_crop, t_cost, exact_done


def _time_build_gt(capture: Path, tmp: Path) -> dict:
    """The wall time of a whole ``build-gt`` of the capture at the paper's settings (SfM, or the
    truth calibration when SfM fails on a hard capture)."""
    from rigdata import config
    from rigdata.errors import RigdataError
    from rigdata.stages import build_gt as bgt

    out: dict = {}
    cfgs = config.build(PAPER_PIPELINE)
    t0 = time.perf_counter()
    try:
        r = bgt.run(cfgs, capture, tmp / "work", progress=False)
        out["build_gt_calibration"] = "sfm"
    # SfM can fail on a hard capture: time the rest with the truth calibration
    except RigdataError as e:
        out["build_gt_sfm_error"] = str(e)[:300]
        t0 = time.perf_counter()
        r = bgt.run(
            cfgs,
            capture,
            tmp / "work2",
            calibration=TruthLayout.of_capture(capture).calibration,
            progress=False,
        )
        out["build_gt_calibration"] = "truth (SfM failed)"
    out["build_gt_seconds"] = round(time.perf_counter() - t0, 1)
    out["build_gt_stage_seconds"] = {k: round(v, 1) for k, v in r.seconds.items()}
    return out


def bench_mvs(
    capture: Path | None = None,
    crop: tuple[int, int] = (320, 240),
    exact_slices: int = 3,
    margin: float = 0.05,
    build_gt: bool = True,
    planes: int = 256,
) -> dict:
    """See the module docstring; returns the figures. Works in a temporary folder of its own,
    removed after (a simulated capture and two build-gt work folders)."""
    tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-"))
    try:
        return _bench_mvs(tmp, capture, crop, exact_slices, margin, build_gt, planes)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _bench_mvs(tmp: Path, capture, crop, exact_slices, margin, build_gt, planes) -> dict:
    from rigdata import config
    from rigdata.io.calibration import load_calibration
    from rigdata.io.capture import load_capture
    from rigdata.io.images import read_image
    from rigdata.mvs.bilateral import BilateralGrid
    from rigdata.sim import simulate as sim
    from rigdata.stages import mvs

    if capture is None:
        log.info("simulating a paper capture (seed 0)")
        capture = sim.run(tmp / "caps", count=1, seed=0, preset="paper", progress=False)[0]
    cap = load_capture(capture)
    calib = load_calibration(TruthLayout.of_capture(capture).calibration, cap)
    cfg = config.build(PAPER_PIPELINE, [f"mvs.num_planes={planes}"])["mvs"]
    cams = mvs.mvs_cameras(cap, calib, cfg)
    ref_id = f"{cap.center_phone}_wide"
    gray = {  # onto the undistorted MVS cameras, as the MVS stage
        v.id: mvs.undistort_gray(
            mvs.prepare_gray(read_image(v.image), (cams[v.id].width, cams[v.id].height)),
            mvs.undistort_map(calib[v.id][0], cams[v.id]),
        )
        for v in cap.views
    }
    ref, rc, rp = gray[ref_id], cams[ref_id], calib[ref_id][1]
    H, W = ref.shape
    cw, ch = crop
    y0, x0 = (H - ch) // 2, (W - cw) // 2
    guide = ref.astype(np.float32)
    t0 = time.perf_counter()
    grid_full = BilateralGrid(guide, cfg.sigma_spatial, cfg.sigma_range, cfg.grid_oversample)
    t_setup = time.perf_counter() - t0
    grid_crop = BilateralGrid(
        guide[y0 : y0 + ch, x0 : x0 + cw], cfg.sigma_spatial, cfg.sigma_range, cfg.grid_oversample
    )
    srcs = [(gray[s], cams[s], calib[s][1] @ rp.inverse()) for s in gray if s != ref_id]
    vol_exact = np.empty((planes, ch, cw), np.float32)
    vol_fast = np.empty((planes, ch, cw), np.float32)
    crop_box = (x0, y0, cw, ch)
    t_fast, t_exact_full, t_exact_crop, t_cost, exact_done = _sweep_both(
        srcs,
        ref,
        rc,
        cfg,
        planes,
        grid_full,
        grid_crop,
        guide,
        crop_box,
        exact_slices,
        vol_exact,
        vol_fast,
    )
    best_e = vol_exact.argmin(0)
    best_f = vol_fast.argmin(0)
    c1 = np.take_along_axis(vol_exact, best_e[None], 0)[0]
    ks = np.arange(planes)[:, None, None]
    far = np.abs(ks - best_e[None]) > 1
    c2 = np.where(far, vol_exact, np.inf).min(0)
    unamb = (c2 - c1) > margin * np.maximum(c1, 1e-3)
    agree = np.abs(best_f - best_e) <= 1
    fast_per_slice = t_fast / planes
    exact_per_slice = t_exact_full / max(1, exact_done)
    out = {
        "capture": str(capture),
        "settings": {
            "size": [W, H],
            "planes": planes,
            "neighbours": len(srcs),
            "sigma_spatial": cfg.sigma_spatial,
            "sigma_range": cfg.sigma_range,
            "crop": [cw, ch],
            "margin": margin,
        },
        "fast_seconds_per_slice": round(fast_per_slice, 5),
        "exact_seconds_per_slice": round(exact_per_slice, 4),
        "speed_ratio": round(exact_per_slice / fast_per_slice, 1),
        "fast_seconds_view": round(t_fast + t_setup, 2),
        "exact_seconds_view_extrapolated": round(exact_per_slice * planes, 1),
        "exact_seconds_capture_extrapolated": round(exact_per_slice * planes * len(gray), 1),
        "cost_seconds_view": round(t_cost, 2),
        "exact_seconds_crop_all_planes": round(t_exact_crop, 2),
        "unambiguous_fraction": round(float(unamb.mean()), 4),
        "plane_agreement": round(float(agree[unamb].mean()), 4),
        "plane_agreement_all_pixels": round(float(agree.mean()), 4),
    }
    if build_gt:
        out |= _time_build_gt(capture, tmp)
    return out


@click.command("mvs")
@click.option(
    "--capture",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="A paper-preset capture with truth/ (default: simulate one).",
)
@click.option("--crop", default="320x240", show_default=True, help="Agreement crop, W x H.")
@click.option(
    "--exact-slices", default=3, show_default=True, help="Full-size exact slices to time."
)
@click.option("--planes", default=256, show_default=True)
@click.option("--no-build-gt", is_flag=True, help="Skip timing a whole build-gt.")
def mvs_cmd(capture, crop, exact_slices, planes, no_build_gt):
    """Exact vs fast cost filtering: speed ratio, plane agreement, build-gt seconds."""
    w, h = (int(x) for x in crop.lower().split("x"))
    res = bench_mvs(capture, (w, h), exact_slices, build_gt=not no_build_gt, planes=planes)
    for k, v in res.items():
        if k != "settings":
            click.echo(f"{k}: {v}", err=True)
    click.echo(json.dumps(res))
