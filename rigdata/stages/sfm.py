"""``rigdata sfm``: metric rig poses and intrinsics with pycolmap (or a given calibration).

Pipeline (pycolmap >= 3.12 / 4.x API):

1. SIFT extraction on the CPU, one camera per view, seeded with the manifest's
   prior intrinsics (``has_prior_focal_length``).
2. Each phone is a COLMAP rig of two sensors (wide = reference sensor, tele
   with the manifest's prior ``cam_from_rig``), one frame per phone
   (``RigConfig`` + ``apply_rig_config``).
3. Exhaustive matching, then incremental mapping. ``sensor_from_rig`` is held
   constant: the known metric wide<->tele offset fixes the scale, so the model is
   metric. Focal lengths and principal points are refined while the model grows,
   except the centre wide camera's.
4. A final bundle adjustment of the whole rig with Gaussian priors on every
   camera's focal length and principal point (``final_adjustment = "priors"``,
   :mod:`rigdata.geometry.rig_ba`; pycolmap's adjuster has no prior term). With five
   near-parallel phones the principal point trades against rotation and the focal
   length against depth; unconstrained, bundle adjustment slid 20-60 px along that
   valley on simulated captures. ``final_adjustment = "colmap"`` runs pycolmap's
   adjuster (soft-L1, intrinsics free) instead.
5. Checks. Mapping is retried with other seeds and initial pairs when a solution
   fails one (views not registered, high reprojection error, a focal length or
   principal point far from its prior, degenerate poses); if none passes, the
   stage fails naming the views.

Without any prior ``cam_from_rig`` the phones are solved as independent cameras
and the scale is arbitrary: the calibration is written with
``stats.metric = false`` and a warning.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from rigdata.errors import InputError, StageError
from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.io.capture import Capture, load_capture
from rigdata.io.images import write_png
from rigdata.io.jsonio import read_json, validate_or_raise, write_json
from rigdata.stages.common import StageWriter, cached_record

__all__ = ["FinalAdjustment", "SfmConfig", "SfmResult", "run", "capture_inputs", "load_calibration"]

log = logging.getLogger(__name__)
STAGE = "sfm"


class FinalAdjustment(StrEnum):
    """The bundle adjustment after mapping."""

    PRIORS = "priors"  # rigdata's rig adjustment with Gaussian priors on the intrinsics
    COLMAP = "colmap"  # pycolmap's: intrinsics free (or constant), no prior term


@dataclass(frozen=True, kw_only=True)
class SfmConfig:
    """SfM settings (``[sfm]`` in a pipeline file)."""

    max_num_features: int = 8192
    max_image_size: int = -1  # -1: full resolution
    # SIFT's difference-of-Gaussians contrast threshold. COLMAP's default 0.0067 (0.02 / 3)
    # found 2000 features a view on a low-contrast paper capture (seed 2: 700 tracks);
    # 0.004 finds 5000-9000 (3200 tracks) and met the accuracy targets on all three seeds
    sift_peak_threshold: float = 0.004
    use_rig: bool = True
    refine_focal_length: bool = True
    refine_principal_point: bool = True
    min_registered: int = 0  # views that must be registered; 0 = all of them
    max_mean_reproj_error: float = 1.0  # px
    max_image_reproj_error: float = 2.0  # px, per view
    min_image_observations: int = 40
    max_focal_deviation: float = 0.05  # relative to the prior; beyond = degenerate
    # principal point moved farther from its prior than this angle of view (px / focal) =
    # degenerate: on a near-parallel rig it trades against rotation. Measured: good
    # solutions <= 0.51 deg (small preset) / 0.11 deg (paper); degenerate ones >= 1.0 deg (worst view)
    max_principal_point_deviation_deg: float = 0.75
    max_rig_extent_m: float = 5.0  # camera centres farther apart than this = degenerate
    max_median_point_depth_m: float = 1000.0  # sparse points farther than this = degenerate
    attempts: int = 8  # pycolmap 4.2 fails some attempts ("Rig with ID N does not exist"), others degenerate
    max_attempt_seconds: float = 120.0  # a mapping attempt that runs longer is abandoned
    init_min_tri_angle: float = 4.0  # deg; COLMAP's 16 is too strict for a 10-30 cm rig
    init_min_num_inliers: int = 100
    seed: int = 0
    num_threads: int = 2
    # a calibration file inside each capture (path relative to it) of a rig calibrated
    # beforehand: used instead of solving, like --calibration; "" = solve
    calibration_file: str = ""
    refine_intrinsics_while_mapping: bool = True  # False: priors held until the final bundle adjustment
    final_adjustment: FinalAdjustment = FinalAdjustment.PRIORS
    # the priors' standard deviations (final_adjustment = "priors"): focal relative, principal
    # point in pixels; 0 = no prior on that parameter. Looser than a factory calibration on purpose
    prior_focal_sigma: float = 0.01
    prior_principal_point_sigma_px: float = 4.0
    loss_scale_px: float = 0.3  # soft-L1 scale of the reprojection residuals (px); 1.0 left 2-3 mm centre errors on seeds 3, 4
    filter_max_reproj_error_px: float = 2.0  # after the adjustment, points reprojecting worse are dropped
    ba_max_iterations: int = 50


@dataclass(frozen=True)
class SfmResult:
    work: Path
    calibration: Path
    model_dir: Path
    stats: dict = field(default_factory=dict)
    reused: bool = False


def capture_inputs(cap: Capture) -> dict[str, Path]:
    """The capture files a stage depends on: manifest and RGB images."""
    d = {"capture/capture.json": cap.manifest_path}
    for v in cap.views:
        d[f"capture/{v.image.relative_to(cap.root).as_posix()}"] = v.image
    return d


def load_calibration(path: str | Path, cap: Capture | None = None) -> dict[str, tuple[PinholeCamera, Pose]]:
    """Read and check a calibration file; returns ``{view_id: (camera, cam_from_world)}``.

    Raises :class:`InputError` on schema violations, NaNs, or views of ``cap`` it lacks.
    """
    doc = read_json(path)
    validate_or_raise(doc, "calibration", path)
    out = {}
    for vid, d in doc["views"].items():
        q = np.asarray(d["cam_from_world"]["rotation"], float)
        if abs(np.linalg.norm(q) - 1) > 1e-3:
            raise InputError(f"view {vid}: rotation quaternion has norm {np.linalg.norm(q):.4f}", path)
        cam = PinholeCamera.from_json(d["intrinsics"])
        if cam.fx <= 0 or cam.fy <= 0:
            raise InputError(f"view {vid}: focal length must be positive", path)
        out[vid] = (cam, Pose.from_json(d["cam_from_world"]))
    if cap is not None:
        missing = [v.id for v in cap.views if v.id not in out]
        if missing:
            raise InputError(f"no calibration for views {', '.join(missing)}", path)
        for v in cap.views:
            c = out[v.id][0]
            if (c.width, c.height) != (v.width, v.height):
                raise InputError(f"view {v.id}: calibration is for {c.width}x{c.height}, the image is {v.width}x{v.height}", path)
    return out


def _colmap_name(v) -> str:
    """COLMAP image name: ``<phone>/<role>/frame.png``. COLMAP groups a rig's frames by the
    name after the sensor prefix, so both cameras of a phone must share ``frame.png``."""
    return f"{v.phone}/{v.camera}/frame.png"


def _rigid(pose: Pose):
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), np.asarray(pose.t, float))


def _pose(rigid) -> Pose:
    return Pose(np.asarray(rigid.rotation.matrix()), np.asarray(rigid.translation, float))


def _colmap_logging() -> None:
    """COLMAP's own (glog) messages only at debug level; errors always."""
    import pycolmap

    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 2
    pycolmap.logging.stderrthreshold = 0 if log.isEnabledFor(logging.DEBUG) else 2


def _prepare_database(cap: Capture, cfg: SfmConfig, tmp: Path) -> tuple[Path, Path, dict[str, str], bool]:
    import pycolmap

    _colmap_logging()

    img_dir = tmp / "images"
    names = {}
    for v in cap.views:
        dst = img_dir / _colmap_name(v)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(v.image.resolve(), dst)
        names[_colmap_name(v)] = v.id
    db_path = tmp / "database.db"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = cfg.num_threads
    ext.max_image_size = cfg.max_image_size if cfg.max_image_size > 0 else max(max(v.width, v.height) for v in cap.views)
    ext.sift.max_num_features = cfg.max_num_features
    ext.sift.peak_threshold = cfg.sift_peak_threshold
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_PINHOLE"
    pycolmap.extract_features(db_path, img_dir, camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        for im in db.read_all_images():
            v = cap.view(names[im.name])
            if v.prior is not None:
                cam = db.read_camera(im.camera_id)
                f = 0.5 * (v.prior.fx + v.prior.fy)
                cam.params = [f, v.prior.cx + 0.5, v.prior.cy + 0.5]  # COLMAP: corner at (0, 0)
                cam.has_prior_focal_length = True
                db.update_camera(cam)
        use_rig = False
        if cfg.use_rig:
            configs = []
            for phone, roles in cap.cam_from_rig.items():
                wide, tele = cap.phone_view(phone, "wide"), cap.phone_view(phone, "tele")
                if wide is None or tele is None or "tele" not in roles:
                    continue
                tele_from_wide = roles["tele"] @ roles.get("wide", Pose.identity()).inverse()
                configs.append(pycolmap.RigConfig(cameras=[
                    pycolmap.RigConfigCamera(ref_sensor=True, image_prefix=f"{phone}/wide/"),
                    pycolmap.RigConfigCamera(image_prefix=f"{phone}/tele/", cam_from_rig=_rigid(tele_from_wide)),
                ]))
            if configs:
                db.clear_frames()
                db.clear_rigs()
                pycolmap.apply_rig_config(configs, db)
                use_rig = True
    finally:
        db.close()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = cfg.num_threads
    pycolmap.match_exhaustive(db_path, matching_options=mo, device=pycolmap.Device.cpu)
    return db_path, img_dir, names, use_rig


def _init_pairs(db_path: Path, cap: Capture, names: dict[str, str]) -> list[tuple[int, int]]:
    """Candidate initial pairs: wide views of different phones, most inliers first."""
    import pycolmap

    db = pycolmap.Database.open(db_path)
    try:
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
                except Exception:
                    n = 0
                pairs.append((n, ia, ib))
    finally:
        db.close()
    return [(a, b) for n, a, b in sorted(pairs, reverse=True) if n > 0]


def _map_once(db_path: Path, cfg: SfmConfig, seed: int, init: tuple[int, int] | None, ref_cam: int | None):
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = cfg.num_threads
    opts.random_seed = seed
    opts.multiple_models = False
    opts.max_runtime_seconds = int(cfg.max_attempt_seconds)
    opts.ba_refine_sensor_from_rig = False
    # refine_intrinsics_while_mapping = false holds the intrinsics at their priors while the
    # model grows and refines them only in the final bundle adjustment below (measured on
    # paper captures: not better; see the README)
    opts.ba_refine_focal_length = cfg.refine_focal_length and cfg.refine_intrinsics_while_mapping
    opts.ba_refine_principal_point = cfg.refine_principal_point and cfg.refine_intrinsics_while_mapping
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
    opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
    if ref_cam is not None:
        opts.constant_cameras = {ref_cam}
    if init is not None:  # a given pair is not relaxed by COLMAP: accept small angles
        opts.init_image_id1, opts.init_image_id2 = int(init[0]), int(init[1])
        opts.mapper.init_min_tri_angle = min(2.0, cfg.init_min_tri_angle)
    mgr = pycolmap.ReconstructionManager()
    db = pycolmap.Database.open(db_path)
    try:
        pycolmap.IncrementalPipeline(opts, db, mgr).run()
    finally:
        db.close()
    if mgr.size() == 0:
        return None
    rec = mgr.get(0)
    if cfg.final_adjustment != FinalAdjustment.COLMAP:
        return rec  # the caller runs the adjustment with priors
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = cfg.refine_focal_length
    ba.refine_principal_point = cfg.refine_principal_point
    ba.refine_sensor_from_rig = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    conf = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        conf.add_image(iid)
    if ref_cam is not None and rec.exists_camera(ref_cam):
        conf.set_constant_cam_intrinsics(ref_cam)
    pycolmap.create_default_bundle_adjuster(ba, conf, rec).solve()
    return rec


def _ba_problem(rec, cap: Capture, names: dict[str, str], use_rig: bool):
    """The reconstruction as a :class:`RigBAProblem` in our pixel convention (centres at
    integers). With ``use_rig`` a phone's cameras share one pose (its wide's) and the prior
    ``cam_from_rig``; without, every view is posed on its own. Returns (problem, view ids,
    image ids by view, point3D ids)."""
    from rigdata.geometry.rig_ba import RigBAProblem

    views = _views_from_rec(rec, names)
    iids = {names[rec.image(i).name]: i for i in rec.reg_image_ids()}
    vids = [v.id for v in cap.views if v.id in views]
    group = {v: (cap.view(v).phone if use_rig else v) for v in vids}
    groups = sorted(set(group.values()))
    cfr = [_tele_from_wide(cap, cap.view(v)) if use_rig else Pose.identity() for v in vids]
    rig: dict[str, Pose] = {}
    for i, v in enumerate(vids):  # rig_from_world: the wide's pose, else from the tele's
        if cap.view(v).camera == "wide" or group[v] not in rig:
            rig[group[v]] = cfr[i].inverse() @ views[v][1]
    pids = sorted(rec.point3D_ids())
    pindex = {pid: j for j, pid in enumerate(pids)}
    oc, op, ouv = [], [], []
    for i, v in enumerate(vids):
        for p2 in rec.image(iids[v]).points2D:
            if p2.has_point3D():
                oc.append(i)
                op.append(pindex[p2.point3D_id])
                ouv.append(np.asarray(p2.xy, float) - 0.5)
    prior = np.array([[v.prior.fx, v.prior.cx, v.prior.cy] if v.prior is not None else [np.nan] * 3
                      for v in map(cap.view, vids)], float)
    centre = cap.phone_view(cap.center_phone, "wide")
    fixed = group[centre.id] if centre is not None and centre.id in group else groups[0]
    prob = RigBAProblem(
        obs_cam=np.asarray(oc, int), obs_point=np.asarray(op, int), obs_uv=np.asarray(ouv, float).reshape(-1, 2),
        cam_phone=np.array([groups.index(group[v]) for v in vids]),
        cam_from_rig_R=np.array([c.R for c in cfr]), cam_from_rig_t=np.array([c.t for c in cfr]),
        rig_R=np.array([rig[g].R for g in groups]), rig_t=np.array([rig[g].t for g in groups]),
        intr=np.array([[views[v][0].fx, views[v][0].cx, views[v][0].cy] for v in vids], float),
        prior=prior, points=np.array([rec.point3D(pid).xyz for pid in pids], float).reshape(-1, 3),
        fixed_phone=groups.index(fixed),
    )
    return prob, vids, iids, pids


def _tele_from_wide(cap: Capture, v) -> Pose:
    """The prior ``cam_from_rig`` of view ``v`` with the phone's wide as the rig frame."""
    roles = cap.cam_from_rig.get(v.phone, {})
    if v.camera == "wide" or v.camera not in roles:
        return Pose.identity()
    return roles[v.camera] @ roles.get("wide", Pose.identity()).inverse()


def _refine_with_priors(rec, cap: Capture, cfg: SfmConfig, names: dict[str, str], use_rig: bool) -> dict:
    """Final bundle adjustment with priors on the intrinsics (see
    :mod:`rigdata.geometry.rig_ba`), written back into ``rec``. Returns its stats."""
    import time

    from rigdata.geometry.rig_ba import rig_bundle_adjust

    t0 = time.perf_counter()
    iterations, removed, res = 0, 0, None
    for _ in range(3):  # adjust; drop points that still reproject badly (or behind a camera); again
        prob, vids, iids, pids = _ba_problem(rec, cap, names, use_rig)
        res = rig_bundle_adjust(prob, focal_sigma=cfg.prior_focal_sigma, principal_point_sigma_px=cfg.prior_principal_point_sigma_px,
                                refine_focal=cfg.refine_focal_length, refine_principal_point=cfg.refine_principal_point,
                                loss_scale_px=cfg.loss_scale_px, max_iterations=cfg.ba_max_iterations)
        iterations += res.iterations
        for i, v in enumerate(vids):
            im = rec.image(iids[v])
            cam = rec.camera(im.camera_id)
            f, cx, cy = res.intr[i]
            cam.params = [f, cx + 0.5, cy + 0.5] if cam.model_name == "SIMPLE_PINHOLE" else [f, f, cx + 0.5, cy + 0.5]
            g = int(prob.cam_phone[i])  # the frame's reference sensor is the phone's wide = the rig frame
            rec.frame(im.frame_id).rig_from_world = _rigid(Pose(res.rig_R[g], res.rig_t[g]))
        for j, pid in enumerate(pids):
            rec.point3D(pid).xyz = res.points[j]
        bad = np.unique(prob.obs_point[~(res.residuals_px <= cfg.filter_max_reproj_error_px)])
        for j in bad:
            rec.delete_point3D(pids[j])
        removed += len(bad)
        if len(bad) == 0 or rec.num_points3D() == 0:
            break
    rec.update_point_3d_errors()
    dt = time.perf_counter() - t0
    log.info("sfm: prior bundle adjustment: %d iterations, %.1f s, %d points dropped (> %.1f px), %s", iterations, dt,
             removed, cfg.filter_max_reproj_error_px, res.message)
    return {"bundle_adjustment": "rig, with priors on the intrinsics", "ba_iterations": iterations,
            "ba_seconds": round(dt, 2), "ba_message": res.message, "ba_points_dropped": int(removed)}


def _image_errors(rec) -> dict[int, tuple[float, int]]:
    """Per registered image: (mean reprojection error px, number of observations)."""
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        cam = rec.camera(im.camera_id)
        errs = []
        for p2 in im.points2D:
            if p2.has_point3D():
                X = rec.point3D(p2.point3D_id).xyz
                uv = cam.img_from_cam(im.cam_from_world() * X)
                if uv is None:  # pycolmap 4 returns None for a point behind the camera
                    errs.append(float("inf"))
                    continue
                errs.append(np.linalg.norm(np.asarray(uv, float) - np.asarray(p2.xy, float)))
        out[iid] = (float(np.mean(errs)) if errs else float("inf"), len(errs))
    return out


def _check(rec, cap: Capture, cfg: SfmConfig, names: dict[str, str]) -> tuple[list[str], dict]:
    """Problems of a reconstruction (empty = acceptable) and its stats."""
    problems = []
    by_name = {rec.image(i).name: i for i in rec.reg_image_ids()}
    reg = [names[n] for n in by_name]
    unreg = [v.id for v in cap.views if v.id not in reg]
    need = cfg.min_registered or len(cap.views)
    if len(reg) < need:
        problems.append(f"registered {len(reg)} of {len(cap.views)} views (need {need}); not registered: {', '.join(unreg)}")
    errs = _image_errors(rec)
    mean_err = float(rec.compute_mean_reprojection_error())
    if not np.isfinite(mean_err) or mean_err > cfg.max_mean_reproj_error:
        problems.append(f"mean reprojection error {mean_err:.2f} px > {cfg.max_mean_reproj_error}")
    for n, iid in by_name.items():
        e, nobs = errs[iid]
        vid = names[n]
        if nobs < cfg.min_image_observations:
            problems.append(f"view {vid}: only {nobs} observations")
        elif e > cfg.max_image_reproj_error:
            problems.append(f"view {vid}: reprojection error {e:.2f} px > {cfg.max_image_reproj_error}")
        v = cap.view(vid)
        cam = rec.camera(rec.image(iid).camera_id)
        pose = _pose(rec.image(iid).cam_from_world())
        if not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t)) and np.all(np.isfinite(cam.params))):
            problems.append(f"view {vid}: non-finite pose or intrinsics")
        if v.prior is not None:
            dev = cam.params[0] / (0.5 * (v.prior.fx + v.prior.fy)) - 1
            if abs(dev) > cfg.max_focal_deviation:
                problems.append(f"view {vid}: focal length {100 * dev:+.1f}% from its prior (degenerate solution)")
            dpp = float(np.hypot(cam.params[1] - (v.prior.cx + 0.5), cam.params[2] - (v.prior.cy + 0.5)))
            ang = float(np.degrees(np.arctan2(dpp, 0.5 * (v.prior.fx + v.prior.fy))))
            if cfg.max_principal_point_deviation_deg > 0 and ang > cfg.max_principal_point_deviation_deg:
                problems.append(f"view {vid}: principal point moved {dpp:.1f} px ({ang:.2f} deg) from its prior "
                                "(rotation/principal-point ambiguity: degenerate solution)")
    centres = np.array([_pose(rec.image(i).cam_from_world()).center for i in by_name.values()])
    if len(centres) >= 2:
        spread = float(np.max(np.linalg.norm(centres - centres.mean(0), axis=1)))
        if not np.isfinite(spread) or spread < 1e-6:
            problems.append("degenerate poses: all camera centres coincide")
        elif spread > cfg.max_rig_extent_m:
            problems.append(f"degenerate poses: camera centres {spread:.1f} m apart (> {cfg.max_rig_extent_m} m)")
    if rec.num_points3D():
        ref = _pose(rec.image(next(iter(by_name.values()))).cam_from_world())
        depth = float(np.median(ref.apply(np.array([p.xyz for p in rec.points3D.values()]))[:, 2]))
        if not np.isfinite(depth) or depth > cfg.max_median_point_depth_m:
            problems.append(f"degenerate scale: median sparse point depth {depth:.0f} m")
    stats = {
        "registered_views": len(reg),
        "views": len(cap.views),
        "unregistered": unreg,
        "mean_reprojection_error_px": mean_err,
        "num_tracks": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "per_view_reprojection_error_px": {names[n]: errs[i][0] for n, i in by_name.items()},
    }
    return problems, stats


def _calibration_doc(cap: Capture, views: dict[str, tuple[PinholeCamera, Pose]], source: str, stats: dict | None = None) -> dict:
    cfr: dict[str, dict] = {}
    for phone in sorted({v.phone for v in cap.views}):
        wide = cap.phone_view(phone, "wide")
        for role in ("wide", "tele"):
            v = cap.phone_view(phone, role)
            if v is None or v.id not in views:
                continue
            if wide is not None and wide.id in views:
                rel = views[v.id][1] @ views[wide.id][1].inverse()
            else:
                rel = Pose.identity()
            cfr.setdefault(phone, {})[role] = rel.to_json()
    doc = {
        "schema_version": "1.0",
        "capture_id": cap.capture_id,
        "source": source,
        "views": {
            v.id: {"phone": v.phone, "camera": v.camera, "intrinsics": views[v.id][0].to_json(),
                   "cam_from_world": views[v.id][1].to_json()}
            for v in cap.views if v.id in views
        },
        "rig": {"cam_from_rig": cfr},
    }
    if stats:
        doc["stats"] = stats
    return doc


def _views_from_rec(rec, names: dict[str, str]) -> dict[str, tuple[PinholeCamera, Pose]]:
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        c = rec.camera(im.camera_id)
        if c.model_name == "SIMPLE_PINHOLE":
            f, cx, cy = c.params
            fx = fy = f
        else:
            fx, fy, cx, cy = c.params[:4]
        cam = PinholeCamera(c.width, c.height, float(fx), float(fy), float(cx) - 0.5, float(cy) - 0.5)
        out[names[im.name]] = (cam, _pose(im.cam_from_world()))
    return out


def _write_model_from_calibration(cap: Capture, views: dict[str, tuple[PinholeCamera, Pose]], out: Path) -> None:
    """A COLMAP model (cameras + posed images, no points) for a given calibration."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i, v in enumerate(cap.views, start=1):
        cam, pose = views[v.id]
        c = pycolmap.Camera.create_from_model_name(i, "PINHOLE", cam.fx, cam.width, cam.height)
        c.params = [cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5]
        rec.add_camera_with_trivial_rig(c)
        im = pycolmap.Image(image_id=i, name=_colmap_name(v), camera_id=i)
        rec.add_image_with_trivial_frame(im, _rigid(pose))
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))


def run(config: SfmConfig, capture_dir: str | Path, work: str | Path, calibration: str | Path | None = None,
        force: bool = False) -> SfmResult:
    """Solve (or import) the capture's calibration into ``WORK/sfm``."""
    cap = load_capture(capture_dir)
    work = Path(work)
    inputs = capture_inputs(cap)
    if calibration is None and config.calibration_file:
        calibration = cap.root / config.calibration_file
        if not calibration.is_file():
            raise InputError(f"sfm.calibration_file = {config.calibration_file!r}: no such file in the capture", calibration)
    cfg_key = {"sfm": config, "calibration": None if calibration is None else "given"}
    if calibration is not None:
        calib_views = load_calibration(calibration, cap)  # validate before any work
        inputs["calibration"] = Path(calibration)
    if not force and (rec := cached_record(work, STAGE, cfg_key, inputs)):
        log.info("sfm: %s is up to date, skipping", work / STAGE)
        return SfmResult(work, work / STAGE / "calibration.json", work / STAGE / "model", rec["stats"], reused=True)

    with StageWriter(work, STAGE, cfg_key, inputs, cap.capture_id) as w:
        if calibration is not None:
            stats = {"source": "given calibration", "registered_views": len(cap.views), "views": len(cap.views),
                     "metric": True, "scale_source": "given calibration"}
            _write_model_from_calibration(cap, calib_views, w.dir / "model")
            views = calib_views
            source = "user"
        else:
            views, stats = _solve(cap, config, w.dir)
            source = "sfm"
        write_json(w.dir / "calibration.json", _calibration_doc(cap, views, source, stats))
        write_png(w.dir / "preview.png", _preview(cap, views, w.dir / "model"))
        rec = w.commit(stats | {"capture_dir": str(cap.root.resolve())})
    log.info("sfm: %d/%d views registered, mean reprojection error %s px, %s tracks",
             stats.get("registered_views"), stats.get("views"), _fmt(stats.get("mean_reprojection_error_px")),
             stats.get("num_tracks", "n/a"))
    return SfmResult(work, work / STAGE / "calibration.json", work / STAGE / "model", rec["stats"])


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _solve(cap: Capture, cfg: SfmConfig, out: Path) -> tuple[dict, dict]:
    tmp = out / "colmap"
    tmp.mkdir()
    db_path, img_dir, names, use_rig = _prepare_database(cap, cfg, tmp)
    ref_cam = None
    centre = cap.phone_view(cap.center_phone, "wide")
    if centre is not None and centre.prior is not None:
        import pycolmap

        db = pycolmap.Database.open(db_path)
        try:
            ref_cam = next(im.camera_id for im in db.read_all_images() if names[im.name] == centre.id)
        finally:
            db.close()
    pairs = _init_pairs(db_path, cap, names)
    inits: list = [p for i in range(cfg.attempts) for p in (None, pairs[i] if i < len(pairs) else None)]
    best = None
    attempts = []
    for k in range(cfg.attempts):
        init = inits[k]
        try:
            rec = _map_once(db_path, cfg, cfg.seed + k, init, ref_cam)
        except (IndexError, RuntimeError, ValueError) as e:  # pycolmap raises these on failure
            attempts.append(f"attempt {k + 1}: mapping failed ({e})")
            continue
        if rec is None:
            attempts.append(f"attempt {k + 1}: no model (no initial pair found)")
            continue
        ba_stats = {}
        if cfg.final_adjustment == FinalAdjustment.PRIORS and rec.num_reg_images() >= 2:
            ba_stats = _refine_with_priors(rec, cap, cfg, names, use_rig)
        problems, stats = _check(rec, cap, cfg, names)
        stats |= ba_stats
        attempts.append(f"attempt {k + 1}: " + ("ok" if not problems else "; ".join(problems)))
        log.info("sfm %s", attempts[-1])
        if best is None or (len(problems), stats["mean_reprojection_error_px"]) < (len(best[1]), best[2]["mean_reprojection_error_px"]):
            best = (rec, problems, stats)
        if not problems:
            break
    if best is None or best[1]:
        raise StageError("SfM failed:\n  " + "\n  ".join(attempts), cap.root)
    rec, _, stats = best
    stats.update(
        metric=use_rig,
        scale_source="prior wide<->tele cam_from_rig (held constant in bundle adjustment)" if use_rig
        else "none: no prior cam_from_rig, scale is arbitrary",
        reference_camera=centre.id if ref_cam is not None else None,
        attempts=attempts,
    )
    if not use_rig:
        log.warning("sfm: no prior cam_from_rig in the manifest: poses are NOT metric")
    (out / "model").mkdir()
    rec.write(str(out / "model"))
    shutil.rmtree(tmp)
    return _views_from_rec(rec, names), stats


def _preview(cap: Capture, views: dict[str, tuple[PinholeCamera, Pose]], model_dir: Path) -> np.ndarray:
    """Left: camera layout seen from the front (x-y, mm) with viewing directions; right: the
    sparse points from above (x-z). RGB uint8."""
    import cv2
    import pycolmap

    from rigdata.viz.previews import titled

    S = 520
    front = np.full((S, S, 3), 255, np.uint8)
    top = np.full((S, S, 3), 255, np.uint8)
    ref = views[cap.phone_view(cap.center_phone, "wide").id][1] if cap.phone_view(cap.center_phone, "wide") else Pose.identity()
    cs = {vid: ref.apply(p.center[None])[0] for vid, (_, p) in views.items()}
    ext = max(0.05, max(np.abs(c[:2]).max() for c in cs.values()) * 1.3)
    for vid, c in cs.items():
        u, v = int(S / 2 + c[0] / ext * S / 2), int(S / 2 + c[1] / ext * S / 2)
        col = (200, 40, 40) if vid.endswith("wide") else (40, 90, 200)
        cv2.circle(front, (u, v), 6, col, -1)
        cv2.putText(front, vid, (u + 8, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(front, f"camera centres, front view (+-{ext * 1000:.0f} mm)", (8, S - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
        pts = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else np.zeros((0, 3))
    except Exception:
        pts = np.zeros((0, 3))
    if len(pts):
        P = ref.apply(pts)
        zmax = float(np.percentile(P[:, 2], 95)) * 1.1 or 1.0
        xs = (S / 2 + P[:, 0] / zmax * S / 2).astype(int)
        zs = (S - 10 - P[:, 2] / zmax * (S - 20)).astype(int)
        ok = (xs >= 0) & (xs < S) & (zs >= 0) & (zs < S)
        top[zs[ok], xs[ok]] = (30, 30, 30)
        cv2.putText(top, f"{len(pts)} sparse points from above (z up to {zmax:.1f} m)", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    else:
        cv2.putText(top, "no sparse points (given calibration)", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for vid, c in cs.items():
        cv2.circle(top, (int(S / 2), S - 10), 4, (200, 40, 40), -1)
    return titled(np.concatenate([front, top], axis=1), f"{cap.capture_id}: sfm ({len(views)} views)")
