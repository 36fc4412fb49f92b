"""Rig bundle adjustment with intrinsic priors, on synthetic rigs with exact truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rigdata.geometry.camera import rotation_angle_deg
from rigdata.geometry.rig_ba import RigBAProblem, project, rig_bundle_adjust
from rigdata.sim.rig import make_rig, small_rotation


def _truth_problem(
    seed: int = 0, n_points: int = 600, noise_px: float = 0.3, outliers: float = 0.0
):
    rng = np.random.default_rng(seed)
    rig = make_rig(rng, 448, 336)
    phones = sorted({c.phone for c in rig.cameras})
    cams = list(rig.cameras)
    ref = {c.phone: c for c in cams if c.role == "wide"}
    # points 1.5-20 m in front of the centre phone, inside its view
    z = np.exp(rng.uniform(np.log(1.5), np.log(20), n_points))
    xy = rng.uniform(-0.45, 0.45, (n_points, 2)) * z[:, None]
    Xc = np.column_stack([xy, z])
    centre = ref["p2"].cam_from_world
    X = centre.inverse().apply(Xc)
    oc, op, ouv = [], [], []
    for i, c in enumerate(cams):
        uv = project(
            np.repeat(c.cam_from_world.R[None], n_points, 0),
            np.repeat(c.cam_from_world.t[None], n_points, 0),
            np.repeat([[c.cam.fx, c.cam.cx, c.cam.cy]], n_points, 0),
            X,
        )
        ok = np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < 447) & (uv[:, 1] > 0) & (uv[:, 1] < 335))
        oc += [i] * len(ok)
        op += ok.tolist()
        ouv.append(uv[ok] + rng.normal(0, noise_px, (len(ok), 2)))
    ouv = np.concatenate(ouv)
    if outliers:
        bad = rng.uniform(size=len(ouv)) < outliers
        ouv[bad] += rng.uniform(-30, 30, (bad.sum(), 2))
    truth = RigBAProblem(
        obs_cam=np.array(oc),
        obs_point=np.array(op),
        obs_uv=ouv,
        cam_phone=np.array([phones.index(c.phone) for c in cams]),
        cam_from_rig_R=np.array([c.cam_from_rig.R for c in cams]),
        cam_from_rig_t=np.array([c.cam_from_rig.t for c in cams]),
        rig_R=np.array([ref[p].cam_from_world.R for p in phones]),
        rig_t=np.array([ref[p].cam_from_world.t for p in phones]),
        intr=np.array([[c.cam.fx, c.cam.cx, c.cam.cy] for c in cams]),
        prior=np.array(
            [
                [
                    c.cam.fx * (1 + rng.normal(0, 0.002)),
                    c.cam.cx + rng.normal(0, 0.5),
                    c.cam.cy + rng.normal(0, 0.5),
                ]
                for c in cams
            ]
        ),
        points=X,
        fixed_phone=phones.index("p2"),
    )
    return truth, rng


def _perturbed(truth: RigBAProblem, rng) -> RigBAProblem:
    R = truth.rig_R.copy()
    t = truth.rig_t.copy()
    for p in range(len(R)):
        if p != truth.fixed_phone:
            R[p] = small_rotation(rng, 0.5) @ R[p]
            t[p] = t[p] + rng.normal(0, 0.005, 3)
    intr = truth.prior.copy()
    intr[:, 0] *= 1 + rng.normal(0, 0.005, len(intr))
    intr[:, 1:3] += rng.normal(0, 3, (len(intr), 2))
    X = (
        truth.points
        + rng.normal(0, 0.01, truth.points.shape)
        * np.linalg.norm(truth.points, axis=1, keepdims=True)
        / 5
    )
    return dataclasses.replace(truth, rig_R=R, rig_t=t, intr=intr, points=X)


def _errors(res, truth: RigBAProblem):
    f = truth.fixed_phone
    rot, centre = [], []
    for p in range(len(truth.rig_R)):
        Re, Rt = res.rig_R[p] @ res.rig_R[f].T, truth.rig_R[p] @ truth.rig_R[f].T
        rot.append(rotation_angle_deg(Re @ Rt.T))
        ce = -(res.rig_R[p].T @ res.rig_t[p]) + res.rig_R[f].T @ res.rig_t[f]
        ct = -(truth.rig_R[p].T @ truth.rig_t[p]) + truth.rig_R[f].T @ truth.rig_t[f]
        centre.append(np.linalg.norm(ce - ct) * 1000)
    focal = np.abs(res.intr[:, 0] / truth.intr[:, 0] - 1) * 100
    pp = np.hypot(*(res.intr[:, 1:3] - truth.intr[:, 1:3]).T)
    return max(rot), max(centre), focal.max(), pp.max()


def test_recovers_a_perturbed_rig():
    truth, rng = _truth_problem(n_points=2500)
    res = rig_bundle_adjust(_perturbed(truth, rng), focal_sigma=0.01, principal_point_sigma_px=4.0)
    rot, centre, focal, pp = _errors(res, truth)
    assert res.success and res.iterations < 30, res.message
    assert np.median(res.residuals_px) < 0.4  # ~ the 0.3 px noise (norm of 2 components)
    assert rot < 0.05 and centre < 1.0 and focal < 0.2 and pp < 2.0, (rot, centre, focal, pp)
    # the same minimum as when started at the truth: the errors left are the noise's
    ref = rig_bundle_adjust(truth, focal_sigma=0.01, principal_point_sigma_px=4.0)
    assert np.allclose(res.intr, ref.intr, atol=1e-3) and np.allclose(
        res.rig_t, ref.rig_t, atol=1e-6
    )


def test_soft_l1_resists_gross_outliers():
    truth, rng = _truth_problem(seed=1, outliers=0.05)
    res = rig_bundle_adjust(_perturbed(truth, rng), focal_sigma=0.01, principal_point_sigma_px=4.0)
    rot, centre, focal, pp = _errors(res, truth)
    assert rot < 0.1 and centre < 2.0 and focal < 0.3, (rot, centre, focal, pp)


def _with_wrong_tracks(seed: int, n_bad: int, shift_m: float, noise_px: float = 0.1):
    """The truth problem plus ``n_bad`` two-view tracks of near points (0.3-0.6 m in front of
    phone 1's wide) whose second observation, in phone 4's wide (3's when 4 is the gauge), is
    seen from that phone moved ``shift_m`` along its optical axis: wrong matches that agree
    with one wrong pose, as the phantom points of `small` captures did (README, "Wrong tracks
    and a redescending loss")."""
    truth, rng = _truth_problem(seed=seed, n_points=800, noise_px=noise_px)
    g = 4 if truth.fixed_phone != 4 else 3
    cw = int(np.flatnonzero(truth.cam_phone == g)[0])
    ch = int(np.flatnonzero(truth.cam_phone == 1)[0])

    def cam(c):
        p = truth.cam_phone[c]
        R = truth.cam_from_rig_R[c] @ truth.rig_R[p]
        return R, truth.cam_from_rig_R[c] @ truth.rig_t[p] + truth.cam_from_rig_t[c]

    def proj(R, t, c, X):
        n = len(X)
        return project(
            np.repeat(R[None], n, 0),
            np.repeat(t[None], n, 0),
            np.repeat(truth.intr[c][None], n, 0),
            X,
        ) + rng.normal(0, noise_px, (n, 2))

    (Rh, th), (Rg, tg) = cam(ch), cam(cw)
    z = rng.uniform(0.3, 0.6, n_bad)
    X = (np.column_stack([rng.uniform(-0.3, 0.3, (n_bad, 2)) * z[:, None], z]) - th) @ Rh
    M = len(truth.points)
    prob = dataclasses.replace(
        truth,
        obs_cam=np.concatenate([truth.obs_cam, [ch] * n_bad, [cw] * n_bad]),
        obs_point=np.concatenate([truth.obs_point, np.tile(M + np.arange(n_bad), 2)]),
        obs_uv=np.concatenate(
            [truth.obs_uv, proj(Rh, th, ch, X), proj(Rg, tg + [0, 0, shift_m], cw, X)]
        ),
        points=np.concatenate([truth.points, X]),
    )
    return truth, _perturbed(prob, rng)


def test_cauchy_is_not_pulled_by_wrong_tracks_that_agree():
    """40 wrong two-view tracks (5 % of the points) that agree with a phone 30 mm off: soft-L1
    (0.3 px) still gives each a constant pull and moves the rig 2-4 mm; Cauchy (0.2 px) lets
    them go and stays at the noise's error (measured on seeds 0-2: 2.5-3.7 mm against 0.4-0.7)."""
    truth, start = _with_wrong_tracks(seed=1, n_bad=40, shift_m=0.03)
    kw = {"focal_sigma": 0.01, "principal_point_sigma_px": 4.0}
    soft = rig_bundle_adjust(start, loss="soft_l1", loss_scale_px=0.3, **kw)
    cauchy = rig_bundle_adjust(start, loss="cauchy", loss_scale_px=0.2, **kw)
    c_soft, c_cauchy = _errors(soft, truth)[1], _errors(cauchy, truth)[1]
    assert c_cauchy < 1.0 and c_soft > 2 * c_cauchy, (c_soft, c_cauchy)
    # the wrong tracks are left unfitted: their residuals are those of the 30 mm
    n = len(truth.obs_cam)
    track = np.hypot(*cauchy.residuals_px[n:].reshape(2, -1))  # each wrong track's two views
    assert np.median(track) > 5 * np.median(cauchy.residuals_px[:n]), np.median(track)
    with pytest.raises(ValueError, match="unknown loss"):
        rig_bundle_adjust(start, loss="huber", **kw)


def test_tight_priors_hold_the_intrinsics():
    truth, rng = _truth_problem(seed=2)
    start = _perturbed(truth, rng)
    res = rig_bundle_adjust(start, focal_sigma=1e-7, principal_point_sigma_px=1e-5)
    assert np.allclose(res.intr, truth.prior, atol=1e-2)


def test_fixed_cameras_only_triangulate():
    truth, rng = _truth_problem(seed=3, noise_px=0.0)
    start = dataclasses.replace(truth, points=truth.points * 1.01)
    res = rig_bundle_adjust(
        start, refine_focal=False, refine_principal_point=False, refine_poses=False
    )
    assert np.array_equal(res.rig_R, truth.rig_R) and np.array_equal(res.intr, truth.intr)
    assert np.abs(res.points - truth.points).max() < 1e-6
    assert res.residuals_px.max() < 1e-6


def test_rejects_a_point_without_observations():
    truth, _ = _truth_problem(seed=4, n_points=50)
    extra = dataclasses.replace(truth, points=np.vstack([truth.points, [[0, 0, 5.0]]]))
    with pytest.raises(ValueError, match="observation"):
        rig_bundle_adjust(extra)


def _distorted_problem(seed: int = 3, n_points: int = 1500, noise_px: float = 0.3):
    """A rig of RADIAL cameras (the simulator's phone lenses): observations through the
    lenses, priors of k1, k2 off by about a factory calibration's error."""
    from rigdata.sim.simulate import with_phone_lenses

    rng = np.random.default_rng(seed)
    rig = with_phone_lenses(make_rig(rng, 448, 336), rng)
    phones = sorted({c.phone for c in rig.cameras})
    cams = list(rig.cameras)
    ref = {c.phone: c for c in cams if c.role == "wide"}
    z = np.exp(rng.uniform(np.log(1.5), np.log(20), n_points))
    xy = rng.uniform(-0.6, 0.6, (n_points, 2)) * z[:, None]  # out to the image corners
    X = ref["p2"].cam_from_world.inverse().apply(np.column_stack([xy, z]))
    oc, op, ouv = [], [], []
    for i, c in enumerate(cams):
        uv, zc = c.cam.project(c.cam_from_world.apply(X))
        ok = np.flatnonzero(
            (zc > 0) & (uv[:, 0] > 0) & (uv[:, 0] < 447) & (uv[:, 1] > 0) & (uv[:, 1] < 335)
        )
        oc += [i] * len(ok)
        op += ok.tolist()
        ouv.append(uv[ok] + rng.normal(0, noise_px, (len(ok), 2)))
    oc, op, ouv = np.array(oc), np.array(op), np.concatenate(ouv)
    seen = np.bincount(op, minlength=n_points) >= 2  # keep points seen twice, renumbered
    keep = seen[op]
    oc, op, ouv = oc[keep], (np.cumsum(seen) - 1)[op[keep]], ouv[keep]
    X = X[seen]
    intr = np.array(
        [[c.cam.pinhole.fx, c.cam.pinhole.cx, c.cam.pinhole.cy, c.cam.k1, c.cam.k2] for c in cams]
    )
    prior = intr.copy()
    prior[:, 0] *= 1 + rng.normal(0, 0.002, len(cams))
    prior[:, 1:3] += rng.normal(0, 0.5, (len(cams), 2))
    prior[:, 3] += rng.normal(0, 0.005, len(cams))
    prior[:, 4] += rng.normal(0, 0.003, len(cams))
    truth = RigBAProblem(
        obs_cam=oc,
        obs_point=op,
        obs_uv=ouv,
        cam_phone=np.array([phones.index(c.phone) for c in cams]),
        cam_from_rig_R=np.array([c.cam_from_rig.R for c in cams]),
        cam_from_rig_t=np.array([c.cam_from_rig.t for c in cams]),
        rig_R=np.array([ref[p].cam_from_world.R for p in phones]),
        rig_t=np.array([ref[p].cam_from_world.t for p in phones]),
        intr=intr,
        prior=prior,
        points=X,
        fixed_phone=phones.index("p2"),
        distorted=np.ones(len(cams), bool),
    )
    return truth, rng


def test_radial_distortion_is_recovered_from_its_prior():
    truth, rng = _distorted_problem()
    start = dataclasses.replace(_perturbed(truth, rng), intr=truth.prior.copy())
    res = rig_bundle_adjust(start, loss_scale_px=1.0, max_iterations=100, distortion_sigma=0.01)
    assert res.success and np.median(res.residuals_px) < 0.5
    err = np.abs(res.intr[:, 3:] - truth.intr[:, 3:])
    # the wide cameras' k1 (a 66 deg field: up to 6 % of the radius at the corners) within
    # issue 11's target (10 % or 0.005), and k1 over all cameras closer to the truth than the
    # prior it started from. A tele's half field shows a quarter of the distortion, and k2
    # trades against k1 and the focal length on 448 x 336 images (with 0.02 px noise and no
    # prior it still ends 0.012 off): their mean error stays at the prior's level, below 0.005
    wide = np.arange(len(err)) % 2 == 0  # p0_wide, p0_tele, p1_wide, ...
    assert (err[wide, 0] <= np.maximum(0.005, 0.1 * np.abs(truth.intr[wide, 3]))).all(), err
    assert err[:, 0].mean() < np.abs(truth.prior[:, 3] - truth.intr[:, 3]).mean()
    assert err[:, 1].mean() < 0.005, err
    rot, centre, focal, _ = _errors(res, truth)
    assert rot < 0.1 and centre < 2 and focal < 0.5, (rot, centre, focal)
    # held distortion stays put; a pinhole problem keeps its (C, 3) shape
    held = rig_bundle_adjust(start, refine_distortion=False, max_iterations=5)
    assert np.array_equal(held.intr[:, 3:], truth.prior[:, 3:])


def test_normal_equations_match_the_dense_jacobian():
    """The compact per-observation accumulation equals J^T W J and J^T W r of the dense
    (2N, K) camera Jacobian, and its Schur blocks those of the point Jacobian."""
    from rigdata.geometry.rig_ba import _normal_equations, _times_point_blocks

    rng = np.random.default_rng(3)
    N, M, K, L = 60, 15, 20, 11
    op = np.sort(np.r_[np.arange(M), rng.integers(0, M, N - M)])
    Jv = rng.normal(size=(N, 2, L))
    Jcol = np.stack([rng.choice(K, L, replace=False) for _ in range(N)])
    Jcol[rng.random((N, L)) < 0.3] = -1
    JX, r, w = rng.normal(size=(N, 2, 3)), rng.normal(size=(N, 2)), rng.random(N)
    Jc = np.zeros((N, 2, K))
    for n in range(N):
        for a in range(L):
            if Jcol[n, a] >= 0:
                Jc[n, :, Jcol[n, a]] = Jv[n, :, a]
    Hcc, gc, Hpp, gp, Hcp = _normal_equations(Jv, Jcol, JX, w, r, op, M, K)
    wJc = Jc * w[:, None, None]
    np.testing.assert_allclose(Hcc, wJc.reshape(-1, K).T @ Jc.reshape(-1, K), atol=1e-12)
    np.testing.assert_allclose(gc, wJc.reshape(-1, K).T @ r.ravel(), atol=1e-12)
    for m in range(M):
        sel = op == m
        JXm, wm = JX[sel].reshape(-1, 3), np.repeat(w[sel], 2)
        np.testing.assert_allclose(Hpp[m], JXm.T @ (wm[:, None] * JXm), atol=1e-12)
        np.testing.assert_allclose(gp[m], JXm.T @ (wm * r[sel].ravel()), atol=1e-12)
        np.testing.assert_allclose(Hcp[:, m], wJc[sel].reshape(-1, K).T @ JXm, atol=1e-12)
    Hinv = np.linalg.inv(Hpp + np.eye(3))
    np.testing.assert_allclose(
        _times_point_blocks(Hcp, Hinv), np.einsum("kmb,mbc->kmc", Hcp, Hinv), atol=1e-12
    )


def test_the_covariance_matches_the_spread_of_the_solutions():
    """Over independent problems (rigs, points, noise), the recovered phone centres fall inside
    the adjustment's 95 % confidence ellipsoid about as often as they should (a chi-square test
    with 3 degrees of freedom on the Mahalanobis distances)."""
    from scipy.spatial.transform import Rotation

    inside = []
    for seed in range(8):
        truth, rng = _truth_problem(seed=seed, n_points=1500)
        res = rig_bundle_adjust(
            _perturbed(truth, rng), focal_sigma=0.01, principal_point_sigma_px=4.0
        )
        assert res.pose_cov is not None and res.sigma_px == pytest.approx(
            0.3 * np.sqrt(2) / np.sqrt(2), rel=0.2
        )
        for p in range(len(truth.rig_R)):
            if p == truth.fixed_phone:
                assert np.all(res.pose_cov[p] == 0)  # the gauge
                continue
            ce, ct = -res.rig_R[p].T @ res.rig_t[p], -truth.rig_R[p].T @ truth.rig_t[p]
            J = np.zeros((3, 6))
            for k in range(6):
                d = np.zeros(6)
                d[k] = 1e-6
                R = Rotation.from_rotvec(d[:3]).as_matrix() @ res.rig_R[p]
                J[:, k] = (-R.T @ (res.rig_t[p] + d[3:]) - ce) / 1e-6
            cov = J @ res.pose_cov[p] @ J.T
            err = ce - ct
            inside.append(float(err @ np.linalg.solve(cov, err)) <= 7.81)  # chi2(3), 95 %
    assert 0.8 <= np.mean(inside) <= 1.0, np.mean(inside)


def _rolling(truth: RigBAProblem, omega: np.ndarray, u: np.ndarray, noise_px: float, rng):
    """The truth problem's observations as rolling-shutter views see them: row y of a view is
    read ``readout ((y + 0.5) / H - 1/2)`` after its middle row (wide 20 ms, tele 15 ms, H 336)
    while the rig turns at ``omega`` (rad/s, world) and moves at ``u`` (m/s): the point is seen
    where the middle-row pose sees ``exp(-tau [omega]x) X - tau u`` (the exact rotation)."""
    from scipy.spatial.transform import Rotation

    readout = np.where(truth.intr[:, 0] > 500, 0.015, 0.020)[truth.obs_cam]  # tele: longer f
    oc, X = truth.obs_cam, truth.points[truth.obs_point]
    R = np.einsum("nij,njk->nik", truth.cam_from_rig_R[oc], truth.rig_R[truth.cam_phone[oc]])
    t = (
        np.einsum("nij,nj->ni", truth.cam_from_rig_R[oc], truth.rig_t[truth.cam_phone[oc]])
        + truth.cam_from_rig_t[oc]
    )
    uv = truth.obs_uv.copy()
    for _ in range(3):  # the row decides the instant, the instant the row
        tau = readout * ((uv[:, 1] + 0.5) / 336 - 0.5)
        Xm = Rotation.from_rotvec(-tau[:, None] * omega).apply(X) - tau[:, None] * u
        uv = project(R, t, truth.intr[oc], Xm)
    tau = readout * ((uv[:, 1] + 0.5) / 336 - 0.5)
    return dataclasses.replace(truth, obs_uv=uv + rng.normal(0, noise_px, uv.shape), obs_time=tau)


def test_rolling_shutter_motion_is_recovered():
    """A rig turning at 15 deg/s during the readouts: the rolling-shutter adjustment (one
    velocity for the rig) finds the velocity and poses nearer the truth than a global-shutter
    one, and with no motion it finds (almost) none."""
    truth, rng = _truth_problem(seed=4, n_points=2500, noise_px=0.0)
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    omega, u = np.radians(15.0) * axis, np.array([0.02, -0.01, 0.01])
    shaken = _rolling(truth, omega, u, 0.05, rng)
    start = _perturbed(shaken, rng)
    glob = rig_bundle_adjust(start, max_iterations=100)
    roll = rig_bundle_adjust(start, max_iterations=100, refine_motion=True)
    assert glob.motion is None and roll.motion is not None and roll.motion_cov is not None
    rot_g, centre_g, *_ = _errors(glob, truth)
    rot_r, centre_r, *_ = _errors(roll, truth)
    # (measured: the global-shutter adjustment 1.11 mm off, the rolling-shutter one 0.33 mm;
    # rotations 0.019 and 0.017 deg, the noise's 0.027 deg without any motion)
    assert rot_r < 0.03 and centre_r < 0.5 * centre_g, (rot_g, centre_g, rot_r, centre_r)
    err = np.degrees(np.linalg.norm(roll.motion[:3] - omega))
    assert err < 1.5, (np.degrees(roll.motion[:3]), np.degrees(omega))
    assert np.sqrt(np.trace(roll.motion_cov[:3, :3])) < np.radians(3.0)
    assert np.median(roll.residuals_px) < np.median(glob.residuals_px)
    # the same views read out while the rig stands still: no motion found
    still = _rolling(truth, np.zeros(3), np.zeros(3), 0.05, rng)
    calm = rig_bundle_adjust(_perturbed(still, rng), max_iterations=100, refine_motion=True)
    assert np.degrees(np.linalg.norm(calm.motion[:3])) < 2.0
    # without observation times the option changes nothing
    plain = dataclasses.replace(start, obs_time=None)
    a = rig_bundle_adjust(plain, max_iterations=20)
    b = rig_bundle_adjust(plain, max_iterations=20, refine_motion=True)
    assert b.motion is None and np.array_equal(a.rig_R, b.rig_R) and a.cost == b.cost


def _moving(truth: RigBAProblem, rng, speed: float, noise_px: float = 0.1, spread_ms: float = 8.0):
    """The truth problem with an object moving: the points in one corner of the centre view
    (x/z > 0.15, y/z > 0.15: about a tenth of them), brought along their rays to 3-3.5 m (an
    object in front of the scene), move at ``speed`` m/s, and each phone's views are taken at
    its own instant (uniform over ``spread_ms``). Returns (the problem, its points the static
    ones at time 0, with ``obs_body_time`` and ``point_body`` 0 on the object, -1 elsewhere;
    the velocity)."""
    f = truth.fixed_phone
    Xc = truth.points @ truth.rig_R[f].T + truth.rig_t[f]
    obj = (Xc[:, 0] / Xc[:, 2] > 0.15) & (Xc[:, 1] / Xc[:, 2] > 0.15)
    Xc[obj] *= (rng.uniform(3.0, 3.5, obj.sum()) / Xc[obj, 2])[:, None]
    truth = dataclasses.replace(truth, points=(Xc - truth.rig_t[f]) @ truth.rig_R[f])
    v = speed * np.array([1.0, 0.2, 0.5]) / np.linalg.norm([1.0, 0.2, 0.5])
    t_phone = rng.uniform(-0.5, 0.5, len(truth.rig_R)) * spread_ms * 1e-3
    tb = t_phone[truth.cam_phone[truth.obs_cam]]
    oc = truth.obs_cam
    R = np.einsum("nij,njk->nik", truth.cam_from_rig_R[oc], truth.rig_R[truth.cam_phone[oc]])
    t = (
        np.einsum("nij,nj->ni", truth.cam_from_rig_R[oc], truth.rig_t[truth.cam_phone[oc]])
        + truth.cam_from_rig_t[oc]
    )
    X = truth.points[truth.obs_point] + np.where(obj[truth.obs_point, None], tb[:, None] * v, 0.0)
    uv = project(R, t, truth.intr[oc], X) + rng.normal(0, noise_px, (len(oc), 2))
    prob = dataclasses.replace(truth, obs_uv=uv, obs_body_time=tb, point_body=np.where(obj, 0, -1))
    return prob, v


def test_a_moving_bodys_velocity_is_recovered():
    """An object moving at 1.5 m/s while the phones' instants spread over 8 ms: the static
    adjustment is pulled off the truth; the multi-body one (the object's velocity as three more
    unknowns) finds the velocity and the poses as if nothing had moved, and its velocity
    covariance covers the error."""
    truth, rng = _truth_problem(seed=5, n_points=2500, noise_px=0.0)
    prob, v = _moving(truth, rng, 1.5)
    start = _perturbed(prob, rng)
    static = rig_bundle_adjust(dataclasses.replace(start, point_body=None), max_iterations=100)
    multi = rig_bundle_adjust(start, max_iterations=100)
    assert static.body_velocity is None and multi.body_velocity.shape == (1, 3)
    rot_s, centre_s, *_ = _errors(static, truth)
    rot_m, centre_m, *_ = _errors(multi, truth)
    # (measured: static 0.66 mm / 0.094 deg off, multi-body 0.19 mm / 0.0075 deg; the velocity
    # 0.04 m/s off at chi2 0.4; the still body's 0.08 m/s at chi2 1.6)
    assert centre_m < 0.4 * centre_s and rot_m < 0.25 * rot_s, (centre_s, centre_m, rot_s, rot_m)
    err = multi.body_velocity[0] - v
    assert np.linalg.norm(err) < 0.1 * np.linalg.norm(v), (multi.body_velocity, v)
    C = multi.body_cov[0, :, 0]
    assert C.shape == (3, 3) and float(err @ np.linalg.solve(C, err)) < 16.3  # chi2(3) 0.1 %
    # a body that did not move gets (about) no velocity
    still, _ = _moving(truth, rng, 0.0)
    calm = rig_bundle_adjust(_perturbed(still, rng), max_iterations=100)
    w, Cw = calm.body_velocity[0], calm.body_cov[0, :, 0]
    assert np.linalg.norm(w) < 0.2 and float(w @ np.linalg.solve(Cw, w)) < 16.3, (w, Cw)
    # without instants the bodies are ignored
    plain = rig_bundle_adjust(dataclasses.replace(start, obs_body_time=None), max_iterations=20)
    assert plain.body_velocity is None
