"""Rectify stage: the centre phone's tele (left) / wide (right) pair (paper supplement A.2).

Fusiello rectification (:mod:`rigdata.geometry.rectify`) on the calibrated poses
in ``WORK/sfm/calibration.json``. Both rectified views share one intrinsic
matrix: focal ``focal_scale`` x the tele's focal (``focal_scale = 0`` picks the
MVS resolution's tele focal, so the rectified pixels match the depth maps'), and
the output is a ``width x height`` centre crop of the tele's field of view
(paper: 448x560, here written width x height = 560 x 448, with the baseline
horizontal), which the wide camera, with twice the field, also sees.

Warp maps W_l, W_r give, for every rectified pixel, its source pixel in the tele
and the wide image (``images/<view>.png`` grids, pixel centres at integer
coordinates). RGB is warped bilinearly; the MVS depth and the confidence are
sampled without smearing depth edges (bilinear in inverse depth only where the
four neighbours agree, nearest elsewhere), the depth is converted to the
rectified frame's z and then to disparity ``f B / z``. Disparities are stored
positive: ``x_left = x_right + disp_right``, ``x_right = x_left - disp_left``.

The dual-pixel images are not warped: they are copied unchanged
(``dp_a.png``, ``dp_b.png``) and W_r is stored a second time in their pixel grid
(``warp_right_dp.exr``), so a trainer can sample dual-pixel features at rectified
pixels.

Outputs in ``WORK/rectify/``: ``left.png right.png disp_left.exr disp_right.exr
conf_left.exr conf_right.exr warp_left.exr warp_right.exr warp_right_dp.exr
dp_a.png dp_b.png rectification.json preview.png stage.json``.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rigdata.checks import check_range, config_error
from rigdata.errors import InputError
from rigdata.geometry.camera import PinholeCamera
from rigdata.geometry.rectify import (
    RectifiedPair,
    depth_to_rectified_disparity,
    rectify_pair,
    resample_depth,
    vertical_error_sigma,
    warp_map,
)
from rigdata.io.calibration import load_calibration
from rigdata.io.capture import Capture, load_capture
from rigdata.io.images import read_exr, read_image, write_exr, write_png
from rigdata.io.jsonio import read_json, write_json
from rigdata.io.layout import WorkLayout
from rigdata.stages.common import Stage, StageResult, StageWriter, reuse

__all__ = ["RectifyConfig", "RectifyResult", "run", "find_capture", "MAP_CONVENTIONS"]

log = logging.getLogger(__name__)
STAGE = "rectify"
#: the version of this stage's algorithm: bump it on any change of what it computes
ALGORITHM = "2"  # 2: conf_preband_<side>.exr
#: the longest side of a rectified pair, pixels; and its most pixels (16 MP: the stage holds
#: about 30 float maps of the crop)
MAX_SIDE = 4096
MAX_PIXELS = 16_000_000

MAP_CONVENTIONS = {
    "warp": "W(x, y) = (X, Y) channels: the source pixel of rectified pixel (x, y); pixel centres at "
    "integer coordinates; outside the source image the value lies outside [0, width-1] x [0, height-1]",
    "warp_left": "W_l into the left (tele) image images/<left view>.png, as captured (with its "
    "lens distortion)",
    "warp_right": "W_r into the right (wide) image images/<right view>.png, as captured (with its "
    "lens distortion)",
    "rect_to_source_homography": "rectified pixel -> pixel of the undistorted source camera (the "
    "pinhole part of source_intrinsics); W = the lens's distortion of it",
    "warp_right_dp": "W_r into the right view's dual-pixel half images (dp_a.png / dp_b.png grid); "
    "dp_xy = (image_xy - offset) / scale from the manifest",
    "disparity": "positive px; x_left = x_right + disp_right, x_right = x_left - disp_left; 0 = unknown",
    "confidence": "0..1, C_gt sampled at the same source pixel as the depth",
}


@dataclass(frozen=True, kw_only=True)
class RectifyConfig:
    """``[rectify]``. Sizes are width x height; 0 = the largest centred crop of the tele's field
    (with its aspect, at the chosen focal) that lies wholly inside both views.

    ``focal_scale``: rectified focal / the tele's focal (0 = match the MVS resolution).
    ``depth_edge_tol``: relative inverse-depth spread above which depth is sampled nearest.
    ``min_coverage``: fraction of the crop that each source view must see, else an error.
    """

    width: int = 560
    height: int = 448
    focal_scale: float = 0.0
    depth_edge_tol: float = 0.02
    min_coverage: float = 0.98

    def __post_init__(self) -> None:
        check_range(
            "rectify",
            self,
            positive=("depth_edge_tol", "min_coverage"),
            non_negative=("focal_scale",),
            at_least={"width": 0, "height": 0},
            at_most={
                "width": MAX_SIDE,
                "height": MAX_SIDE,
                "min_coverage": 1,
                "focal_scale": 10,
                "depth_edge_tol": 10,
            },
        )
        if (self.width == 0) != (self.height == 0):
            raise config_error(
                "rectify",
                "width",
                self.width,
                f"and rectify.height = {self.height}: both 0 (automatic) or both set",
            )


@dataclass(frozen=True, kw_only=True)
class RectifyResult(StageResult):
    dir: Path


def find_capture(work: Path, capture: str | Path | None) -> Path:
    """The capture directory of WORK: ``capture`` if given, else the one SfM recorded."""
    if capture is not None:
        return Path(capture)
    rec = WorkLayout(work).record("sfm")
    if not rec.is_file():
        raise InputError("no SfM result: run build-gt first", rec)
    cd = read_json(rec).get("stats", {}).get("capture_dir")
    if not cd or not Path(cd).is_dir():
        raise InputError(
            "the SfM record names no capture directory that exists here: pass --capture CAPTURE",
            rec,
        )
    return Path(cd)


def _pair_views(cap: Capture) -> tuple:
    tele = cap.phone_view(cap.center_phone, "tele")
    wide = cap.phone_view(cap.center_phone, "wide")
    if tele is None or wide is None:
        raise InputError(
            f"rectify needs the centre phone {cap.center_phone}'s wide and tele views",
            cap.manifest_path,
        )
    return tele, wide


def _inputs(cap: Capture, lay: WorkLayout, tele, wide) -> dict[str, Path]:
    d = {"capture/capture.json": cap.manifest_path} | lay.keyed(lay.calibration, lay.mvs_cameras)
    for v in (tele, wide):
        d[f"capture/{v.image.relative_to(cap.root).as_posix()}"] = v.image
        d |= lay.keyed(lay.depth(v.id), lay.conf(v.id))
        if lay.conf_preband(v.id).is_file():
            d |= lay.keyed(lay.conf_preband(v.id))
    if wide.dual_pixel is not None:
        for p in (wide.dual_pixel.a, wide.dual_pixel.b):
            d[f"capture/{p.relative_to(cap.root).as_posix()}"] = p
    return d


def _to_grid(xy: np.ndarray, src: PinholeCamera, dst: PinholeCamera) -> np.ndarray:
    """Pixel coords (..., 2) of ``src``'s grid -> the same points in ``dst``'s (a resize)."""
    s = np.array([dst.width / src.width, dst.height / src.height], np.float32)
    return (xy + 0.5) * s - 0.5


def _geometry(cam_l, pose_l, cam_r, pose_r, W: int, H: int, focal: float):
    """The rectified pair of the undistorted cameras; per side the map into the undistorted
    source camera (``pinhole``) and W, the same through the lens into the image as captured
    (``maps``); and each W's coverage of its image."""
    pair = rectify_pair(cam_l.pinhole, pose_l, cam_r.pinhole, pose_r, W, H, focal)
    pinhole = {"left": warp_map(pair.H_left, W, H), "right": warp_map(pair.H_right, W, H)}
    maps = {
        "left": _through_lens(pinhole["left"], cam_l),
        "right": _through_lens(pinhole["right"], cam_r),
    }
    return (
        pair,
        maps,
        {"left": _coverage(maps["left"], cam_l), "right": _coverage(maps["right"], cam_r)},
        pinhole,
    )


def _through_lens(xy: np.ndarray, cam) -> np.ndarray:
    """Pixels (H, W, 2) of ``cam``'s undistorted camera -> its image's own pixels (float32);
    points behind the camera (``warp_map``'s -1e6) stay outside."""
    if not cam.is_distorted:
        return xy
    out = cam.distort_pixels(xy.astype(np.float64)).astype(np.float32)
    out[(xy[..., 0] <= -1e5) | ~np.isfinite(out).all(-1)] = -1e6
    return out


def _coverage(xy: np.ndarray, cam: PinholeCamera) -> float:
    x, y = xy[..., 0], xy[..., 1]
    return float(
        np.mean((x >= -0.5) & (x <= cam.width - 0.5) & (y >= -0.5) & (y <= cam.height - 0.5))
    )


def _check_size(W: int, H: int, config: RectifyConfig, lay: WorkLayout) -> None:
    if W * H > MAX_PIXELS or max(W, H) > MAX_SIDE or min(W, H) < 2:
        raise InputError(
            f"the rectified pair would be {W}x{H} (W x H) pixels, outside rigdata's limits (2 to "
            f"{MAX_SIDE} a side, {MAX_PIXELS / 1e6:.0f} MP): change rectify.focal_scale "
            f"({config.focal_scale:g}) or rectify.width/height",
            lay.calibration,
        )


def run(
    config: RectifyConfig,
    work: str | Path,
    *,
    capture: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> RectifyResult:
    """Rectify the centre phone's tele/wide pair of WORK into ``WORK/rectify``."""
    work = Path(work)
    lay = WorkLayout(work)
    cap = load_capture(find_capture(work, capture))
    tele, wide = _pair_views(cap)
    calib = _pair_calibration(lay, tele, wide)
    inputs = _inputs(cap, lay, tele, wide)
    if rec := reuse(SPEC, work, config, inputs, force):
        return RectifyResult(work=work, dir=lay.stage(STAGE), stats=rec["stats"], reused=True)

    mvs_cams = {k: PinholeCamera.from_json(d) for k, d in read_json(lay.mvs_cameras).items()}
    (cam_l, pose_l), (cam_r, pose_r) = calib[tele.id], calib[wide.id]
    W, H, pair, maps, cov, pin = _choose_geometry(
        config, lay, calib[tele.id], calib[wide.id], mvs_cams[tele.id]
    )

    with StageWriter(SPEC, work, config, inputs, cap.capture_id) as w:
        out: dict[str, np.ndarray] = {}
        for side, view, cam, pose in (
            ("left", tele, cam_l, pose_l),
            ("right", wide, cam_r, pose_r),
        ):
            _rectify_side(
                w, lay, config, side, view, cam, pose, maps[side], pin[side], mvs_cams, pair, out
            )
        dp_doc = _dual_pixel(w, lay, wide, maps["right"])
        stats = _stats(pair, out, cov, tele.id, wide.id)
        stats["expected_vertical_error"] = _vertical_error(lay, pair, cam_l, cam_r, tele, wide, out)
        write_json(
            w.out(lay.rectified("doc")),
            _doc(cap, pair, tele, wide, cam_l, pose_l, cam_r, pose_r, cov, dp_doc, stats),
        )
        write_png(w.out(lay.preview(STAGE)), _preview(out, cap.capture_id, pair))
        rec = w.commit(stats)
    log.info(
        "rectify: %dx%d, f %.1f px, baseline %.2f mm, disparity %.1f..%.1f px",
        W,
        H,
        pair.focal_px,
        1000 * pair.baseline_m,
        stats["disparity_px"][0],
        stats["disparity_px"][1],
    )
    return RectifyResult(work=work, dir=lay.stage(STAGE), stats=rec["stats"])


def _pair_calibration(lay: WorkLayout, tele, wide) -> dict:
    """The calibration of the work folder, after checking that the centre pair is registered and
    has depth and confidence (build-gt's outputs)."""
    for need in (lay.calibration, lay.mvs_cameras):
        if not need.is_file():
            raise InputError("missing: run build-gt first", need)
    calib = load_calibration(lay.calibration)
    for v in (tele, wide):
        if v.id not in calib:
            raise InputError(
                f"view {v.id} was not registered by SfM: cannot rectify the centre pair",
                lay.calibration,
            )
        for p in (lay.depth(v.id), lay.conf(v.id)):
            if not p.is_file():
                raise InputError(f"no depth/confidence for {v.id}: run build-gt first", p)
    return calib


def _choose_geometry(config: RectifyConfig, lay: WorkLayout, left, right, mvs_tele):
    """The rectified pair's size and geometry: ``rectify.width/height``, or the largest centred
    crop of the tele's field (its aspect, at the chosen focal) inside both views. Returns
    ``(W, H, pair, maps, coverage, pinhole maps)`` (see :func:`_geometry`)."""
    (cam_l, pose_l), (cam_r, pose_r) = left, right
    f_tele = 0.5 * (cam_l.pinhole.fx + cam_l.pinhole.fy)
    scale = config.focal_scale or mvs_tele.width / cam_l.width
    focal = scale * f_tele
    if config.width and config.height:
        W, H = config.width, config.height
        _check_size(W, H, config, lay)
        pair, maps, cov, pin = _geometry(cam_l, pose_l, cam_r, pose_r, W, H, focal)
    else:  # auto: the largest centred crop of the tele's field (its aspect) inside both views
        for shrink in np.arange(1.0, 0.5, -0.02):
            W = 2 * int(round(cam_l.width * scale * shrink / 2))
            H = 2 * int(round(cam_l.height * scale * shrink / 2))
            _check_size(W, H, config, lay)  # before any map of that size is made
            pair, maps, cov, pin = _geometry(cam_l, pose_l, cam_r, pose_r, W, H, focal)
            if min(cov.values()) >= 1.0:
                break
    for side, c in cov.items():
        if c < config.min_coverage:
            raise InputError(
                f"the {W}x{H} rectified crop is only {c:.1%} inside the {side} view "
                f"(min_coverage {config.min_coverage:.0%}): use a smaller rectify.width/height "
                "or focal_scale",
                lay.calibration,
            )
    return W, H, pair, maps, cov, pin


def _rectify_side(
    w, lay, config, side, view, cam, pose, xy, pin, mvs_cams, pair, out: dict
) -> None:
    """One side of the pair: its RGB warped by W, its depth (on the undistorted MVS camera,
    sampled through the pinhole map) turned into disparity, its confidence; written into the
    stage's temporary folder and kept in ``out`` for the stats and the preview."""
    rgb = read_image(view.image)
    if (rgb.shape[1], rgb.shape[0]) != (cam.width, cam.height):
        raise InputError(
            f"image is {rgb.shape[1]}x{rgb.shape[0]}, calibration says {cam.width}x{cam.height}",
            view.image,
        )
    img = cv2.remap(
        rgb,
        xy[..., 0],
        xy[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    depth = read_exr(lay.depth(view.id))
    conf = read_exr(lay.conf(view.id))
    # depth and confidence live on the undistorted MVS camera: sample them through
    # the pinhole map, not through W
    xy_mvs = _to_grid(pin, cam, mvs_cams[view.id])
    d_s, idx = resample_depth(depth, xy_mvs, config.depth_edge_tol)
    disp = depth_to_rectified_disparity(d_s, pin, cam.pinhole, pose, pair)
    c_s = _resample_conf(conf, idx, disp)
    if lay.conf_preband(view.id).is_file():
        write_exr(
            w.out(lay.rectified(f"conf_preband_{side}")),
            _resample_conf(read_exr(lay.conf_preband(view.id)), idx, disp),
        )
    write_png(w.out(lay.rectified(side)), img)
    write_exr(w.out(lay.rectified(f"disp_{side}")), disp)
    write_exr(w.out(lay.rectified(f"conf_{side}")), c_s)
    write_exr(w.out(lay.rectified(f"warp_{side}")), xy, ("X", "Y"))
    out[f"img_{side}"], out[f"disp_{side}"], out[f"conf_{side}"] = img, disp, c_s


def _dual_pixel(w, lay: WorkLayout, wide, xy_right) -> dict | None:
    """The right view's dual-pixel pair, copied unwarped, and W_r in its grid
    (``warp_right_dp.exr``); the document's ``dual_pixel`` block, or None without a pair."""
    if wide.dual_pixel is None:
        w.skip(wide.id, "the right (wide) view has no dual-pixel pair: no warp_right_dp.exr")
        return None
    dp = wide.dual_pixel
    xy_dp = dp.from_image(xy_right.astype(np.float64)).astype(np.float32)
    write_exr(w.out(lay.rectified("warp_right_dp")), xy_dp, ("X", "Y"))
    shutil.copyfile(dp.a, w.out(lay.rectified("dp_a")))
    shutil.copyfile(dp.b, w.out(lay.rectified("dp_b")))
    return {
        "view": wide.id,
        "a": lay.rectified("dp_a").name,
        "b": lay.rectified("dp_b").name,
        "width": dp.width,
        "height": dp.height,
        "split_axis": dp.split_axis,
        "to_image": {"scale": list(dp.scale), "offset": list(dp.offset)},
        "coverage": _coverage(xy_dp, PinholeCamera(dp.width, dp.height, 1, 1, 0, 0)),
    }


def _resample_conf(conf: np.ndarray, idx: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """The confidence (MVS grid) at each rectified pixel's depth source pixel ``idx`` (H, W, 2)
    (x, y; -1 = none, from ``resample_depth``), 0 where there is no disparity."""
    c = np.where(
        idx[..., 0] >= 0,
        conf[np.clip(idx[..., 1], 0, None), np.clip(idx[..., 0], 0, None)],
        0,
    )
    return np.where(disp > 0, c, 0).astype(np.float32)


def _known_disparities(out: dict) -> np.ndarray:
    """(n,) every known (positive) disparity of both rectified views, px."""
    return np.concatenate(
        [out["disp_left"][out["disp_left"] > 0], out["disp_right"][out["disp_right"] > 0]]
    )


def _stats(pair: RectifiedPair, out: dict, cov: dict, left: str, right: str) -> dict:
    d = _known_disparities(out)
    return {
        "left_view": left,
        "right_view": right,
        "size": [pair.width, pair.height],
        "focal_px": pair.focal_px,
        "baseline_m": pair.baseline_m,
        "disparity_px": [float(d.min()), float(d.max())] if d.size else [0.0, 0.0],
        "coverage": cov,
        "confident_fraction": {
            s: float((out[f"conf_{s}"] >= 0.5).mean()) for s in ("left", "right")
        },
    }


def _vertical_error(lay: WorkLayout, pair, cam_l, cam_r, tele, wide, out: dict) -> dict:
    """The pair's expected vertical misalignment from SfM's joint covariance of the two views'
    intrinsics (``stats.uncertainty.pairs`` of calibration.json), propagated through the warps
    at the pair's median disparity (:func:`rigdata.geometry.rectify.vertical_error_sigma`); a
    ``note`` instead where the calibration carries none (a given calibration, or one written
    before this field)."""
    unc = read_json(lay.calibration).get("stats", {}).get("uncertainty", {})
    pairs = unc.get("pairs", []) if isinstance(unc, dict) else []
    entry = next(
        (
            p
            for p in (pairs if isinstance(pairs, list) else [])
            if isinstance(p, dict)
            and isinstance(p.get("views"), list)
            and sorted(map(str, p["views"])) == sorted([tele.id, wide.id])
        ),
        None,
    )
    if entry is None:
        return {"note": "calibration.json has no covariance of the centre pair's intrinsics"}
    try:
        cov = np.asarray(entry["cov_px2"], float).reshape(6, 6)
    except (KeyError, TypeError, ValueError):
        raise InputError(
            "stats.uncertainty.pairs: cov_px2 is not a 6x6 matrix", lay.calibration
        ) from None
    if not np.isfinite(cov).all():
        raise InputError("stats.uncertainty.pairs: cov_px2 is not finite", lay.calibration)
    if entry["views"][0] != tele.id:  # the covariance's order: the left (tele) camera first
        cov = cov[np.ix_([3, 4, 5, 0, 1, 2], [3, 4, 5, 0, 1, 2])]
    d = _known_disparities(out)
    med = float(np.median(d)) if d.size else 0.0
    return vertical_error_sigma(pair, cam_l.pinhole.K, cam_r.pinhole.K, cov, med)


def _doc(cap, pair, tele, wide, cam_l, pose_l, cam_r, pose_r, cov, dp_doc, stats) -> dict:
    def side(view, cam, pose, H, name):
        return {
            "view": view.id,
            "image": view.image.relative_to(cap.root).as_posix(),
            "source_intrinsics": cam.to_json(),
            "source_cam_from_world": pose.to_json(),
            "rect_from_source": pair.rotation_from_source(pose).tolist(),
            "cam_from_world": pair.pose(name).to_json(),
            "rect_to_source_homography": H.tolist(),
        }

    return {
        "schema_version": "1.0",
        "capture_id": cap.capture_id,
        "method": "Fusiello et al. 2000 (rigdata.geometry.rectify)",
        "width": pair.width,
        "height": pair.height,
        "K": pair.K.tolist(),
        "R_rect_from_world": pair.R.tolist(),
        "focal_px": pair.focal_px,
        "baseline_m": pair.baseline_m,
        "crop": {
            "width": pair.width,
            "height": pair.height,
            "centre": "the left (tele) principal ray",
            "principal_point": [float(pair.K[0, 2]), float(pair.K[1, 2])],
            "coverage": cov,
        },
        "left": side(tele, cam_l, pose_l, pair.H_left, "left"),
        "right": side(wide, cam_r, pose_r, pair.H_right, "right"),
        "dual_pixel": dp_doc,
        "conventions": MAP_CONVENTIONS,
        "disparity_px": stats["disparity_px"],
        "expected_vertical_error": stats["expected_vertical_error"],
    }


def _preview(out: dict, capture_id: str, pair: RectifiedPair) -> np.ndarray:
    from rigdata.viz.previews import colorize, label, tile_grid, titled, to_rgb8

    pair_img = np.concatenate([to_rgb8(out["img_left"]), to_rgb8(out["img_right"])], axis=1).copy()
    for y in np.linspace(0, pair.height - 1, 12)[1:-1].astype(int):
        cv2.line(pair_img, (0, int(y)), (pair_img.shape[1] - 1, int(y)), (0, 255, 0), 1)
    dmax = max(
        1.0,
        float(
            np.percentile(
                np.concatenate([out["disp_left"].ravel(), out["disp_right"].ravel()]), 99.5
            )
        ),
    )
    tiles = [label(pair_img, "left (tele) | right (wide), epipolar lines in green")]
    disp = np.concatenate(
        [
            colorize(out["disp_left"], 0, dmax, out["disp_left"] > 0),
            colorize(out["disp_right"], 0, dmax, out["disp_right"] > 0),
        ],
        axis=1,
    )
    tiles.append(
        label(disp, f"disp_left | disp_right (0 blue .. {dmax:.0f} px red; black unknown)")
    )
    conf = np.concatenate(
        [colorize(out["conf_left"], 0, 1), colorize(out["conf_right"], 0, 1)], axis=1
    )
    tiles.append(label(conf, "conf_left | conf_right (0 blue .. 1 red)"))
    return titled(
        tile_grid(tiles, cols=1, width=min(1280, pair_img.shape[1])),
        f"{capture_id}: rectified, f {pair.focal_px:.0f} px, baseline {1000 * pair.baseline_m:.1f} mm",
    )


SPEC = Stage(STAGE, RectifyConfig, run, ALGORITHM)
