"""The rig imposed on a rig-free COLMAP model: metric scale from the prior wide<->tele
``cam_from_rig``, views registered through their phone's rig, and the prior adjustment of one
pose per phone (:mod:`rigdata.geometry.rig_ba`)."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from rigdata.geometry.camera import Camera, Pose
from rigdata.io.capture import Capture, View, frame_number
from rigdata.sfm.convert import _colmap_params, colmap_pixel, pose, rigid, views_from_rec

log = logging.getLogger(__name__)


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


def rig_scale_ratios(
    cap: Capture, views: dict[str, tuple[Camera, Pose]], by_phone: bool = False
) -> list[float] | dict[str, float]:
    """Per phone with both cameras in ``views``: the prior wide<->tele distance over the one in
    ``views`` (the factor that makes ``views`` metric); with ``by_phone`` a dict by phone id."""
    ratios = {}
    for v in cap.views:
        w = cap.phone_view(v.phone, "wide")
        if v.camera != "tele" or v.id not in views or w is None or w.id not in views:
            continue
        metric = float(np.linalg.norm(tele_from_wide(cap, v).center))
        model = float(np.linalg.norm(views[v.id][1].center - views[w.id][1].center))
        if metric > 0 and model > 0 and np.isfinite(model):
            ratios[v.phone] = metric / model
    return ratios if by_phone else list(ratios.values())


def scale_to_metric(rec, cap: Capture, names: dict[str, str]) -> dict:
    """Scale a rig-free model so that each phone's wide<->tele centre distance equals the prior
    ``cam_from_rig`` offset (median of the phones' ratios). Returns stats; raises ValueError when
    no phone has both views registered (no scale)."""
    import pycolmap

    by_phone = rig_scale_ratios(cap, views_from_rec(rec, names), by_phone=True)
    ratios = list(by_phone.values())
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
        # each phone's ratio over the median: a phone far from 1 is one the model bent
        "initial_scale_ratios": {ph: round(r / s, 4) for ph, r in by_phone.items()},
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


def row_timing(cap: Capture) -> dict[str, tuple[float, float]] | None:
    """Each view's rolling-shutter readout time ``T`` (s) as the capture records it
    (``metadata.frames.<view>.rolling_shutter_skew_ns``, Android's
    ``SENSOR_ROLLING_SHUTTER_SKEW``, as ``rigdata import`` and ``rigdata simulate --realism
    rolling`` write it) and the instant of its middle row relative to its phone's wide view's
    (s): ``start + T / 2`` minus the wide's, the starts from ``offset_ms`` (0 where not
    recorded). A phone's tele reads out faster than its wide (15 against 20 ms on the
    simulator's phones), so its middle row is taken 2.5 ms earlier, and a rig turning at 15
    deg/s has turned 0.04 deg in between: more than a pixel of a paper-size tele. Returns
    {view: (T, middle-row offset)}, or None unless every view has a positive, finite T."""
    T, start = {}, {}
    for v in cap.views:
        ns = frame_number(cap.metadata, v.id, "rolling_shutter_skew_ns")
        if ns is None or not 0 < ns < 1e9:
            return None
        T[v.id] = ns * 1e-9
        off = frame_number(cap.metadata, v.id, "offset_ms")
        start[v.id] = 0.0 if off is None else off * 1e-3
    out = {}
    for v in cap.views:
        w = cap.phone_view(v.phone, "wide")
        ref = w.id if w is not None else v.id
        out[v.id] = (T[v.id], (start[v.id] + T[v.id] / 2) - (start[ref] + T[ref] / 2))
    return out


def motion_offset(motion: np.ndarray, dt: float) -> Pose:
    """The pose that takes a world point to where the rig's middle-row pose of a view whose
    middle row is ``dt`` s later sees it: ``X -> exp(-dt [omega]x) X - dt u``
    (``motion`` = (omega rad/s, u m/s), world coordinates; identity for dt = 0)."""
    from scipy.spatial.transform import Rotation

    w, u = np.asarray(motion[:3], float), np.asarray(motion[3:], float)
    return Pose(Rotation.from_rotvec(-dt * w).as_matrix(), -dt * u)


def _ba_problem(
    rec,
    cap: Capture,
    names: dict[str, str],
    use_rig: bool,
    timing: dict[str, tuple[float, float]] | None = None,
    motion: np.ndarray | None = None,
):
    """The reconstruction as a :class:`RigBAProblem` in rigdata's pixel convention. With
    ``use_rig`` a phone's cameras share one pose (its wide's) and the prior ``cam_from_rig``;
    without, every view is posed on its own. With ``timing`` (:func:`row_timing`) every
    observation gets its instant relative to its phone's wide middle row: its view's middle-row
    offset plus ``T ((y + 0.5) / H - 1/2)`` for row ``y`` (row ``y`` is read ``T (y + 0.5) / H``
    after the exposure starts); ``motion`` starts the rig's velocity, and the views' poses in
    ``rec`` (each at its own middle row) are taken back to the wide's instant. Returns
    (problem, view ids, image ids by view, point3D ids)."""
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
            at = views[v][1]
            if timing is not None and motion is not None and use_rig:
                at = at @ motion_offset(motion, timing[v][1]).inverse()
            rig[group[v]] = cfr[i].inverse() @ at
    pids = sorted(rec.point3D_ids())
    pindex = {pid: j for j, pid in enumerate(pids)}
    oc, op, ouv = [], [], []
    for i, v in enumerate(vids):
        for p2 in rec.image(iids[v]).points2D:
            if p2.has_point3D():
                oc.append(i)
                op.append(pindex[p2.point3D_id])
                ouv.append(colmap_pixel(np.asarray(p2.xy, float), to_colmap=False))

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
    if timing is not None and len(prob.obs_cam):
        T = np.array([timing[v][0] for v in vids])[prob.obs_cam]
        mid = np.array([timing[v][1] if use_rig else 0.0 for v in vids])[prob.obs_cam]
        H = np.array([cap.view(v).height for v in vids], float)[prob.obs_cam]
        tau = mid + T * ((prob.obs_uv[:, 1] + 0.5) / H - 0.5)
        prob = replace(prob, obs_time=tau, motion=motion)
    return prob, vids, iids, pids, cfr


def holds_views(rec, drop, min_view_observations: int) -> bool:
    """True when every registered view of ``rec`` keeps at least ``min_view_observations``
    (and at least one) observations of the points not in ``drop`` (point ids): leaving those
    out of the adjustment still holds every view."""
    kept = {iid: 0 for iid in rec.reg_image_ids()}
    for pid, p in rec.points3D.items():
        if pid not in drop:
            for el in p.track.elements:
                if el.image_id in kept:
                    kept[el.image_id] += 1
    return min(kept.values(), default=0) >= max(1, min_view_observations)


def short_tracks(rec, min_length: int, min_view_observations: int) -> list[int]:
    """The ids of ``rec``'s points seen by fewer than ``min_length`` views, to leave out of the
    rig adjustment; none (an empty list) where leaving them out would leave a registered view
    with fewer than ``min_view_observations`` observations, or no point at all (a model made
    of short tracks keeps them: the adjustment needs its views held)."""
    short = [pid for pid, p in rec.points3D.items() if p.track.length() < min_length]
    if not short or not holds_views(rec, set(short), min_view_observations):
        return []
    return short


def refine_with_priors(
    rec,
    cap: Capture,
    cfg,
    names: dict[str, str],
    use_rig: bool,
    passes: int = 3,
    max_iterations: int | None = None,
    refiner=None,
    loss: str | None = None,
) -> dict:
    """Final bundle adjustment with priors on the intrinsics (:mod:`rigdata.geometry.rig_ba`),
    with ``use_rig`` one pose per phone and the prior ``cam_from_rig`` held constant; written
    back into ``rec`` (each view's trivial frame gets ``cam_from_rig @ rig_from_world``).
    Points that still reproject worse than ``cfg.filter_max_reproj_error_px`` (or fall behind
    a camera) are dropped and the adjustment repeated, at most ``passes`` passes of at most
    ``max_iterations`` (default ``cfg.ba_max_iterations``) iterations. With ``refiner`` (a
    :class:`~rigdata.sfm.track_refine.TrackRefiner`) every pass adjusts the tracks' keypoints
    aligned to their reference observations. Returns stats."""
    from rigdata.geometry.rig_ba import rig_bundle_adjust

    t0 = time.perf_counter()
    iterations, removed, res, refined, unfiltered = 0, 0, None, None, None
    # tracks seen by fewer views than cfg.min_track_length are left out (a two-view track's
    # wrong match can be explained by a point near the cameras: README, "Wrong tracks and a
    # redescending loss")
    short = short_tracks(rec, cfg.min_track_length, cfg.min_rig_view_observations)
    for pid in short:
        rec.delete_point3D(pid)
    # the rolling-shutter readouts, modelled where the capture records them (README,
    # "Rolling-shutter adjustment")
    timing = row_timing(cap) if cfg.rolling_shutter else None

    def adjust(prob, iters=max_iterations or cfg.ba_max_iterations):
        return rig_bundle_adjust(
            prob,
            focal_sigma=cfg.prior_focal_sigma,
            principal_point_sigma_px=cfg.prior_principal_point_sigma_px,
            refine_focal=cfg.refine_focal_length,
            refine_principal_point=cfg.refine_principal_point,
            refine_distortion=cfg.refine_distortion,
            distortion_sigma=cfg.prior_distortion_sigma,
            loss_scale_px=cfg.loss_scale_px,
            max_iterations=iters,
            tol=cfg.ba_tolerance,
            refine_motion=prob.obs_time is not None,
            loss=str(loss or cfg.loss),
        )

    for _ in range(passes):
        prob, vids, iids, pids, cfr = _ba_problem(
            rec, cap, names, use_rig, timing, None if res is None else res.motion
        )
        if refiner is not None:
            uv, _, refined = refiner.refine(
                prob.obs_cam,
                prob.obs_point,
                prob.obs_uv,
                vids,
                prob.intr[:, 0],
                np.array([cap.view(v).camera == "wide" for v in vids]),
            )
            prob = replace(prob, obs_uv=uv)
        res = adjust(prob)
        if unfiltered is None:  # the first pass, before any point is dropped (the drift test)
            unfiltered = (prob, res)
        iterations += res.iterations
        for i, v in enumerate(vids):
            im = rec.image(iids[v])
            cam = rec.camera(im.camera_id)
            cam.params = _colmap_params(cam.model_name, res.intr[i], prob, i)
            g = int(prob.cam_phone[i])
            # trivial rigs: the frame's pose is the camera's own, at its own middle row
            at = cfr[i] @ Pose(res.rig_R[g], res.rig_t[g])
            if res.motion is not None and use_rig:
                at = at @ motion_offset(res.motion, timing[v][1])
            rec.frame(im.frame_id).rig_from_world = rigid(at)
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
        "uncertainty": pose_uncertainty(
            res, prob, vids, cfr, cfg.uncertainty_inflation, cfg.uncertainty_scale_sigma
        ),
        **(
            {"rig_motion": rig_motion(res, prob, vids, timing, cfg.uncertainty_inflation)}
            if res.motion is not None
            else {}
        ),
        # the last adjustment, for the split check, and the rig's motion during the readouts
        # (popped by the stage, never written)
        "_adjustment": (prob, res, vids, cfr, adjust),
        # the model's point ids of the last adjustment's points (prob.points' order)
        "_point_ids": pids,
        "_unfiltered": unfiltered,
        "_motion": res.motion,
        "bundle_adjustment": "rig, with priors on the intrinsics"
        if use_rig
        else "per view, with priors on the intrinsics",
        "ba_iterations": iterations,
        "ba_seconds": round(dt, 2),
        "ba_message": res.message,
        "ba_points_dropped": int(removed),
        "short_tracks_dropped": len(short),
        # the refined keypoints' median residual at the solution (the model's points2D keep
        # SIFT's keypoints: mean_reprojection_error_px is theirs)
        **(
            {
                "track_refinement": refined
                | {"median_residual_px": float(np.median(res.residuals_px))}
            }
            if refined is not None
            else {}
        ),
    }


def rig_motion(
    res, prob, vids: list[str], timing: dict[str, tuple[float, float]], inflation: float
) -> dict:
    """The rig's motion during the readouts as the adjustment found it (``res.motion``,
    world coordinates, metric): ``angular_deg_s`` and ``linear_mm_s`` (the speeds; the linear
    one of the reference phone's wide camera, about which the simulator turns the rig),
    their standard deviations (the covariance times ``inflation`` squared, as the poses'),
    ``chi2`` / ``p`` of the angular velocity against none (3 degrees of freedom), and
    ``max_shift_px``: the largest shift between a view's top and bottom rows the motion gives
    (the readout time ``T`` times the median image speed of the view's points under the
    motion, ``f |d_xy - x_n d_z| / z`` with ``d = R (omega x X + u)``), and its view."""
    from scipy.special import chdtrc

    w, u = res.motion[:3], res.motion[3:]
    cov = None if res.motion_cov is None else res.motion_cov * inflation**2
    f = int(prob.fixed_phone)
    centre = -res.rig_R[f].T @ res.rig_t[f]  # the reference phone's wide camera, world
    v = np.cross(w, centre) + u  # its velocity (u alone depends on where the world origin is)
    out = {
        "angular_deg_s": float(np.degrees(np.linalg.norm(w))),
        "linear_mm_s": float(1000 * np.linalg.norm(v)),
        "angular_velocity_deg_s": np.degrees(w).tolist(),
        "linear_velocity_mm_s": (1000 * v).tolist(),
    }
    if cov is not None:
        out["angular_sigma_deg_s"] = float(np.degrees(np.sqrt(np.trace(cov[:3, :3]))))
        out["linear_sigma_mm_s"] = float(1000 * np.sqrt(np.trace(cov[3:, 3:])))
        try:
            chi2 = float(w @ np.linalg.solve(cov[:3, :3], w))
        except np.linalg.LinAlgError:
            chi2 = float("nan")
        out |= {"chi2": chi2, "dof": 3, "p": float(chdtrc(3, chi2)) if np.isfinite(chi2) else 1.0}
    shifts = {}
    for i, v in enumerate(vids):
        sel = prob.obs_cam == i
        if not sel.any():
            continue
        g = int(prob.cam_phone[i])
        X = res.points[prob.obs_point[sel]]
        R = prob.cam_from_rig_R[i] @ res.rig_R[g]
        Xc = X @ R.T + prob.cam_from_rig_R[i] @ res.rig_t[g] + prob.cam_from_rig_t[i]
        z = np.maximum(Xc[:, 2], 1e-3)
        d = (np.cross(w, X) + u) @ R.T  # the points' apparent velocity, camera frame, m/s
        # the image velocity (px/s) of each point: f (d_xy - x_n d_z) / z
        vel = res.intr[i, 0] * (d[:, :2] - Xc[:, :2] / z[:, None] * d[:, 2:]) / z[:, None]
        shifts[v] = float(timing[v][0] * np.median(np.linalg.norm(vel, axis=1)))
    worst = max(shifts, key=shifts.get, default=None)
    out |= {"max_shift_px": float(shifts[worst]) if worst else 0.0, "worst_view": worst}
    return out


def pose_uncertainty(
    res, prob, vids: list[str], cfr: list[Pose], inflation: float = 1.0, scale_sigma: float = 0.0
) -> dict:
    """Each view's standard deviations from the adjustment's covariance
    (:attr:`rigdata.geometry.rig_ba.RigBAResult.pose_cov`), relative to the fixed phone (the
    gauge; the metric scale is the rig prior's): ``rotation_deg`` (the root of the rotation
    vector's variance summed over its axes), ``centre_mm`` (likewise for the camera centre,
    through the numerical Jacobian of the centre in the phone's pose), ``focal_pct`` (the focal
    length's, relative), ``intrinsics_cov_px2`` (the (3, 3) covariance of f, cx, cy in px^2).
    ``sigma_px`` is the reprojection residuals' standard deviation; ``pairs`` per phone the
    joint covariance of its two views' intrinsics (:func:`_pair_covariances`).

    The adjustment's formal standard deviations are too small: the residuals are not independent
    (a feature's error is shared by the views that see it, rendering and SIFT have biases) and the
    rig prior is held exact. Every figure is therefore the formal one times ``inflation`` (the
    covariances times its square), an empirical variance factor calibrated against the truth on
    tuning captures (``sfm.uncertainty_inflation``; Foerstner & Wrobel, "Photogrammetric computer
    vision", 2016, section 4.6.7: empirical against theoretical precision). The metric scale
    rests on the phones' 1-2 cm wide<->tele offsets, and on tuning captures its error (a common
    0.2-1.3 % of every centre's distance to the reference phone, one sign for all phones) was the
    largest term the covariance missed: ``scale_sigma`` (relative) adds it to ``centre_mm`` in
    quadrature (``sfm.uncertainty_scale_sigma``). ``formal_max`` keeps the formal maxima."""
    from scipy.spatial.transform import Rotation

    out: dict = {
        "sigma_px": res.sigma_px,
        "inflation": inflation,
        "reference_phone_index": int(prob.fixed_phone),
        "views": {},
    }
    gain, gain2 = inflation, inflation**2
    ref_centre = Pose(res.rig_R[prob.fixed_phone], res.rig_t[prob.fixed_phone]).center
    formal: dict[str, dict] = {}
    if res.pose_cov is None:
        out["note"] = "the adjustment's system is singular: no covariance"
        return out
    eps = 1e-6
    for i, v in enumerate(vids):
        g = int(prob.cam_phone[i])
        C = res.pose_cov[g]
        R0, t0 = res.rig_R[g], res.rig_t[g]

        def centre(R, t, i=i):
            cw = cfr[i] @ Pose(R, t)  # cam_from_world through the rig
            return cw.center

        c0 = centre(R0, t0)
        J = np.zeros((3, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            J[:, k] = (centre(Rotation.from_rotvec(d[:3]).as_matrix() @ R0, t0 + d[3:]) - c0) / eps
        f = float(res.intr[i][0])
        formal[v] = {
            "rotation_deg": float(np.degrees(np.sqrt(max(np.trace(C[:3, :3]), 0.0)))),
            "centre_mm": float(1000 * np.sqrt(max(np.trace(J @ C @ J.T), 0.0))),
            "focal_pct": float(100 * np.sqrt(max(res.intr_cov[i][0, 0], 0.0)) / f) if f else 0.0,
        }
        scale_mm = 1000 * scale_sigma * float(np.linalg.norm(c0 - ref_centre))
        out["views"][v] = {
            "rotation_deg": gain * formal[v]["rotation_deg"],
            "centre_mm": float(np.hypot(gain * formal[v]["centre_mm"], scale_mm)),
            "focal_pct": gain * formal[v]["focal_pct"],
            # (f, cx, cy) px^2, for the rectification's expected vertical error
            "intrinsics_cov_px2": (gain2 * res.intr_cov[i][:3, :3]).tolist(),
        }
    out["pairs"] = _pair_covariances(res, prob, vids, gain2)
    vs = out["views"].values()
    keys = ("rotation_deg", "centre_mm", "focal_pct")
    out["max"] = {key: max((x[key] for x in vs), default=0.0) for key in keys}
    out["formal_max"] = {key: max(x[key] for x in formal.values()) for key in keys}
    out["scale_sigma"] = scale_sigma
    return out


def _pair_covariances(res, prob, vids: list[str], scale: float = 1.0) -> list[dict]:
    """Per phone with two views, the (6, 6) joint covariance of their (f, cx, cy) in px^2
    (``views`` gives the order), cross terms included: a common shift of both principal
    points is poorly determined (it trades against the phone's rotation) while their
    difference, which is what misaligns a rectified pair, is well determined."""
    if res.intr_cov_joint is None:
        return []
    out = []
    for g in range(len(prob.rig_R)):
        idx = [i for i in range(len(vids)) if int(prob.cam_phone[i]) == g]
        if len(idx) != 2:
            continue
        J = res.intr_cov_joint[np.ix_(idx, range(3), idx, range(3))]  # (2, 3, 2, 3)
        out.append({"views": [vids[i] for i in idx], "cov_px2": (scale * J.reshape(6, 6)).tolist()})
    return out
