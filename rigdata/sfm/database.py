"""COLMAP's database: SIFT features and exhaustive matches of every view, one camera per view
seeded with its prior intrinsics; the initial pairs; COLMAP's own log."""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from rigdata.io.capture import Capture
from rigdata.io.images import read_png, write_png
from rigdata.sfm.convert import camera_to_colmap, colmap_name, colmap_pixel

log = logging.getLogger(__name__)


class ColmapLog:
    """Collects COLMAP's own (glog) messages, written to file descriptor 2, in a log file.

    ``with log.capture(): pycolmap...`` redirects fd 2 into ``path`` (appending) for the
    block; :meth:`note` appends rigdata's own lines. The stage keeps the file as evidence
    when SfM fails. Messages at INFO level are collected only with ``verbose``.
    """

    def __init__(self, path: Path, verbose: bool = True):
        self.path = Path(path)
        self.verbose = verbose
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("")
        self.timings: dict[str, float] = {}

    def note(self, line: str) -> None:
        with open(self.path, "a") as f:
            f.write(f"[rigdata {time.strftime('%H:%M:%S')}] {line}\n")

    @contextlib.contextmanager
    def capture(self) -> Iterator[None]:
        import sys

        import pycolmap

        pycolmap.logging.minloglevel = 0 if self.verbose else 1
        pycolmap.logging.stderrthreshold = 0
        pycolmap.logging.logtostderr = True
        sys.stderr.flush()
        saved = os.dup(2)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.dup2(fd, 2)
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            os.close(fd)


def prepare_database(
    cap: Capture, cfg, tmp: Path, clog: ColmapLog
) -> tuple[Path, Path, dict[str, str]]:
    """SIFT features of every view and exhaustive matches in ``tmp/database.db``; one camera
    per view seeded with its prior intrinsics, no rigs. Returns (database, image folder,
    {COLMAP image name: view id})."""
    import pycolmap

    img_dir = tmp / "images"
    names = {}
    for v in cap.views:
        dst = img_dir / colmap_name(v)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(v.image.resolve(), dst)
        names[colmap_name(v)] = v.id
    db_path = tmp / "database.db"
    pycolmap.set_random_seed(int(cfg.seed))
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = cfg.num_threads
    ext.max_image_size = (
        cfg.max_image_size
        if cfg.max_image_size > 0
        else max(max(v.width, v.height) for v in cap.views)
    )
    ext.sift.max_num_features = cfg.max_num_features
    ext.sift.peak_threshold = cfg.sift_peak_threshold
    longest = max(max(v.width, v.height) for v in cap.views)
    ext.sift.first_octave = (
        -1 if (cfg.sift_upsample_below_px == 0 or longest < cfg.sift_upsample_below_px) else 0
    )
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_PINHOLE"
    if any(v.unknown_mask is not None for v in cap.views):
        reader.mask_path = str(_feature_masks(cap, tmp / "masks"))
    t0 = time.perf_counter()
    _register_images(db_path, cap, sorted(names))
    with clog.capture():
        pycolmap.extract_features(
            db_path,
            img_dir,
            camera_mode=pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader,
            extraction_options=ext,
            device=pycolmap.Device.cpu,
        )
    _add_frames(db_path)
    with pycolmap.Database.open(db_path) as db:
        for im in db.read_all_images():
            v = cap.view(names[im.name])
            if v.prior is not None and v.prior.is_distorted:  # the prior's own lens model
                cam = camera_to_colmap(v.prior, im.camera_id)
                cam.has_prior_focal_length = True
                db.update_camera(cam)
            elif v.prior is not None:
                cam = db.read_camera(im.camera_id)
                f = 0.5 * (v.prior.fx + v.prior.fy)
                cam.params = [
                    f,
                    colmap_pixel(v.prior.cx, to_colmap=True),
                    colmap_pixel(v.prior.cy, to_colmap=True),
                ]
                cam.has_prior_focal_length = True
                db.update_camera(cam)
    t1 = time.perf_counter()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = cfg.num_threads
    # the two-view RANSAC draws from COLMAP's PRNG, seeded from the clock unless told: a fixed
    # seed makes the matches, and so every decision downstream, the same on every run
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = int(cfg.seed)
    with clog.capture():
        pycolmap.match_exhaustive(
            db_path, matching_options=mo, verification_options=vo, device=pycolmap.Device.cpu
        )
    clog.timings = {
        "features_s": round(t1 - t0, 2),
        "matching_s": round(time.perf_counter() - t1, 2),
    }
    return db_path, img_dir, names


def _feature_masks(cap: Capture, out: Path) -> Path:
    """COLMAP's feature masks (``ImageReaderOptions.mask_path``: ``<image name>.png``, no
    features where 0) from the views' unknown masks (non-zero = unknown): a glass pane's or a
    mirror's features would be matched at the depth of what shows through or in it. A view
    without a mask gets an all-open one (COLMAP reads a mask for every image once a mask
    folder is named)."""
    for v in cap.views:
        dst = out / f"{colmap_name(v)}.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        if v.unknown_mask is None:
            keep = np.full((v.height, v.width), 255, np.uint8)
        else:
            keep = np.where(read_png(v.unknown_mask, expect=(v.width, v.height)) > 0, 0, 255)
        write_png(dst, keep.astype(np.uint8))
    return out


def _register_images(db_path: Path, cap: Capture, names: list[str]) -> None:
    """Every view's camera and image written before the extraction, in the order of
    ``names``, so that image and camera ids do not depend on which of COLMAP's extraction
    threads finishes first (they did: the ids, and with them the mapper's choices, changed
    from run to run). The camera is the one COLMAP would create (SIMPLE_PINHOLE, focal 1.2 x
    the longer side); the priors replace it after the extraction."""
    import pycolmap

    by_name = {colmap_name(v): v for v in cap.views}
    with pycolmap.Database.open(db_path) as db:
        for n in names:
            v = by_name[n]
            cam = pycolmap.Camera.create(
                0,
                pycolmap.CameraModelId.SIMPLE_PINHOLE,
                1.2 * max(v.width, v.height),
                v.width,
                v.height,
            )
            db.write_image(pycolmap.Image(name=n, camera_id=db.write_camera(cam)))


def _add_frames(db_path: Path) -> None:
    """One frame per image in the trivial rig of its camera, as COLMAP's extractor writes for
    the images it creates itself (it leaves images that were already there without one)."""
    import pycolmap

    with pycolmap.Database.open(db_path) as db:
        rig_of = {r.ref_sensor_id.id: r.rig_id for r in db.read_all_rigs()}
        for im in sorted(db.read_all_images(), key=lambda im: im.image_id):
            if im.has_frame_id():
                continue
            if im.camera_id not in rig_of:
                rig = pycolmap.Rig()
                rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, im.camera_id))
                rig_of[im.camera_id] = db.write_rig(rig)
            frame = pycolmap.Frame()
            frame.rig_id = rig_of[im.camera_id]
            frame.add_data_id(im.data_id)
            im.frame_id = db.write_frame(frame)
            db.update_image(im)


def camera_id_of(db_path: Path, names: dict[str, str], view_id: str) -> int | None:
    import pycolmap

    with pycolmap.Database.open(db_path) as db:
        return next(
            (im.camera_id for im in db.read_all_images() if names[im.name] == view_id), None
        )


def init_pairs(db_path: Path, cap: Capture, names: dict[str, str]) -> list[tuple[int, int]]:
    """Candidate initial pairs: wide views of different phones (a phone's own wide<->tele
    baseline of 1-2 cm is too short to start from), most two-view inliers first."""
    import pycolmap

    with pycolmap.Database.open(db_path) as db:
        ids = {names[im.name]: im.image_id for im in db.read_all_images()}
        wides = [v for v in cap.views if v.camera == "wide"]
        pairs = []
        for i, a in enumerate(wides):
            for b in wides[i + 1 :]:
                if a.phone == b.phone:
                    continue
                ia, ib = ids[a.id], ids[b.id]
                try:
                    n = db.read_two_view_geometry(ia, ib).inlier_matches.shape[0]
                except Exception:  # no geometry stored for the pair
                    n = 0
                pairs.append((n, ia, ib))
    return [(a, b) for n, a, b in sorted(pairs, reverse=True) if n > 0]
