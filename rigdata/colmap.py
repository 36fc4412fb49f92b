"""The COLMAP side of SfM (pycolmap 4.x): database, matching, mapping, the adapter to
rigdata's rig adjustment, and the model writer.

**No rig metadata goes into COLMAP.** Every view is its own camera with a trivial rig
and frame. COLMAP 3.12/4.x's incremental mapper with rigs in the database fails
sporadically ("Rig with ID N does not exist", colmap/colmap issue 3580): on unseen
``small`` captures half of the first attempts died that way, and the retries were
degenerate. The usual workaround is to map without rigs and impose the rig afterwards.
rigdata does that. :func:`scale_to_metric` scales the rig-free model so that each
phone's wide<->tele distance matches the prior ``cam_from_rig`` (median over the
phones). :func:`refine_with_priors` (see :mod:`rigdata.geometry.rig_ba`) then adjusts
one pose per phone, with that prior held constant, so the result is a metric rig
again. The written model keeps trivial rigs: ``calibration.json`` is the contract, and
the COLMAP model is for inspection.

Pixel convention: COLMAP puts the top-left pixel *corner* at (0, 0), rigdata the
top-left pixel *centre*. The +-0.5 conversion happens here and nowhere else.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import Camera, Pose, camera_from_json
from rigdata.io.capture import Capture, View
from rigdata.io.files import open_regular

__all__ = [
    "colmap_name",
    "ColmapLog",
    "prepare_database",
    "init_pairs",
    "map_once",
    "scale_to_metric",
    "retriangulate",
    "refine_with_priors",
    "register_through_rig",
    "image_errors",
    "views_from_rec",
    "write_model_from_calibration",
    "tele_from_wide",
    "rigid",
    "pose",
    "posed_through_rig",
]

log = logging.getLogger(__name__)


def colmap_name(v: View) -> str:
    """COLMAP image name of a view: ``<phone>/<role>/frame.png``."""
    return f"{v.phone}/{v.camera}/frame.png"


def rigid(p: Pose):
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(p.R), np.asarray(p.t, float))


def pose(r) -> Pose:
    return Pose(np.asarray(r.rotation.matrix()), np.asarray(r.translation, float))


def tele_from_wide(cap: Capture, v: View) -> Pose:
    """The prior ``cam_from_rig`` of view ``v`` with the phone's wide as the rig frame
    (identity for a wide view or without a prior)."""
    roles = cap.cam_from_rig.get(v.phone, {})
    if v.camera == "wide" or v.camera not in roles:
        return Pose.identity()
    return roles[v.camera] @ roles.get("wide", Pose.identity()).inverse()


def has_rig_prior(cap: Capture) -> bool:
    """True when at least one phone has a wide and a tele view and a prior tele ``cam_from_rig``:
    the known metric offset then fixes the scale."""
    return any(
        cap.phone_view(p, "wide") is not None
        and cap.phone_view(p, "tele") is not None
        and "tele" in roles
        for p, roles in cap.cam_from_rig.items()
    )


def posed_through_rig(cap: Capture, v: View, registered) -> bool:
    """True when view ``v``'s pose follows from its phone's wide (registered, ids in
    ``registered``) through a prior ``cam_from_rig``."""
    w = cap.phone_view(v.phone, "wide")
    return (
        v.camera != "wide"
        and w is not None
        and w.id in registered
        and v.camera in cap.cam_from_rig.get(v.phone, {})
    )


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
    t0 = time.perf_counter()
    with clog.capture():
        pycolmap.extract_features(
            db_path,
            img_dir,
            camera_mode=pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader,
            extraction_options=ext,
            device=pycolmap.Device.cpu,
        )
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
                cam.params = [f, v.prior.cx + 0.5, v.prior.cy + 0.5]  # COLMAP: corner at (0, 0)
                cam.has_prior_focal_length = True
                db.update_camera(cam)
    t1 = time.perf_counter()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = cfg.num_threads
    with clog.capture():
        pycolmap.match_exhaustive(db_path, matching_options=mo, device=pycolmap.Device.cpu)
    clog.timings = {
        "features_s": round(t1 - t0, 2),
        "matching_s": round(time.perf_counter() - t1, 2),
    }
    return db_path, img_dir, names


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
    opts.num_threads = cfg.num_threads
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
    opts.num_threads = cfg.num_threads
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


def rig_scale_ratios(cap: Capture, views: dict[str, tuple[Camera, Pose]]) -> list[float]:
    """Per phone with both cameras in ``views``: the prior wide<->tele distance over the one in
    ``views`` (the factor that makes ``views`` metric)."""
    ratios = []
    for v in cap.views:
        w = cap.phone_view(v.phone, "wide")
        if v.camera != "tele" or v.id not in views or w is None or w.id not in views:
            continue
        metric = float(np.linalg.norm(tele_from_wide(cap, v).center))
        model = float(np.linalg.norm(views[v.id][1].center - views[w.id][1].center))
        if metric > 0 and model > 0 and np.isfinite(model):
            ratios.append(metric / model)
    return ratios


def scale_to_metric(rec, cap: Capture, names: dict[str, str]) -> dict:
    """Scale a rig-free model so that each phone's wide<->tele centre distance equals the prior
    ``cam_from_rig`` offset (median of the phones' ratios). Returns stats; raises ValueError when
    no phone has both views registered (no scale)."""
    import pycolmap

    ratios = rig_scale_ratios(cap, views_from_rec(rec, names))
    if not ratios:
        raise ValueError(
            "no phone has both its wide and tele registered: the metric scale is unknown"
        )
    s = float(np.median(ratios))
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(), np.zeros(3)))
    spread = float(np.max(np.abs(np.asarray(ratios) / s - 1))) if len(ratios) > 1 else 0.0
    return {
        "initial_scale": s,
        "initial_scale_phones": len(ratios),
        "initial_scale_spread": round(spread, 4),
    }


def register_through_rig(rec, cap: Capture, names: dict[str, str], db_path: Path) -> list[str]:
    """Register every view that mapping left out but whose phone's wide is registered, with the
    pose the rig prior gives it (``cam_from_rig @ wide_from_world``), as COLMAP's rig-aware
    mapper registers whole frames. A view the mapper never touched is not in its model: it is
    added from the database (its camera and keypoints). Re-triangulation then gives it
    observations; the checks still require enough of them. Returns the view ids registered."""
    import pycolmap

    reg = {names[rec.image(i).name]: i for i in rec.reg_image_ids()}
    added = []
    with pycolmap.Database.open(db_path) as db:
        for im in db.read_all_images():
            v = cap.view(names[im.name])
            if v.id in reg or not posed_through_rig(cap, v, reg):
                continue
            p = tele_from_wide(cap, v) @ pose(
                rec.image(reg[cap.phone_view(v.phone, "wide").id]).cam_from_world()
            )
            if rec.exists_image(im.image_id):
                rec.frame(rec.image(im.image_id).frame_id).rig_from_world = rigid(p)
                rec.register_frame(rec.image(im.image_id).frame_id)
            else:
                if not rec.exists_camera(im.camera_id):
                    rec.add_camera_with_trivial_rig(db.read_camera(im.camera_id))
                kp = np.asarray(db.read_keypoints(im.image_id), float)[:, :2]
                rec.add_image_with_trivial_frame(
                    pycolmap.Image(
                        name=im.name, keypoints=kp, camera_id=im.camera_id, image_id=im.image_id
                    ),
                    rigid(p),
                )
            added.append(v.id)
    return added


def _ba_problem(rec, cap: Capture, names: dict[str, str], use_rig: bool):
    """The reconstruction as a :class:`RigBAProblem` in rigdata's pixel convention. With
    ``use_rig`` a phone's cameras share one pose (its wide's) and the prior ``cam_from_rig``;
    without, every view is posed on its own. Returns (problem, view ids, image ids by view,
    point3D ids)."""
    from rigdata.geometry.rig_ba import RigBAProblem

    views = views_from_rec(rec, names)
    iids = {names[rec.image(i).name]: i for i in rec.reg_image_ids()}
    vids = [v.id for v in cap.views if v.id in views]
    group = {v: (cap.view(v).phone if use_rig else v) for v in vids}
    groups = sorted(set(group.values()))
    cfr = [tele_from_wide(cap, cap.view(v)) if use_rig else Pose.identity() for v in vids]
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

    def intr5(c: Camera) -> list[float]:
        p = c.pinhole
        return [p.fx, p.cx, p.cy, float(getattr(c, "k1", 0.0)), float(getattr(c, "k2", 0.0))]

    prior = np.array(
        [
            (intr5(v.prior) if v.prior.is_distorted else intr5(v.prior)[:3] + [np.nan] * 2)
            if v.prior is not None
            else [np.nan] * 5
            for v in map(cap.view, vids)
        ],
        float,
    )
    cams = [views[v][0] for v in vids]
    # which radial terms (k1, k2) each camera's model has
    terms = {"SIMPLE_RADIAL": [True, False], "RADIAL": [True, True], "OPENCV": [True, True]}
    radial = np.array([terms.get(getattr(c, "model", ""), [False, False]) for c in cams], bool)
    centre = cap.phone_view(cap.center_phone, "wide")
    fixed = group[centre.id] if centre is not None and centre.id in group else groups[0]
    prob = RigBAProblem(
        obs_cam=np.asarray(oc, int),
        obs_point=np.asarray(op, int),
        obs_uv=np.asarray(ouv, float).reshape(-1, 2),
        cam_phone=np.array([groups.index(group[v]) for v in vids]),
        cam_from_rig_R=np.array([c.R for c in cfr]),
        cam_from_rig_t=np.array([c.t for c in cfr]),
        rig_R=np.array([rig[g].R for g in groups]),
        rig_t=np.array([rig[g].t for g in groups]),
        intr=np.array([intr5(c) for c in cams], float),
        prior=prior,
        points=np.array([rec.point3D(pid).xyz for pid in pids], float).reshape(-1, 3),
        fixed_phone=groups.index(fixed),
        distorted=radial,
        aspect=np.array([c.pinhole.fy / c.pinhole.fx for c in cams]),
        tangential=np.array([[getattr(c, "p1", 0.0), getattr(c, "p2", 0.0)] for c in cams]),
    )
    return prob, vids, iids, pids, cfr


def refine_with_priors(
    rec,
    cap: Capture,
    cfg,
    names: dict[str, str],
    use_rig: bool,
    passes: int = 3,
    max_iterations: int | None = None,
) -> dict:
    """Final bundle adjustment with priors on the intrinsics (:mod:`rigdata.geometry.rig_ba`),
    with ``use_rig`` one pose per phone and the prior ``cam_from_rig`` held constant; written
    back into ``rec`` (each view's trivial frame gets ``cam_from_rig @ rig_from_world``).
    Points that still reproject worse than ``cfg.filter_max_reproj_error_px`` (or fall behind
    a camera) are dropped and the adjustment repeated, at most ``passes`` passes of at most
    ``max_iterations`` (default ``cfg.ba_max_iterations``) iterations. Returns stats."""
    from rigdata.geometry.rig_ba import rig_bundle_adjust

    t0 = time.perf_counter()
    iterations, removed, res = 0, 0, None
    for _ in range(passes):
        prob, vids, iids, pids, cfr = _ba_problem(rec, cap, names, use_rig)
        res = rig_bundle_adjust(
            prob,
            focal_sigma=cfg.prior_focal_sigma,
            principal_point_sigma_px=cfg.prior_principal_point_sigma_px,
            refine_focal=cfg.refine_focal_length,
            refine_principal_point=cfg.refine_principal_point,
            refine_distortion=cfg.refine_distortion,
            distortion_sigma=cfg.prior_distortion_sigma,
            loss_scale_px=cfg.loss_scale_px,
            max_iterations=max_iterations or cfg.ba_max_iterations,
            tol=cfg.ba_tolerance,
        )
        iterations += res.iterations
        for i, v in enumerate(vids):
            im = rec.image(iids[v])
            cam = rec.camera(im.camera_id)
            cam.params = _colmap_params(cam.model_name, res.intr[i], prob, i)
            g = int(prob.cam_phone[i])
            # trivial rigs: the frame's pose is the camera's own
            rec.frame(im.frame_id).rig_from_world = rigid(cfr[i] @ Pose(res.rig_R[g], res.rig_t[g]))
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
    log.info(
        "sfm: prior bundle adjustment: %d iterations, %.1f s, %d points dropped (> %.1f px), %s",
        iterations,
        dt,
        removed,
        cfg.filter_max_reproj_error_px,
        res.message,
    )
    return {
        "bundle_adjustment": "rig, with priors on the intrinsics"
        if use_rig
        else "per view, with priors on the intrinsics",
        "ba_iterations": iterations,
        "ba_seconds": round(dt, 2),
        "ba_message": res.message,
        "ba_points_dropped": int(removed),
    }


def _colmap_params(model: str, intr: np.ndarray, prob, i: int) -> list[float]:
    """COLMAP parameters of camera ``i`` after the adjustment: ``intr`` (f, cx, cy, k1, k2) in
    rigdata's convention, the held aspect ratio and tangential terms from ``prob``."""
    f, cx, cy, k1, k2 = (float(v) for v in intr)
    fy = f * float(prob.aspect[i])
    p1, p2 = (float(v) for v in prob.tangential[i])
    cx, cy = cx + 0.5, cy + 0.5
    return {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [f, fy, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, k1],
        "RADIAL": [f, cx, cy, k1, k2],
        "OPENCV": [f, fy, cx, cy, k1, k2, p1, p2],
    }[model]


def image_errors(rec) -> dict[int, tuple[float, int]]:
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


#: where each camera model keeps its principal point among COLMAP's parameters
_PP_INDEX = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 1, "RADIAL": 1, "OPENCV": 2}


def camera_from_colmap(c) -> Camera:
    """A pycolmap camera (``SIMPLE_PINHOLE``, ``PINHOLE``, ``SIMPLE_RADIAL``, ``RADIAL``,
    ``OPENCV``) in rigdata's convention: the principal point -0.5, the rest as COLMAP's."""
    if c.model_name not in _PP_INDEX:
        raise ValueError(f"camera model {c.model_name} is not supported ({', '.join(_PP_INDEX)})")
    p = [float(v) for v in c.params]
    i = _PP_INDEX[c.model_name]
    p[i] -= 0.5
    p[i + 1] -= 0.5
    return camera_from_json(
        {"model": c.model_name, "width": int(c.width), "height": int(c.height), "params": p}
    )


def camera_to_colmap(cam: Camera, camera_id: int):
    """A pycolmap camera of rigdata camera ``cam`` (the principal point +0.5)."""
    import pycolmap

    d = cam.to_json()
    p = list(d["params"])
    i = _PP_INDEX[d["model"]]
    p[i] += 0.5
    p[i + 1] += 0.5
    c = pycolmap.Camera.create_from_model_name(camera_id, d["model"], p[0], d["width"], d["height"])
    c.params = p
    return c


def views_from_rec(rec, names: dict[str, str]) -> dict[str, tuple[Camera, Pose]]:
    """``{view id: (camera, cam_from_world)}`` of every registered image."""
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        out[names[im.name]] = (
            camera_from_colmap(rec.camera(im.camera_id)),
            pose(im.cam_from_world()),
        )
    return out


def write_model_from_calibration(
    cap: Capture, views: dict[str, tuple[Camera, Pose]], out: Path
) -> None:
    """A COLMAP model (cameras + posed images, no points) for a given calibration."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i, v in enumerate(cap.views, start=1):
        cam, p = views[v.id]
        rec.add_camera_with_trivial_rig(camera_to_colmap(cam, i))
        im = pycolmap.Image(image_id=i, name=colmap_name(v), camera_id=i)
        rec.add_image_with_trivial_frame(im, rigid(p))
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))


#: the files of a COLMAP sparse model that a calibration needs, binary or text
MODEL_FILES = (("cameras.bin", "images.bin"), ("cameras.txt", "images.txt"))


#: the largest file of a COLMAP model rigdata reads (one capture's model is a few MB)
MODEL_FILE_LIMIT = 1 << 30


def model_files(folder: Path) -> list[Path]:
    """The camera and image files of the COLMAP sparse model in ``folder`` (binary first);
    raises :class:`InputError` when it has neither pair."""
    for pair in MODEL_FILES:
        files = [folder / n for n in pair]
        if all(f.is_file() for f in files):
            for f in files + [
                folder / n for n in ("points3D.bin", "points3D.txt", "rigs.bin", "frames.bin")
            ]:
                if f.exists() or f.is_symlink():
                    with open_regular(f) as fh:  # no device, no FIFO
                        size = os.fstat(fh.fileno()).st_size
                    if size > MODEL_FILE_LIMIT:
                        raise InputError(
                            f"{size / 2**20:.0f} MiB: over the limit of {MODEL_FILE_LIMIT >> 20} MiB "
                            "for a COLMAP model file of one capture",
                            f,
                        )
            return files
    raise InputError(
        "not a COLMAP sparse model: it needs cameras.bin + images.bin (or cameras.txt + "
        "images.txt), as `colmap mapper` or `rigdata sfm` (WORK/sfm/model) write them",
        folder,
    )


def _name_keys(cap: Capture) -> dict[str, str]:
    """Every name by which a COLMAP model may call a capture's image -> its view id: the path
    in the capture (``images/p0_wide.png``), its file name, its stem (the view id) and
    rigdata's own ``<phone>/<role>/frame.png``."""
    keys: dict[str, str] = {}
    for v in cap.views:
        rel = v.image.relative_to(cap.root).as_posix()
        for k in (rel, v.image.name, v.image.stem, v.id, colmap_name(v)):
            keys.setdefault(k, v.id)
    return keys


def calibration_from_model(
    folder: str | Path, cap: Capture
) -> tuple[dict[str, tuple[Camera, Pose]], dict]:
    """A calibration of ``cap`` from a COLMAP sparse model folder (read with
    ``pycolmap.Reconstruction``): every registered image matched to a view by name
    (:func:`_name_keys`), its camera converted to rigdata's pixel convention (any of
    :data:`_PP_INDEX`'s models, distortion kept), its pose ``cam_from_world``.

    COLMAP's scale is arbitrary: the model is scaled so that each phone's wide<->tele centre
    distance equals the manifest's prior ``cam_from_rig`` (the median of the phones' ratios,
    as SfM scales its own model). Without such a prior the model is refused as non-metric.
    Returns the views and stats (``scale`` applied, ``scale_spread`` across phones, matched
    names). Raises :class:`InputError` naming the folder."""
    import pycolmap

    folder = Path(folder)
    model_files(folder)
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as e:  # pycolmap raises bare RuntimeErrors on unreadable files
        raise InputError(f"COLMAP could not read this model: {e}", folder) from None
    keys = _name_keys(cap)
    views: dict[str, tuple[Camera, Pose]] = {}
    unknown = []
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        name = im.name
        vid = keys.get(name) or keys.get(Path(name).name) or keys.get(Path(name).stem)
        if vid is None:
            unknown.append(name)
            continue
        if vid in views:
            raise InputError(f"two model images match view {vid} (one is {name!r})", folder)
        try:
            cam = camera_from_colmap(rec.camera(im.camera_id))
        except ValueError as e:
            raise InputError(f"image {name!r}: {e}", folder) from None
        views[vid] = (cam, pose(im.cam_from_world()))
    missing = [v.id for v in cap.views if v.id not in views]
    if missing:
        raise InputError(
            f"the COLMAP model has no registered image for views {', '.join(missing)} (its "
            f"images: {', '.join(sorted(rec.image(i).name for i in rec.reg_image_ids())[:6])}"
            f"{' ...' if rec.num_reg_images() > 6 else ''}); name them as the capture's image "
            "paths, file names or view ids",
            folder,
        )
    if not has_rig_prior(cap):
        raise InputError(
            "a COLMAP model's scale is arbitrary, and this capture's manifest has no prior "
            "cam_from_rig to make it metric: add each phone's tele cam_from_rig (metres) to "
            "capture.json's rig.phones, or give a calibration.json in metres",
            folder,
        )
    ratios = rig_scale_ratios(cap, views)
    if not ratios:
        raise InputError(
            "no phone's wide and tele are apart in the model: its metric scale is unknown", folder
        )
    s = float(np.median(ratios))
    views = {k: (c, Pose(p.R, p.t * s)) for k, (c, p) in views.items()}
    stats = {
        "source": "COLMAP model",
        "scale": s,
        "scale_phones": len(ratios),
        "scale_spread": float(np.max(np.abs(np.asarray(ratios) / s - 1))),
        "ignored_images": sorted(unknown),
    }
    return views, stats
