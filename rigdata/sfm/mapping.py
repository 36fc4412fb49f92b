"""COLMAP's incremental mapping of one attempt, retriangulation, its bundle adjustment, and the
per-image reprojection errors."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from rigdata.sfm.database import ColmapLog

log = logging.getLogger(__name__)


def map_once(
    db_path: Path,
    cfg,
    seed: int,
    init: tuple[int, int] | None,
    ref_cam: int | None,
    max_seconds: float,
    clog: ColmapLog,
):
    """One incremental mapping attempt (no rigs). Returns the reconstruction, or None."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.mapper_threads
    opts.random_seed = seed
    opts.multiple_models = False
    opts.max_runtime_seconds = max(1, int(max_seconds))
    opts.ba_refine_focal_length = cfg.refine_focal_length and cfg.refine_intrinsics_while_mapping
    opts.ba_refine_principal_point = (
        cfg.refine_principal_point and cfg.refine_intrinsics_while_mapping
    )
    # lens distortion is held at the prior while the model grows, as the other intrinsics
    opts.ba_refine_extra_params = cfg.refine_distortion and cfg.refine_intrinsics_while_mapping
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
    opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
    opts.init_num_trials = cfg.init_num_trials
    if ref_cam is not None:
        opts.constant_cameras = {ref_cam}
    if init is not None:  # a given pair is not relaxed by COLMAP: accept small angles
        opts.init_image_id1, opts.init_image_id2 = int(init[0]), int(init[1])
        opts.mapper.init_min_tri_angle = min(2.0, cfg.init_min_tri_angle)
    mgr = pycolmap.ReconstructionManager()
    with clog.capture(), pycolmap.Database.open(db_path) as db:
        pycolmap.IncrementalPipeline(opts, db, mgr).run()
    if mgr.size() == 0:
        return None
    return mgr.get(0)


def retriangulate(rec, db_path: Path, img_dir: Path, tmp: Path, cfg, clog: ColmapLog):
    """Triangulate every match again with the poses and intrinsics held (COLMAP's point
    triangulator, which adjusts the points only). Run once the rig is imposed: the rig-free
    mapper leaves tracks out (e.g. those it could not triangulate from a poorly posed tele),
    and on small captures too few tracks left 1-6 mm centre errors. Returns the new model."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.mapper_threads
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    out = tmp / "retriangulated"
    out.mkdir(exist_ok=True)
    with clog.capture():
        return pycolmap.triangulate_points(
            rec, db_path, img_dir, out, clear_points=True, options=opts, refine_intrinsics=False
        )


def colmap_adjust(rec, cfg, ref_cam: int | None, clog: ColmapLog) -> None:
    """pycolmap's own bundle adjustment (soft-L1, intrinsics free): ``final_adjustment = "colmap"``."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = cfg.refine_focal_length
    ba.refine_principal_point = cfg.refine_principal_point
    ba.refine_extra_params = cfg.refine_distortion
    ba.refine_sensor_from_rig = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    conf = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        conf.add_image(iid)
    if ref_cam is not None and rec.exists_camera(ref_cam):
        conf.set_constant_cam_intrinsics(ref_cam)
    with clog.capture():
        pycolmap.create_default_bundle_adjuster(ba, conf, rec).solve()


def image_errors(rec, motion=None, readouts: dict[int, float] | None = None):
    """Per registered image: (mean reprojection error px, number of observations).

    With ``motion`` (omega rad/s, u m/s, world) and ``readouts`` (image id -> readout s) the
    views are rolling-shutter cameras posed at their middle rows (the rig adjustment's model,
    :mod:`rigdata.geometry.rig_ba`): the keypoint in row ``y`` sees ``X - tau (omega x X + u)``,
    ``tau = T (y / H - 1/2)`` (COLMAP's pixel centres at half integers)."""
    out = {}
    rolling = motion is not None and readouts is not None
    if rolling:
        w, u = np.asarray(motion[:3], float), np.asarray(motion[3:], float)
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        cam = rec.camera(im.camera_id)
        errs = []
        T = readouts.get(iid) if rolling else None
        for p2 in im.points2D:
            if p2.has_point3D():
                X = rec.point3D(p2.point3D_id).xyz
                if T:
                    tau = T * (float(p2.xy[1]) / cam.height - 0.5)
                    X = X - tau * (np.cross(w, X) + u)
                uv = cam.img_from_cam(im.cam_from_world() * X)
                if uv is None:  # pycolmap 4 returns None for a point behind the camera
                    errs.append(float("inf"))
                    continue
                errs.append(np.linalg.norm(np.asarray(uv, float) - np.asarray(p2.xy, float)))
        out[iid] = (float(np.mean(errs)) if errs else float("inf"), len(errs))
    return out
