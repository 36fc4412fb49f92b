"""``rigdata export``: the ground truth in the formats other tools read.

Sources: finished work folders (or folders of them; each must pass the same checks as
``rigdata pack``: every stage current, one capture, finite maps) or a shard folder (checked
against its index first). Each sample's key (the capture id) names its folder or files.
Formats, in the layouts the public datasets use (so their loaders find them):

==============  ==============================================================================
``middlebury``  ``DIR/Middlebury2014/train/<key>/im0.png im1.png`` (rectified left = tele, right
                = wide), ``disp0.pfm`` (the left view's disparity, ``x_right = x_left - d``;
                unknown = +inf, as Middlebury's own tools write it), ``disp1.pfm`` (the right
                view's, the same convention seen from the right), ``conf0.pfm`` (C_gt of the
                left view, 0..1), ``calib.txt`` (``cam0``, ``cam1``, ``doffs``, ``baseline`` in
                mm, ``width``, ``height``, ``ndisp``, ``vmin``, ``vmax``)
``eth3d``       ``DIR/ETH3D/two_view_training/<key>/im0.png im1.png calib.txt`` and
                ``DIR/ETH3D/two_view_training_gt/<key>/disp0GT.pfm mask0nocc.png`` (255 where
                the disparity is known and the pixel not occluded, C_occ < 0.5)
``kitti``       ``DIR/Kitti2015/training/image_2/<key>_10.png``, ``image_3/<key>_10.png``,
                ``disp_occ_0/<key>_10.png`` (uint16, disparity x 256, 0 = unknown)
``depth-png``   ``DIR/<key>/depth/<view>.png`` (every view's z-depth, uint16 millimetres, 0 =
                unknown; at the MVS size, on the undistorted camera), ``conf/<view>.png`` (C_gt x
                255, uint8) and ``sparse/cameras.txt images.txt points3D.txt`` (the cameras as a
                COLMAP text model: COLMAP's pixel convention, ``cam_from_world``). Work folders only:
                shards hold the rectified pair alone
==============  ==============================================================================

A pixel counts as known where its confidence is at least ``min_confidence`` (0.5 by default)
and its disparity or depth positive. PFM is written as Middlebury's tools write it (``Pf``
header, scale -1 = little-endian, rows bottom to top); no library writes PFM besides OpenCV,
whose writer cannot put +inf in unknown pixels through ``cv2.imwrite`` reliably across
versions, hence :func:`write_pfm` (read back by OpenCV in the tests). What each format loses:
KITTI quantises disparity to 1/256 px and cannot hold more than 256 px; depth PNG quantises to
1 mm and cannot hold more than 65.535 m (deeper pixels become unknown); Middlebury and ETH3D
keep float32 exactly. Only rigdata's own output folder is written (the output-marker rules of
:mod:`rigdata.io.ownership`).

Layer: with ``audit`` and ``report`` (above ``stages``: it uses pack's checks of a work folder).
"""

from __future__ import annotations

import logging
import math
import os
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rigdata.errors import InputError
from rigdata.geometry.camera import Pose, camera_from_json
from rigdata.io.atomic import claim_output_dir, tmp_path
from rigdata.io.images import read_exr, read_png, write_png
from rigdata.io.jsonio import read_json
from rigdata.io.layout import ShardsLayout, WorkLayout
from rigdata.io.ownership import check_name, child
from rigdata.io.shards import MEMBER_LIMIT, check_shards, decode_sample, load_index
from rigdata.sfm.convert import colmap_pixel
from rigdata.stages.pack import find_works, sample_key, unpackable_reason

__all__ = ["FORMATS", "Pair", "run", "write_pfm", "pairs_from_works", "pairs_from_shards"]

log = logging.getLogger(__name__)
FORMATS = ("middlebury", "eth3d", "kitti", "depth-png")
KITTI_SCALE = 256.0
DEPTH_MM = 1000.0


@dataclass
class Pair:
    """One sample's rectified pair: RGB (H, W, 3) uint8, disparities, confidences and occlusion
    (H, W) float32 of both views, the rectified focal and principal point (px) and baseline (m);
    ``work`` when it came from a work folder (depth-png needs it)."""

    key: str
    left: np.ndarray
    right: np.ndarray
    disp_left: np.ndarray
    disp_right: np.ndarray
    conf_left: np.ndarray
    conf_right: np.ndarray
    occ_left: np.ndarray
    K: np.ndarray
    baseline_m: float
    work: Path | None = None


def pairs_from_works(paths: list[Path]) -> Iterator[Pair]:
    """The pairs of finished work folders (refused, naming the folder, when ``rigdata pack``
    would refuse it: a stage missing or stale, maps not finite)."""
    for w in find_works(paths):
        why = unpackable_reason(w)
        if why:
            raise InputError(f"cannot export: {why}", w)
        lay = WorkLayout(w)
        doc = read_json(lay.rectified("doc"))
        cid = read_json(lay.record("rectify")).get("capture_id") or w.name
        maps = {
            n: read_exr(lay.rectified(n))
            for n in ("disp_left", "disp_right", "conf_left", "conf_right")
        }
        yield Pair(
            key=check_name(sample_key(cid), "the capture id", w),
            left=read_png(lay.rectified("left")),
            right=read_png(lay.rectified("right")),
            occ_left=read_exr(lay.occlusion("left")),
            K=np.asarray(doc["K"], float),
            baseline_m=float(doc["baseline_m"]),
            work=w,
            **maps,
        )


def pairs_from_shards(shards: Path) -> Iterator[Pair]:
    """The pairs of a shard folder (every shard's checksum and members checked first; each
    member's size from its header before it is decoded)."""
    check_shards(shards)
    for s in load_index(shards)["shards"]:
        samples: dict[str, dict] = {}
        with tarfile.open(ShardsLayout(shards).shard(s["name"])) as tar:
            for m in tar:
                if m.size > MEMBER_LIMIT:
                    raise InputError(f"member {m.name!r} is over the size limit", shards)
                key, _, ext = m.name.partition(".")
                samples.setdefault(key, {"__key__": key})[ext] = tar.extractfile(m).read()
        for key in sorted(samples):
            d = decode_sample(samples[key])
            meta = d["meta"]
            yield Pair(
                key=check_name(key, "the sample key", shards),
                left=d["left"],
                right=d["right"],
                disp_left=d["disp_left"],
                disp_right=d["disp_right"],
                conf_left=d["conf_left"],
                conf_right=d["conf_right"],
                occ_left=d["occ_left"],
                K=np.asarray(meta["K"], float),
                baseline_m=float(meta["baseline_m"]),
            )


def write_pfm(path: Path, arr: np.ndarray) -> None:
    """A single-channel float32 PFM as Middlebury writes it: ``Pf``, ``W H``, scale ``-1``
    (little-endian), rows bottom to top. Written atomically."""
    arr = np.asarray(arr, dtype="<f4")
    if arr.ndim != 2:
        raise ValueError("write_pfm takes one channel (H, W)")
    h, w = arr.shape
    tmp = tmp_path(path)
    with open(tmp, "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1\n".encode("ascii"))
        f.write(np.ascontiguousarray(arr[::-1]).tobytes())
    os.replace(tmp, path)


def _known(disp: np.ndarray, conf: np.ndarray, min_conf: float) -> np.ndarray:
    return (disp > 0) & (conf >= min_conf) & np.isfinite(disp)


def _calib_txt(p: Pair, known: np.ndarray, eth3d: bool = False) -> str:
    """Middlebury's ``calib.txt``: both cameras' K (one rectified K: ``doffs`` 0), the baseline
    in mm, the size, ``ndisp`` (a bound on the disparities, rounded up to 16) and the range."""
    f, cx, cy = p.K[0, 0], p.K[0, 2], p.K[1, 2]
    H, W = p.disp_left.shape
    d = p.disp_left[known]
    vmin, vmax = (float(d.min()), float(d.max())) if d.size else (0.0, 0.0)
    ndisp = max(16, int(math.ceil((vmax + 1) / 16)) * 16)
    cam = f"[{f:.6f} 0 {cx:.6f}; 0 {f:.6f} {cy:.6f}; 0 0 1]"
    lines = [
        f"cam0={cam}",
        f"cam1={cam}",
        "doffs=0",
        f"baseline={1000 * p.baseline_m:.6f}",
        f"width={W}",
        f"height={H}",
        f"ndisp={ndisp}",
        *(["isint=0"] if eth3d else []),
        f"vmin={vmin:.6f}",
        f"vmax={vmax:.6f}",
    ]
    return "\n".join(lines) + "\n"


def _mkdir(root: Path, *names: str) -> Path:
    d = root
    for n in names:
        d = child(d, n, "a folder name")
        d.mkdir(exist_ok=True)
    return d


def _write_text(path: Path, text: str) -> None:
    tmp = tmp_path(path)
    tmp.write_text(text)
    os.replace(tmp, path)


def _middlebury(p: Pair, out: Path, min_conf: float) -> None:
    d = child(_mkdir(out, "Middlebury2014", "train"), p.key, "the sample key")
    d.mkdir(exist_ok=True)
    known = _known(p.disp_left, p.conf_left, min_conf)
    known_r = _known(p.disp_right, p.conf_right, min_conf)
    write_png(d / "im0.png", p.left)
    write_png(d / "im1.png", p.right)
    write_pfm(d / "disp0.pfm", np.where(known, p.disp_left, np.inf))
    write_pfm(d / "disp1.pfm", np.where(known_r, p.disp_right, np.inf))
    write_pfm(d / "conf0.pfm", p.conf_left)
    _write_text(d / "calib.txt", _calib_txt(p, known))


def _eth3d(p: Pair, out: Path, min_conf: float) -> None:
    d = child(_mkdir(out, "ETH3D", "two_view_training"), p.key, "the sample key")
    g = child(_mkdir(out, "ETH3D", "two_view_training_gt"), p.key, "the sample key")
    d.mkdir(exist_ok=True)
    g.mkdir(exist_ok=True)
    known = _known(p.disp_left, p.conf_left, min_conf)
    write_png(d / "im0.png", p.left)
    write_png(d / "im1.png", p.right)
    _write_text(d / "calib.txt", _calib_txt(p, known, eth3d=True))
    write_pfm(g / "disp0GT.pfm", np.where(known, p.disp_left, np.inf))
    nocc = known & (p.occ_left < 0.5)
    write_png(g / "mask0nocc.png", np.where(nocc, 255, 0).astype(np.uint8))


def _kitti(p: Pair, out: Path, min_conf: float) -> None:
    root = _mkdir(out, "Kitti2015", "training")
    known = _known(p.disp_left, p.conf_left, min_conf)
    q = np.rint(np.where(known, p.disp_left, 0).astype(np.float64) * KITTI_SCALE)
    q = np.where(q > 65535, 0, q).astype(np.uint16)  # beyond 256 px: not representable
    name = f"{p.key}_10"
    write_png(child(_mkdir(root, "image_2"), name, "the sample key", ".png"), p.left)
    write_png(child(_mkdir(root, "image_3"), name, "the sample key", ".png"), p.right)
    write_png(child(_mkdir(root, "disp_occ_0"), name, "the sample key", ".png"), q)


def _depth_png(p: Pair, out: Path, min_conf: float) -> None:
    if p.work is None:
        raise InputError(
            "depth-png needs work folders (every view's depth): shards hold the rectified pair only",
            out,
        )
    lay = WorkLayout(p.work)
    d = child(out, p.key, "the sample key")
    d.mkdir(exist_ok=True)
    dd, cd, sd = _mkdir(d, "depth"), _mkdir(d, "conf"), _mkdir(d, "sparse")
    cams = read_json(lay.mvs_cameras)
    calib = read_json(lay.calibration)["views"]
    cam_lines, img_lines = [], []
    for i, view in enumerate(sorted(cams), 1):
        depth = read_exr(lay.depth(view))
        conf = read_exr(lay.conf(view))
        known = (depth > 0) & (conf >= min_conf)
        mm = np.rint(np.where(known, depth, 0).astype(np.float64) * DEPTH_MM)
        mm = np.where(mm > 65535, 0, mm).astype(np.uint16)  # beyond 65.535 m: unknown
        write_png(child(dd, view, "a view id", ".png"), mm)
        write_png(
            child(cd, view, "a view id", ".png"),
            np.rint(np.clip(conf, 0, 1) * 255).astype(np.uint8),
        )
        pin = camera_from_json(cams[view]).pinhole
        cam_lines.append(
            f"{i} PINHOLE {pin.width} {pin.height} {pin.fx!r} {pin.fy!r} "
            f"{colmap_pixel(pin.cx, to_colmap=True)!r} {colmap_pixel(pin.cy, to_colmap=True)!r}"
        )
        pose = Pose.from_json(calib[view]["cam_from_world"])
        q = pose.to_json()["rotation"]  # (w, x, y, z), as COLMAP's images.txt
        t = pose.t
        img_lines += [
            f"{i} {' '.join(repr(float(x)) for x in q)} {' '.join(repr(float(x)) for x in t)} {i} {view}.png",
            "",
        ]
    _write_text(
        sd / "cameras.txt",
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        + "\n".join(cam_lines)
        + "\n",
    )
    _write_text(
        sd / "images.txt",
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        + "\n".join(img_lines)
        + "\n",
    )
    _write_text(
        sd / "points3D.txt", "# 3D point list (empty: the depth maps are the dense model)\n"
    )


WRITERS = {"middlebury": _middlebury, "eth3d": _eth3d, "kitti": _kitti, "depth-png": _depth_png}


def run(
    sources: list[str | Path],
    fmt: str,
    out: str | Path,
    min_confidence: float = 0.5,
    progress: bool = True,
) -> dict:
    """Export ``sources`` (work folders, folders of them, or one shard folder) as ``fmt`` into
    ``out`` (a new or empty folder, or an earlier export). Returns ``{"format", "samples",
    "keys"}``. Bad input is :class:`InputError` before anything is written."""
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: one of {', '.join(FORMATS)}")
    if not 0 <= min_confidence <= 1 or not math.isfinite(min_confidence):
        raise InputError(f"--min-confidence {min_confidence}: must be within 0..1")
    paths = [Path(s) for s in sources]
    is_shards = len(paths) == 1 and ShardsLayout(paths[0]).index.is_file()
    if is_shards and fmt == "depth-png":
        raise InputError(
            "depth-png needs work folders (every view's depth): shards hold the rectified pair only",
            paths[0],
        )
    pairs = list(pairs_from_shards(paths[0]) if is_shards else pairs_from_works(paths))
    keys = [p.key for p in pairs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise InputError(f"capture ids exported twice: {', '.join(dup)}")
    out = claim_output_dir(Path(out), "export", "the export folder (-o)")
    for p in tqdm(pairs, desc=f"export {fmt}", unit="sample", disable=not progress):
        WRITERS[fmt](p, out, min_confidence)
    log.info("export: %d samples as %s into %s", len(pairs), fmt, out)
    return {"format": fmt, "samples": len(pairs), "keys": keys}
