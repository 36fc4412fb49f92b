"""``rigdata bench real``: rigdata's matcher and confidence on a real stereo pair with real ground truth.

The pair is Middlebury's *Aloe* (2006) as Debian's ``opencv-doc`` ships it: ``aloeL.jpg``,
``aloeR.jpg`` (1282x1110, rectified) and ``aloeGT.png`` (the left view's disparity in pixels,
0 = unknown). It becomes a two-view rigdata capture (phone ``p0``: the left image as its tele,
the right as its wide, no dual pixels) with a calibration (identity rotations, the right camera
``baseline_m`` to the right; Middlebury's focal 3740 px and baseline 160 mm, so that depth
and disparity convert as ``d = f B / z``), built with ``rigdata build-gt --calibration``
(MVS and confidence; a view with one partner gets the square of its consistency, see
:func:`rigdata.stages.confidence.view_confidence`) at the evaluation size (``--scale``, half
size by default: 641x555), its depth planes spanning the pair's disparities.

Scored on the left view, against the ground truth at the same size (nearest sample,
disparities scaled), beside OpenCV's semi-global matcher on the same images:

* ``cv2.StereoSGBM_create`` with the parameters of OpenCV's own ``stereo_match.py`` sample
  for this pair, scaled to the evaluation size: ``minDisparity`` and ``numDisparities``
  covering the ground truth's range, ``blockSize`` 5, ``P1 = 8 * 3 * 5^2``,
  ``P2 = 32 * 3 * 5^2``, ``disp12MaxDiff`` 1, ``uniquenessRatio`` 10,
  ``speckleWindowSize`` 100, ``speckleRange`` 32 (its left-right check and speckle filter
  leave holes; a hole is "unknown");
* density: the fraction of the pixels with ground truth that have an estimate; bad-2: the
  fraction of those estimates more than 2 px (at the evaluation size) off; MAE;
* rigdata at SGBM's density (its most confident pixels, as many as SGBM estimates; pixels of
  equal C, e.g. the 0 of the band around depth edges, ordered by their confidence before
  that band) and at its own C >= 0.5.

Targets (issue 9): at SGBM's density, bad-2 no worse than SGBM's; at C >= 0.5, bad-2 at
most half of SGBM's at a density of at least half of SGBM's. Issue 27's: at C >= 0.5 a density
of at least 0.60 with bad-2 at most 1 %, and C calibrated: the reliability diagram
(:func:`rigdata.audit.reliability.reliability`, 1 px, ten bins; ``OUT/reliability.png``)
within 5 points of the diagonal.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import click
import numpy as np

from rigdata.io.atomic import MARKER
from rigdata.io.layout import WorkLayout
from rigdata.io.ownership import foreign_files
from rigdata.options import pipeline_opt, set_opt

__all__ = ["bench_real", "clear_pair_capture", "make_capture", "sgbm", "score"]

log = logging.getLogger(__name__)

DATA = Path("/usr/share/doc/opencv-doc/examples/data")
FOCAL_PX = 3740.0  # Middlebury 2005/2006 full-size focal length
BASELINE_M = 0.16  # and baseline


#: the files of a two-view capture this benchmark (and ``bench two-view``) writes
PAIR_FILES = frozenset(
    {"capture.json", "calibration.json", "images/p0_tele.png", "images/p0_wide.png", MARKER}
)


def clear_pair_capture(dest: Path) -> None:
    """Remove a two-view capture a benchmark wrote earlier in ``dest``: refused when it holds
    anything else (a link, a user's file)."""
    from rigdata.errors import InputError

    if not (dest.exists() or dest.is_symlink()):
        return
    own = PAIR_FILES
    foreign = (
        [dest.name]
        if dest.is_symlink() or not dest.is_dir()
        else [f for f in foreign_files(dest) if f not in own]
    )
    if foreign:
        raise InputError(
            f"exists and holds what this benchmark did not write ({', '.join(foreign[:5])}): "
            "rigdata never replaces what it did not write; give another --out",
            dest,
        )
    shutil.rmtree(dest)


def _documents(W: int, H: int) -> tuple[dict, dict]:
    """The two-view capture's manifest and its calibration (a rectified pair: the left camera at
    the origin, the right one ``BASELINE_M`` to its right, both with ``FOCAL_PX``)."""
    intr = {
        "model": "PINHOLE",
        "width": W,
        "height": H,
        "params": [FOCAL_PX, FOCAL_PX, (W - 1) / 2, (H - 1) / 2],
    }
    views = [
        {
            "id": "p0_tele",
            "phone": "p0",
            "camera": "tele",
            "image": "images/p0_tele.png",
            "width": W,
            "height": H,
            "bit_depth": 8,
            "prior_intrinsics": intr,
        },
        {
            "id": "p0_wide",
            "phone": "p0",
            "camera": "wide",
            "image": "images/p0_wide.png",
            "width": W,
            "height": H,
            "bit_depth": 8,
            "prior_intrinsics": intr,
        },
    ]
    ident = {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]}
    # the tele (left camera) sits BASELINE_M to the left of the wide (right camera), the rig frame
    tele_from_rig = {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [BASELINE_M, 0.0, 0.0]}
    cid = "real-aloe"
    manifest = {
        "schema_version": "1.0",
        "capture_id": cid,
        "views": views,
        "rig": {
            "center_phone": "p0",
            "phones": [{"id": "p0", "cam_from_rig": {"wide": ident, "tele": tele_from_rig}}],
        },
        "metadata": {
            "source": "rig",
            "device": "Middlebury 2006 Aloe (opencv-doc sample data)",
        },
    }
    calib = {
        "schema_version": "1.0",
        "capture_id": cid,
        "source": "user",
        "views": {
            # left camera at the world origin; the right one BASELINE_M to its right
            "p0_tele": {
                "phone": "p0",
                "camera": "tele",
                "intrinsics": intr,
                "cam_from_world": ident,
            },
            "p0_wide": {
                "phone": "p0",
                "camera": "wide",
                "intrinsics": intr,
                "cam_from_world": {
                    "rotation": [1.0, 0.0, 0.0, 0.0],
                    "translation": [-BASELINE_M, 0.0, 0.0],
                },
            },
        },
        "rig": {"cam_from_rig": {"p0": {"wide": ident, "tele": tele_from_rig}}},
    }
    return manifest, calib


def make_capture(dest: Path, data: Path = DATA) -> tuple[Path, Path, np.ndarray]:
    """The Aloe pair as a two-view capture in ``dest`` and its calibration file. Returns
    (capture, calibration.json, ground-truth disparity (H, W) float32 px, 0 = unknown)."""
    import cv2

    from rigdata.errors import InputError
    from rigdata.io.jsonio import write_json

    files = [data / n for n in ("aloeL.jpg", "aloeR.jpg", "aloeGT.png")]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise InputError(
            "the real pair needs opencv-doc's sample data (apt-get install opencv-doc; scripts/setup.sh "
            f"does): missing {', '.join(missing)}",
            data,
        )
    left, right = cv2.imread(str(files[0])), cv2.imread(str(files[1]))
    gt = cv2.imread(str(files[2]), cv2.IMREAD_UNCHANGED).astype(np.float32)
    H, W = gt.shape
    clear_pair_capture(dest)
    (dest / "images").mkdir(parents=True)
    cv2.imwrite(str(dest / "images/p0_tele.png"), left)
    cv2.imwrite(str(dest / "images/p0_wide.png"), right)
    manifest, calib = _documents(W, H)
    write_json(dest / "capture.json", manifest)
    write_json(dest / "calibration.json", calib)
    return dest, dest / "calibration.json", gt


def sgbm(
    left: np.ndarray, right: np.ndarray, d_min: float, d_max: float
) -> tuple[np.ndarray, dict]:
    """OpenCV SGBM disparity of the left view (float32 px, 0 = no estimate) and its parameters."""
    import cv2

    block = 5
    min_disp = int(np.floor(d_min / 16) * 16)
    num = int(np.ceil((d_max + 2 - min_disp) / 16) * 16)
    params = {
        "minDisparity": min_disp,
        "numDisparities": num,
        "blockSize": block,
        "P1": 8 * 3 * block**2,
        "P2": 32 * 3 * block**2,
        "disp12MaxDiff": 1,
        "uniquenessRatio": 10,
        "speckleWindowSize": 100,
        "speckleRange": 32,
    }
    m = cv2.StereoSGBM_create(**params)
    d = m.compute(left, right).astype(np.float32) / 16.0
    d[d < min_disp] = 0  # SGBM marks "no estimate" below minDisparity
    return d, params


def score(est: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """density, bad-2 and MAE of ``est`` (0 = none) where ``gt > 0`` (and ``mask``)."""
    valid = gt > 0
    have = valid & (est > 0) & (mask if mask is not None else True)
    err = np.abs(est - gt)[have]
    return {
        "density": float(have.sum() / max(1, valid.sum())),
        "bad2": float(np.mean(err > 2)) if err.size else float("nan"),
        "bad1": float(np.mean(err > 1)) if err.size else float("nan"),
        "mae_px": float(np.mean(err)) if err.size else float("nan"),
        "pixels": int(have.sum()),
    }


def _rigdata_disparity(lay: WorkLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The left view's depth as disparity (px, 0 = unknown), its confidence, and the confidence
    before the band around depth edges (zeros without a band), all (H, W) float32."""
    from rigdata.io.images import read_exr
    from rigdata.io.jsonio import read_json

    cams = read_json(lay.mvs_cameras)
    fx = cams["p0_tele"]["params"][0] if "params" in cams["p0_tele"] else cams["p0_tele"]["fx"]
    z = read_exr(lay.depth("p0_tele"))
    conf = read_exr(lay.conf("p0_tele"))
    # the confidence before the band around depth edges (where the pipeline has one) orders
    # the pixels that the band made unknown among themselves: they rank below every pixel
    # with C > 0, and among themselves by the multi-view consistency they had
    pre_path = lay.conf_preband("p0_tele")
    pre = read_exr(pre_path) if pre_path.is_file() else np.zeros_like(conf)
    disp = np.where(z > 0, fx * BASELINE_M / np.where(z > 0, z, 1), 0).astype(np.float32)
    return disp, conf, pre


def _square_rule(lay: WorkLayout) -> np.ndarray | None:
    """The left view's C under the square rule with its edge band, where the confidence stage
    gave it the two-view model's instead (else None): the square of its consistency (the
    stage's ``conf_preband``) cut to 0 in the band, as ``confidence.two_view_model = ""``
    would have it."""
    from rigdata.io.images import read_exr
    from rigdata.io.jsonio import read_json
    from rigdata.stages.confidence import RULE_TWO_VIEW, near_depth_edge

    rec = read_json(lay.record("confidence"))
    if rec["stats"]["per_view"]["p0_tele"]["rule"] != RULE_TWO_VIEW:
        return None
    c = rec["config"]
    pre = read_exr(lay.conf_preband("p0_tele"))
    if c["edge_band_px"] <= 0:
        return pre
    edge = near_depth_edge(
        read_exr(lay.depth("p0_tele")),
        read_json(lay.record("mvs"))["config"],
        c["edge_band_px"],
        c["edge_jump_planes"],
        c["edge_band_far_px"],
    )
    return pre * ~edge


def _print(echo, w, h, d_lo, d_hi, rows: dict, targets: dict, secs: float, s_secs: float) -> None:
    """The benchmark's table, its targets and its timings."""
    echo(
        f"real pair: Middlebury Aloe at {w}x{h} (left view), disparities {d_lo:.1f}..{d_hi:.1f} px"
    )
    echo(f"{'':28s} {'density':>8s} {'bad-2':>7s} {'bad-1':>7s} {'MAE px':>7s}")
    for k, r in rows.items():
        echo(
            f"{k:28s} {r['density']:>8.3f} {r['bad2']:>7.3f} {r['bad1']:>7.3f} {r['mae_px']:>7.3f}"
        )
    echo("targets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in targets.items()))
    echo(f"rigdata build-gt {secs:.1f} s, SGBM {s_secs:.2f} s")


def bench_real(
    out: Path,
    pipeline: Path | None = None,
    overrides: tuple[str, ...] = (),
    scale: float = 0.5,
    echo=print,
) -> dict:
    """Build the real pair with ``pipeline`` into ``out`` and score it beside SGBM."""
    import cv2

    from rigdata import config
    from rigdata.audit.reliability import reliability
    from rigdata.io.atomic import claim_output_dir
    from rigdata.io.images import write_png
    from rigdata.io.ownership import remove_owned_dir
    from rigdata.stages import build_gt
    from rigdata.viz.charts import reliability_chart

    out = Path(out)
    # a new or empty folder, or one this benchmark made: its capture/ and work/ are rigdata's
    claim_output_dir(out, "bench-real", "the benchmark folder (bench real --out)")
    cap, calib, gt_full = make_capture(out / "capture")
    H, W = gt_full.shape
    w, h = int(round(W * scale)), int(round(H * scale))
    # ground truth at the evaluation size: nearest sample at the pixel centres, disparities scaled
    ys = np.clip(np.rint((np.arange(h) + 0.5) * H / h - 0.5), 0, H - 1).astype(int)
    xs = np.clip(np.rint((np.arange(w) + 0.5) * W / w - 0.5), 0, W - 1).astype(int)
    gt = gt_full[np.ix_(ys, xs)] * (w / W)
    d_lo, d_hi = float(gt[gt > 0].min()), float(gt[gt > 0].max())
    f = FOCAL_PX * w / W
    # depth planes spanning the pair's disparities with a margin: z = f B / d
    near, far = f * BASELINE_M / (d_hi * 1.15), f * BASELINE_M / (d_lo * 0.85)
    ov = (
        f"mvs.width={w}",
        f"mvs.height={h}",
        f"mvs.near_m={near:.4f}",
        f"mvs.far_m={far:.4f}",
    ) + tuple(overrides)
    cfgs = config.build(pipeline, ov)
    work = out / "work"
    if work.exists() or work.is_symlink():  # this benchmark's own earlier work folder only
        remove_owned_dir(work, "the benchmark's work folder")
    t0 = time.perf_counter()
    build_gt.run(cfgs, cap, work, calibration=calib, progress=False)
    secs = time.perf_counter() - t0
    disp, conf, pre = _rigdata_disparity(WorkLayout(work))

    small = [
        cv2.resize(cv2.imread(str(cap / f"images/{v}.png")), (w, h), interpolation=cv2.INTER_AREA)
        for v in ("p0_tele", "p0_wide")
    ]
    t1 = time.perf_counter()
    d_sgbm, params = sgbm(small[0], small[1], d_lo * 0.85, d_hi * 1.15)
    s_secs = time.perf_counter() - t1
    s = score(d_sgbm, gt)
    # rigdata at SGBM's density: its most confident pixels among those with ground truth
    valid = (gt > 0) & (disp > 0)
    n = int(round(s["density"] * (gt > 0).sum()))
    key = np.where(valid, conf, -1).ravel()
    order = np.lexsort((-pre.ravel(), -key))[:n]  # by C, then by the pre-band C
    top = np.zeros(gt.size, bool)
    top[order] = True
    at_sgbm = score(disp, gt, top.reshape(gt.shape) & valid)
    at_05 = score(disp, gt, conf >= 0.5)
    rows = {
        "sgbm": s,
        "rigdata_at_sgbm_density": at_sgbm,
        "rigdata_c05": at_05,
        # with a calibrated C (the two-view model), C >= 0.5 keeps pixels half of which may be
        # more than 1 px off; C >= 0.9 is the stricter cut a training set may take
        "rigdata_c09": score(disp, gt, conf >= 0.9),
        "rigdata_all": score(disp, gt),
    }
    # does C mean what it says: of the pixels with truth in each bin of C, the share within
    # 1 px (a pixel without an estimate has C = 0 and counts as wrong)
    err = np.where(disp > 0, np.abs(disp - gt), np.inf)
    rel = reliability(conf, err, gt > 0, tol=1.0, bins=10)
    charts = {"rigdata C": rel}
    square = _square_rule(WorkLayout(work))
    if square is not None:  # the two-view model gave C: the square rule's beside it
        rel_sq = reliability(square, err, gt > 0, tol=1.0, bins=10)
        charts = {"two-view model (rigdata C)": rel, "square rule with its band (before)": rel_sq}
        rows["square_rule_c05"] = score(disp, gt, square >= 0.5)
    targets = {
        "at_sgbm_density_bad2_le_sgbm": at_sgbm["bad2"] <= s["bad2"],
        "c05_bad2_le_half_sgbm": at_05["bad2"] <= 0.5 * s["bad2"],
        "c05_density_ge_half_sgbm": at_05["density"] >= 0.5 * s["density"],
        # issue 27's
        "c05_density_ge_0.60": at_05["density"] >= 0.60,
        "c05_bad2_le_1pct": at_05["bad2"] <= 0.01,
        "reliability_within_5_points": rel["max_gap"] <= 0.05,
    }
    _print(echo, w, h, d_lo, d_hi, rows, targets, secs, s_secs)
    echo(
        "reliability (C bin: share of the pixels, mean C, share within 1 px): "
        + ", ".join(
            f"{b['lo']:.1f}-{b['hi']:.1f}: {b['share_of_pixels']:.3f}, {b['mean_conf']:.2f}, "
            f"{b['within_tol']:.2f}"
            for b in rel["bins"]
            if b["pixels"]
        )
    )
    echo(f"reliability: largest gap {100 * rel['max_gap']:.1f} points, ECE {100 * rel['ece']:.1f}")
    if square is not None:
        echo(
            f"reliability of the square rule (before the two-view model): largest gap "
            f"{100 * rel_sq['max_gap']:.1f} points, ECE {100 * rel_sq['ece']:.1f}"
        )
    write_png(
        out / "reliability.png",
        reliability_chart(charts, f"Aloe {w}x{h}, left view: reliability of C (1 px)"),
    )
    res = {
        "size": [w, h],
        "disparity_range_px": [d_lo, d_hi],
        "sgbm_params": params,
        "rows": rows,
        "targets": targets,
        "reliability": rel,
        "pipeline": str(pipeline) if pipeline else None,
        "overrides": list(overrides),
        "seconds": {"rigdata": round(secs, 1), "sgbm": round(s_secs, 2)},
    }
    (out / "real.json").write_text(json.dumps(res, indent=1))
    return res


@click.command("real")
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for the capture, its work folder and real.json (replaced).",
)
@pipeline_opt
@set_opt
@click.option(
    "--scale",
    default=0.5,
    show_default=True,
    type=click.FloatRange(0.1, 1.0),
    help="Evaluation size relative to the full 1282x1110 pair.",
)
def real_cmd(out, pipeline, overrides, scale):
    """A real pair with real ground truth (Middlebury Aloe, opencv-doc) beside OpenCV SGBM:
    density, bad-2, MAE at SGBM's density and at C >= 0.5 (see rigdata/bench/real.py)."""
    res = bench_real(out, pipeline, tuple(overrides), scale, echo=lambda m: click.echo(m, err=True))
    click.echo(json.dumps(res))
