"""Rig bundle adjustment with priors on the intrinsics (numpy / scipy; the normal equations in numba).

Why hand-written: pycolmap's bundle adjuster can hold a camera's intrinsics constant
or let them float, but it has no prior term on them (COLMAP's pose-prior adjuster is
for camera positions only). On a rig of five near-parallel phones the principal
point trades against rotation and the focal length against depth; with the
intrinsics free, bundle adjustment can slide along that valley far from a factory
calibration (measured: principal points 20-60 px off at a mean reprojection error
of 0.5 px). A Gaussian prior from the manifest's prior intrinsics closes the valley.

Model: each phone ``p`` has a pose ``rig_from_world`` (its wide camera's frame);
camera ``c`` of phone ``p`` sees ``cam_from_world = cam_from_rig[c] @ rig_from_world[p]``
with ``cam_from_rig`` held constant (the known metric wide<->tele offset that fixes the
scale). Intrinsics are ``(f, cx, cy, k1, k2)`` per camera (pixel centres at integer
coordinates): focal length, principal point and COLMAP's radial distortion
(``x_d = x (1 + k1 r^2 + k2 r^4) + tangential``, on normalised coordinates); a camera's
aspect ratio ``fy / fx`` and tangential terms ``p1, p2`` (COLMAP's OPENCV model) are held
at their initial values, and a camera without distortion keeps ``k1 = k2 = 0``.
Residuals: reprojection errors in pixels (a robust loss, soft-L1 or Cauchy, scale ``loss_scale_px``)
and the priors ``(f - f0) / (sigma_f f0)``, ``(c - c0) / sigma_c``, ``(k - k0) / sigma_k``.
The gauge is fixed by holding one phone's pose constant.

Rolling shutter (``obs_time`` given, ``refine_motion``): a phone's sensor reads its rows out one
after the other, so each observation was taken at its own instant ``tau`` (s, relative to its
view's middle row), while the rig, held in the hands, moves. The rig's motion during the
readouts is modelled as one constant angular velocity ``omega`` (rad/s) and translational
velocity ``u`` (m/s), both in world coordinates, shared by every phone (the phones are one rigid
rig): a world point ``X`` is seen by the view's pose at its middle row as if it were at
``X - tau (omega x X + u)`` (first order in ``omega tau``, below 3e-3 rad at 15 deg/s over
10 ms). The poses are then the views' poses at their middle rows. This is the constant-velocity
rolling-shutter camera of Meingast, Geyer & Sastry (2005) in the bundle adjustment of Hedborg,
Forssen, Felsberg & Ringaby ("Rolling shutter bundle adjustment", CVPR 2012), with one velocity
for the rig instead of one per view (Hedborg's views are frames of one video; ours are ten
cameras of one rigid rig read out at the same time). Weak zero-mean priors
(``motion_sigma``) keep the six unknowns bounded where the rows do not determine them.

Moving bodies (``point_body`` and ``obs_body_time`` given): a rig's phones are triggered a few
milliseconds apart, so an object moving through the scene is in a different place in each
phone's images. Points of body ``b`` (``point_body == b``) move at one constant velocity
``v_b`` (m/s, world; three unknowns each, weak zero-mean priors of ``body_sigma``): an
observation taken at ``t`` (``obs_body_time``, s, any common origin) sees ``X + t v_b``, then
the rig's motion as above. The points and phone poses are adjusted jointly with the bodies'
velocities: the multi-body bundle adjustment of Ozden, Schindler & Van Gool ("Multibody
structure-from-motion in practice", PAMI 2010) with one linear motion per body over the
instants of one capture, as the constant-velocity model of Hedborg et al. does for the rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

__all__ = ["LOSSES", "RigBAProblem", "RigBAResult", "rig_bundle_adjust", "project"]

# the robust losses of the reprojection residuals (:meth:`_LM.rho`)
LOSSES = ("soft_l1", "cauchy")


@dataclass(frozen=True)
class RigBAProblem:
    """Inputs of :func:`rig_bundle_adjust` (N observations, M points, C cameras, P phones).

    obs_cam (N,) int camera of each observation; obs_point (N,) int point index;
    obs_uv (N, 2) observed pixel (x, y), pixel centres at integers;
    cam_phone (C,) int phone of each camera; cam_from_rig_R (C, 3, 3), cam_from_rig_t (C, 3);
    rig_R (P, 3, 3), rig_t (P, 3): initial ``rig_from_world``; intr (C, 3) or (C, 5): initial
    (f, cx, cy[, k1, k2]) px (k unitless); prior the same shape, NaN = no prior on that value;
    points (M, 3) initial, metres; fixed_phone: the phone whose pose is held constant (gauge);
    distorted (C,) or (C, 2) bool: the cameras (or their k1, k2 each) that may move (None = none);
    aspect (C,) fy / fx and tangential (C, 2) p1, p2, held (None = 1 and 0);
    obs_time (N,) s: each observation's instant relative to its view's middle row (rolling
    shutter; None = global shutter) and motion (6,) the initial (omega rad/s, u m/s), world
    coordinates (None = zero): see the module docstring;
    point_body (M,) int: each point's moving body (-1 = static; None = every point static) and
    obs_body_time (N,) s: each observation's instant for the bodies' motion (any common origin);
    body_velocity (B, 3) m/s the bodies' initial velocities (None = zero).
    """

    obs_cam: np.ndarray
    obs_point: np.ndarray
    obs_uv: np.ndarray
    cam_phone: np.ndarray
    cam_from_rig_R: np.ndarray
    cam_from_rig_t: np.ndarray
    rig_R: np.ndarray
    rig_t: np.ndarray
    intr: np.ndarray
    prior: np.ndarray
    points: np.ndarray
    fixed_phone: int
    distorted: np.ndarray | None = None
    aspect: np.ndarray | None = None
    tangential: np.ndarray | None = None
    obs_time: np.ndarray | None = None
    motion: np.ndarray | None = None
    point_body: np.ndarray | None = None
    obs_body_time: np.ndarray | None = None
    body_velocity: np.ndarray | None = None


def _pad5(a: np.ndarray, fill: float) -> np.ndarray:
    a = np.asarray(a, float)
    if a.shape[1] == 5:
        return a.copy()
    return np.concatenate([a, np.full((len(a), 5 - a.shape[1]), fill)], axis=1)


@dataclass(frozen=True)
class RigBAResult:
    rig_R: np.ndarray  # (P, 3, 3)
    rig_t: np.ndarray  # (P, 3)
    intr: np.ndarray  # (C, 3) or (C, 5) as the problem's: f, cx, cy[, k1, k2]
    points: np.ndarray  # (M, 3)
    residuals_px: np.ndarray  # (N,) reprojection error norms at the solution
    cost: float
    iterations: int
    success: bool
    message: str
    # the solution's covariance (Gauss-Newton at the minimum, points eliminated by the Schur
    # complement, the reprojection residuals scaled by their estimated variance sigma_px^2, the
    # priors at their own sigmas): per phone its pose's (6, 6) (rotation vector rad, then
    # translation m; zeros for the fixed phone, the gauge), and the intrinsics' joint
    # covariance, cameras' cross terms included: [c, :, d, :] is the (5, 5) covariance of camera
    # c's (f, cx, cy, k1, k2) with camera d's (zeros where held); None when the system is singular
    pose_cov: np.ndarray | None = None  # (P, 6, 6)
    sigma_px: float | None = None  # the reprojection residuals' standard deviation, px
    intr_cov_joint: np.ndarray | None = None  # (C, 5, C, 5)
    # (N, 2) the reprojection residuals at the solution, predicted minus observed pixel (x, y)
    residuals_uv: np.ndarray | None = None
    # the rig's motion during the readouts (refine_motion): (omega rad/s, u m/s) in world
    # coordinates and its (6, 6) covariance (formal, as pose_cov); None when not adjusted
    motion: np.ndarray | None = None
    motion_cov: np.ndarray | None = None
    # the moving bodies' velocities (B, 3) m/s, world, and their joint covariance (B, 3, B, 3)
    # (formal, as pose_cov: [b, :, c, :] body b's with body c's); None without bodies
    body_velocity: np.ndarray | None = None
    body_cov: np.ndarray | None = None

    @property
    def intr_cov(self) -> np.ndarray | None:
        """(C, 5, 5) each camera's own intrinsics covariance (the joint one's diagonal blocks)."""
        J = self.intr_cov_joint
        return None if J is None else J[np.arange(len(J)), :, np.arange(len(J))]


def project(R: np.ndarray, t: np.ndarray, intr: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pinhole projection of points X (N, 3) by per-point cameras R (N, 3, 3), t (N, 3),
    intr (N, 3) = (f, cx, cy). Returns (N, 2) pixels; points behind the camera give inf."""
    Xc = np.einsum("nij,nj->ni", R, X) + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = intr[:, :1] * Xc[:, :2] / z[:, None] + intr[:, 1:3]
    uv[z <= 1e-9] = np.inf
    return uv


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack(
        [
            np.stack([z, -v[:, 2], v[:, 1]], -1),
            np.stack([v[:, 2], z, -v[:, 0]], -1),
            np.stack([-v[:, 1], v[:, 0], z], -1),
        ],
        1,
    )


@njit(cache=True, nogil=True)
def _normal_equations(Jv, Jcol, JX, w, r, op, M, K):
    """The Gauss-Newton normal equations, IRLS-weighted, accumulated per observation.

    Jv (N, 2, L) camera-side Jacobian values in columns Jcol (N, L) (-1 = not a column);
    JX (N, 2, 3) d r / d point; w (N,) weights; r (N, 2) residuals px; op (N,) point index.
    Returns Hcc (K, K), gc (K,), Hpp (M, 3, 3), gp (M, 3) and Hcp (K, M, 3): a dense (2N, K)
    Jacobian has 11 non-zero columns a row, and building it (and its products and segment
    sums in numpy) was 10x slower than this loop."""
    N, _, L = Jv.shape
    Hcc = np.zeros((K, K))
    gc = np.zeros(K)
    Hpp = np.zeros((M, 3, 3))
    gp = np.zeros((M, 3))
    Hcp = np.zeros((K, M, 3))
    for n in range(N):
        m = op[n]
        wn = w[n]
        r0 = r[n, 0]
        r1 = r[n, 1]
        for b in range(3):
            x0 = wn * JX[n, 0, b]
            x1 = wn * JX[n, 1, b]
            gp[m, b] += x0 * r0 + x1 * r1
            for c in range(3):
                Hpp[m, b, c] += x0 * JX[n, 0, c] + x1 * JX[n, 1, c]
        for a in range(L):
            ca = Jcol[n, a]
            if ca < 0:
                continue
            j0 = wn * Jv[n, 0, a]
            j1 = wn * Jv[n, 1, a]
            gc[ca] += j0 * r0 + j1 * r1
            for b in range(3):
                Hcp[ca, m, b] += j0 * JX[n, 0, b] + j1 * JX[n, 1, b]
            for a2 in range(L):
                cb = Jcol[n, a2]
                if cb >= 0:
                    Hcc[ca, cb] += j0 * Jv[n, 0, a2] + j1 * Jv[n, 1, a2]
    return Hcc, gc, Hpp, gp, Hcp


@njit(cache=True, nogil=True)
def _times_point_blocks(Hcp, Hinv):
    """T (K, M, 3) with T[k, m] = Hcp[k, m] @ Hinv[m] (Hinv (M, 3, 3)); the all-zero
    rows (a camera column that does not see point m: most of them) are skipped."""
    K, M, _ = Hcp.shape
    T = np.zeros_like(Hcp)
    for k in range(K):
        for m in range(M):
            a0 = Hcp[k, m, 0]
            a1 = Hcp[k, m, 1]
            a2 = Hcp[k, m, 2]
            if a0 == 0.0 and a1 == 0.0 and a2 == 0.0:
                continue
            for c in range(3):
                T[k, m, c] = a0 * Hinv[m, 0, c] + a1 * Hinv[m, 1, c] + a2 * Hinv[m, 2, c]
    return T


def rig_bundle_adjust(
    prob: RigBAProblem,
    *,
    focal_sigma: float = 0.01,
    principal_point_sigma_px: float = 4.0,
    refine_focal: bool = True,
    refine_principal_point: bool = True,
    refine_distortion: bool = True,
    distortion_sigma: float = 0.02,
    refine_poses: bool = True,
    loss_scale_px: float = 1.0,
    max_iterations: int = 50,
    tol: float = 1e-9,
    refine_motion: bool = False,
    motion_sigma: tuple[float, float] = (math.radians(30.0), 0.3),
    loss: str = "soft_l1",
    body_sigma: float = 10.0,
) -> RigBAResult:
    """Minimise reprojection error + intrinsic priors over phone poses, intrinsics and points.

    Levenberg-Marquardt with the points eliminated by the Schur complement (the reduced
    camera system has at most 6 (P - 1) + 5 C unknowns, solved densely), and the robust
    ``loss`` (:data:`LOSSES`: ``"soft_l1"`` or ``"cauchy"``) by iteratively reweighted least
    squares. ``focal_sigma`` is relative
    (0.01 = 1 %), ``principal_point_sigma_px`` in pixels, ``distortion_sigma`` absolute (on k1
    and k2 of the ``distorted`` cameras); ``inf`` (or ``<= 0``) switches that prior off.
    ``refine_poses = False`` (with every ``refine_*`` False) only re-triangulates the points.
    Stops when the relative cost decrease falls below ``tol``. ``refine_motion`` (with the
    problem's ``obs_time``): also the rig's motion during the rolling-shutter readouts, with
    zero-mean priors of ``motion_sigma`` = (angular rad/s, translational m/s) on each axis.
    With the problem's ``point_body``: also each moving body's velocity, zero-mean priors of
    ``body_sigma`` (m/s) on each axis.
    """
    lm = _LM(
        prob,
        focal_sigma,
        principal_point_sigma_px,
        refine_focal,
        refine_principal_point,
        refine_distortion,
        distortion_sigma,
        refine_poses,
        loss_scale_px,
        refine_motion,
        motion_sigma,
        loss,
        body_sigma,
    )
    rig_R, rig_t = prob.rig_R.astype(float).copy(), prob.rig_t.astype(float).copy()
    intr, X = _pad5(prob.intr, 0.0), prob.points.astype(float).copy()
    # the rig's motion (6) then the bodies' velocities (3 B): zeros where not adjusted
    mo = np.zeros(6 + 3 * lm.B)
    if prob.motion is not None and lm.n_motion:
        mo[:6] = np.asarray(prob.motion, float)
    if prob.body_velocity is not None and lm.B:
        mo[6:] = np.asarray(prob.body_velocity, float).reshape(-1)[: 3 * lm.B]
    cost, r, s, Y, Xc, zs, pr = lm.evaluate(rig_R, rig_t, intr, X, mo)
    lam, it, success, message = 1e-4, 0, False, "max iterations reached"
    for it in range(1, max_iterations + 1):  # noqa: B007 - `it` is the count reported after the loop
        eqs = lm.normal_equations(s, r, intr, Xc, zs, Y, rig_R, rig_t, pr, X=X, motion=mo)
        (ncost, *new_state), lam = lm.damped_step(eqs, lam, cost, rig_R, rig_t, intr, X, mo)
        if ncost >= cost:
            success, message = True, "converged (no further decrease)"
            break
        rel = (cost - ncost) / max(cost, 1e-30)
        rig_R, rig_t, intr, X, mo, r, s, Y, Xc, zs, pr = new_state
        cost = ncost
        lam = max(lam / 3, 1e-9)
        if rel < tol:
            success, message = True, f"converged (relative decrease {rel:.1e})"
            break
    pose_cov, intr_joint, sigma_px, motion_cov, body_cov = lm.covariance(
        s, r, intr, Xc, zs, Y, rig_R, rig_t, X, mo
    )
    res_px = np.empty(lm.N)
    res_px[lm.order] = np.sqrt(s)
    res_uv = np.empty((lm.N, 2))
    res_uv[lm.order] = r
    # the intrinsics in the shape they came in: (C, 3) without distortion columns
    intr_out = intr[:, : np.asarray(prob.intr).shape[1]]
    return RigBAResult(
        rig_R,
        rig_t,
        intr_out,
        X,
        res_px,
        float(cost),
        it,
        success,
        message,
        pose_cov,
        sigma_px,
        intr_joint,
        res_uv,
        mo[:6].copy() if lm.n_motion else None,
        motion_cov,
        mo[6:].reshape(lm.B, 3).copy() if lm.B else None,
        body_cov,
    )


class _LM:
    """The fixed parts of one rig adjustment: the unknowns' layout (free phones' poses, the
    refined intrinsics' columns), the priors, the observations sorted by point; and its steps:
    the cost, the normal equations, a damped Schur-complement step."""

    def __init__(
        self,
        prob: RigBAProblem,
        focal_sigma,
        principal_point_sigma_px,
        refine_focal,
        refine_principal_point,
        refine_distortion,
        distortion_sigma,
        refine_poses,
        loss_scale_px,
        refine_motion=False,
        motion_sigma=(math.radians(30.0), 0.3),
        loss="soft_l1",
        body_sigma=10.0,
    ):
        if loss not in LOSSES:
            raise ValueError(f"unknown loss {loss!r} (known: {', '.join(LOSSES)})")
        self.loss = loss
        self.prob = prob
        C, P, M, N = len(prob.intr), len(prob.rig_R), len(prob.points), len(prob.obs_cam)
        self.M, self.N = M, N
        cam_phone = np.asarray(prob.cam_phone)
        self.free = free = [p for p in range(P) if p != prob.fixed_phone] if refine_poses else []
        self.slot = slot = -np.ones(P, int)
        slot[free] = np.arange(len(free))
        distorted = (
            np.zeros((C, 2), bool) if prob.distorted is None else np.asarray(prob.distorted, bool)
        )
        if distorted.ndim == 1:  # (C,): both radial terms
            distorted = np.repeat(distorted[:, None], 2, axis=1)
        aspect = np.ones(C) if prob.aspect is None else np.asarray(prob.aspect, float)
        tang = np.zeros((C, 2)) if prob.tangential is None else np.asarray(prob.tangential, float)
        self.mask = mask = np.zeros((C, 5), bool)
        mask[:, 0] = refine_focal
        mask[:, 1:3] = refine_principal_point
        mask[:, 3:5] = refine_distortion & distorted
        self.n_pose = n_pose = 6 * len(free)
        self.intr_col = intr_col = -np.ones((C, 5), int)
        intr_col[mask] = n_pose + np.arange(int(mask.sum()))
        # the rig's motion during the readouts: six columns after the intrinsics
        tau = None if prob.obs_time is None else np.asarray(prob.obs_time, float)
        self.n_motion = 6 if (refine_motion and tau is not None and np.any(tau != 0)) else 0
        self.motion_col = n_pose + int(mask.sum())
        self.motion_sig = np.repeat(np.asarray(motion_sigma, float), 3)
        # the moving bodies' velocities: three columns each after the motion's
        pb = None if prob.point_body is None else np.asarray(prob.point_body, int)
        tb = None if prob.obs_body_time is None else np.asarray(prob.obs_body_time, float)
        self.B = int(pb.max()) + 1 if pb is not None and tb is not None and len(pb) else 0
        self.B = max(self.B, 0)
        self.body_col = self.motion_col + self.n_motion
        self.K = self.body_col + 3 * self.B
        self.body_sig = float(body_sigma)
        prior5 = _pad5(prob.prior, np.nan)
        sig = np.stack(
            [
                focal_sigma * np.abs(np.nan_to_num(prior5[:, 0], nan=1.0)),
                np.full(C, principal_point_sigma_px, float),
                np.full(C, principal_point_sigma_px, float),
                np.full(C, distortion_sigma, float),
                np.full(C, distortion_sigma, float),
            ],
            1,
        )
        self.use_prior = use_prior = mask & np.isfinite(prior5) & np.isfinite(sig) & (sig > 0)
        self.prior_col = intr_col[use_prior]
        self.prior_val = np.nan_to_num(prior5)[use_prior]
        self.prior_sig = sig[use_prior]
        # observations sorted by point, for segment sums
        self.order = order = np.argsort(prob.obs_point, kind="stable")
        self.oc, self.op, self.uv = prob.obs_cam[order], prob.obs_point[order], prob.obs_uv[order]
        op = self.op
        seg = np.flatnonzero(np.r_[True, op[1:] != op[:-1]])
        if len(seg) != M or not np.array_equal(op[seg], np.arange(M)):
            raise ValueError("every point needs at least one observation")
        self.ophone = cam_phone[self.oc]
        self.oslot = slot[self.ophone]
        self.s0 = loss_scale_px**2
        self.o_aspect, self.o_p = aspect[self.oc], tang[self.oc]
        self.otau = np.zeros(N) if tau is None or not self.n_motion else tau[order]
        self.obody = pb[op] if self.B else np.full(N, -1)
        self.otb = np.where(self.obody >= 0, tb[order], 0.0) if self.B else np.zeros(N)

    def rho(self, s: np.ndarray) -> np.ndarray:
        """The loss of squared residual norms ``s`` (px^2), scale ``s0 = loss_scale_px^2``:
        soft-L1 ``2 s0 (sqrt(1 + s/s0) - 1)`` or Cauchy ``s0 log(1 + s/s0)`` (Ceres's
        ``SoftLOneLoss`` and ``CauchyLoss``); both ~``s`` for small residuals."""
        s0 = self.s0
        if self.loss == "cauchy":
            return s0 * np.log1p(s / s0)
        return 2 * s0 * (np.sqrt(1 + s / s0) - 1)

    def weight(self, s: np.ndarray) -> np.ndarray:
        """IRLS weight ``rho'(s)`` of :meth:`rho` (soft-L1 ``1/sqrt(1 + s/s0)``, Cauchy
        ``1/(1 + s/s0)``: a residual far beyond the scale pulls with a vanishing force)."""
        if self.loss == "cauchy":
            return 1 / (1 + s / self.s0)
        return 1 / np.sqrt(1 + s / self.s0)

    def body_moved(self, X, motion):
        """The observations' points where their bodies are at the observations' instants
        (N, 3): ``X + t v_b`` (``X[op]`` itself for a static point)."""
        Xo = X[self.op]
        if not self.B:
            return Xo
        V = np.vstack([motion[6:].reshape(self.B, 3), np.zeros((1, 3))])  # row -1: static
        return Xo + self.otb[:, None] * V[self.obody]

    def moved(self, X, motion):
        """The observations' points as their views' middle-row poses see them (N, 3):
        ``Xb - tau (omega x Xb + u)`` with ``Xb`` :meth:`body_moved`'s; ``Xb`` itself without
        the motion unknowns."""
        Xo = self.body_moved(X, motion)
        if not self.n_motion:
            return Xo
        return Xo - self.otau[:, None] * (np.cross(motion[:3], Xo) + motion[3:6])

    def lens(self, ic, Xc, zs):
        """Normalised xn, r2, distorted xd (N, 2) and the predicted pixels (N, 2)."""
        o_p, o_aspect = self.o_p, self.o_aspect
        xn = Xc[:, :2] / zs[:, None]
        r2 = np.sum(xn * xn, 1)
        radial = ic[:, 3] * r2 + ic[:, 4] * r2 * r2
        x, y = xn[:, 0], xn[:, 1]
        p1, p2 = o_p[:, 0], o_p[:, 1]
        xd = np.stack(
            [
                x * (1 + radial) + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * (1 + radial) + 2 * p2 * x * y + p1 * (r2 + 2 * y * y),
            ],
            1,
        )
        f = ic[:, 0]
        pred = np.stack([f * xd[:, 0] + ic[:, 1], o_aspect * f * xd[:, 1] + ic[:, 2]], 1)
        return xn, r2, radial, xd, pred

    def evaluate(self, rig_R, rig_t, intr, X, motion=None):
        """The cost (the robust loss of the reprojection errors + the priors) and what the next
        linearisation needs: residuals (N, 2), squared norms, rig- and camera-frame points."""
        prob, ophone, oc = self.prob, self.ophone, self.oc
        Y = np.einsum("nij,nj->ni", rig_R[ophone], self.moved(X, motion)) + rig_t[ophone]
        Xc = np.einsum("nij,nj->ni", prob.cam_from_rig_R[oc], Y) + prob.cam_from_rig_t[oc]
        z = Xc[:, 2]
        zs = np.where(z > 1e-6, z, 1e-6)
        r = self.lens(intr[oc], Xc, zs)[4] - self.uv
        r[z <= 1e-6] = 1e3  # behind the camera: a large, bounded penalty
        s = np.sum(r * r, 1)
        pr = (intr[self.use_prior] - self.prior_val) / self.prior_sig
        if self.n_motion:  # the motion's priors after the intrinsics', then the bodies'
            pr = np.concatenate([pr, motion[:6] / self.motion_sig])
        if self.B:
            pr = np.concatenate([pr, motion[6:] / self.body_sig])
        cost = 0.5 * np.sum(self.rho(s)) + 0.5 * np.sum(pr * pr)
        return cost, r, s, Y, Xc, zs, pr

    def normal_equations(
        self, s, r, intr, Xc, zs, Y, rig_R, rig_t, pr, priors: bool = True, X=None, motion=None
    ):
        """The IRLS-weighted normal equations at the current estimate, the priors added
        (``priors``): ``(Hcc, gc, Hpp, gp, Hcp)`` (camera block, point blocks, their coupling).
        ``X`` (M, 3) and ``motion`` (6,) are needed with the motion unknowns."""
        prob, oc, ophone, oslot, N = self.prob, self.oc, self.ophone, self.oslot, self.N
        o_p, o_aspect = self.o_p, self.o_aspect
        w = self.weight(s)  # the loss's IRLS weight
        ic = intr[oc]
        f = ic[:, 0]
        iz = 1 / zs
        xn, r2, radial, xd, _ = self.lens(ic, Xc, zs)
        x, y = xn[:, 0], xn[:, 1]
        g = ic[:, 3] + 2 * ic[:, 4] * r2  # d radial / d r2
        p1, p2 = o_p[:, 0], o_p[:, 1]
        Dd = np.empty((N, 2, 2))  # d x_d / d x_n
        Dd[:, 0, 0] = 1 + radial + 2 * x * x * g + 2 * p1 * y + 6 * p2 * x
        Dd[:, 0, 1] = 2 * x * y * g + 2 * p1 * x + 2 * p2 * y
        Dd[:, 1, 0] = Dd[:, 0, 1]
        Dd[:, 1, 1] = 1 + radial + 2 * y * y * g + 2 * p2 * x + 6 * p1 * y
        Dn = np.zeros((N, 2, 3))  # d x_n / d Xc
        Dn[:, 0, 0] = iz
        Dn[:, 1, 1] = iz
        Dn[:, 0, 2] = -x * iz
        Dn[:, 1, 2] = -y * iz
        Fd = np.stack([f, o_aspect * f], 1)[:, :, None]  # diag(f, a f)
        A = Fd * (Dd @ Dn)  # (N, 2, 3) d r / d Xc
        AR = A @ prob.cam_from_rig_R[oc]  # (N, 2, 3) d r / d Y
        JX = AR @ rig_R[ophone]  # d r / d X (d r / d X_moved with the motion unknowns)
        # the camera-side Jacobian, compact: per observation its pose columns (6, none for
        # the fixed phone), its camera's intrinsic columns (5, -1 where held), the motion's (6)
        # and its point's body's velocity (3, -1 for a static point)
        L = 11 + self.n_motion + (3 if self.B else 0)
        Jv = np.zeros((N, 2, L))
        Jcol = np.full((N, L), -1, np.int64)
        if self.n_motion:
            tau = self.otau[:, None, None]
            Xb = self.body_moved(X, motion)
            # X_moved = Xb + tau [Xb]x omega - tau u: d / d omega = tau [Xb]x, d / d u = -tau I
            Jv[:, :, 11:14] = JX @ (tau * _skew(Xb))
            Jv[:, :, 14:17] = -tau * JX
            Jcol[:, 11:17] = self.motion_col + np.arange(6)
            # d X_moved / d Xb = I - tau [omega]x
            JX = JX - tau * (JX @ _skew(np.broadcast_to(motion[:3], (N, 3))))
        if self.B:
            # Xb = X + t v_b: d r / d v_b = t d r / d Xb, d Xb / d X = I
            b0, moving = 11 + self.n_motion, self.obody >= 0
            Jv[:, :, b0 : b0 + 3] = self.otb[:, None, None] * JX
            Jcol[moving, b0 : b0 + 3] = (
                self.body_col + 3 * self.obody[moving, None] + np.arange(3)[None]
            )
        if self.n_pose:
            Jv[:, :, 0:3] = AR @ (-_skew(Y - rig_t[ophone]))  # rotation: d r / d rotvec at R0 X
            Jv[:, :, 3:6] = AR
            Jcol[:, :6] = np.where(oslot[:, None] >= 0, 6 * oslot[:, None] + np.arange(6), -1)
        Jv[:, 0, 6] = xd[:, 0]
        Jv[:, 1, 6] = o_aspect * xd[:, 1]
        Jv[:, 0, 7] = 1
        Jv[:, 1, 8] = 1
        Jv[:, :, 9] = Fd[:, :, 0] * xn * r2[:, None]
        Jv[:, :, 10] = Fd[:, :, 0] * xn * (r2 * r2)[:, None]
        Jcol[:, 6:11] = self.intr_col[oc]
        Hcc, gc, Hpp, gp, Hcp = _normal_equations(Jv, Jcol, JX, w, r, self.op, self.M, self.K)
        if priors:
            cols, sig = self.prior_columns()
            Hcc[cols, cols] += 1 / sig**2
            gc[cols] += pr / sig
        return Hcc, gc, Hpp, gp, Hcp

    def prior_columns(self) -> tuple[np.ndarray, np.ndarray]:
        """The columns with a prior and their sigmas, in the order of ``pr``."""
        cols, sig = [self.prior_col], [self.prior_sig]
        if self.n_motion:
            cols.append(self.motion_col + np.arange(6))
            sig.append(self.motion_sig)
        if self.B:
            cols.append(self.body_col + np.arange(3 * self.B))
            sig.append(np.full(3 * self.B, self.body_sig))
        return np.concatenate(cols), np.concatenate(sig)

    def covariance(self, s, r, intr, Xc, zs, Y, rig_R, rig_t, X=None, motion=None):
        """The covariance of the camera unknowns at the solution, ``(pose_cov (P, 6, 6),
        intr_cov (C, 5, C, 5) joint, sigma_px, motion_cov (6, 6) or None, body_cov (B, 3, B, 3)
        joint or None)``:
        ``(S / sigma^2 + P)^-1`` with ``S`` the reduced camera system of the reprojection
        terms (IRLS-weighted, points eliminated), ``sigma^2`` their weighted residual
        variance over the degrees of freedom, ``P`` the priors' information.
        (Triggs et al., "Bundle adjustment: a modern synthesis", 2000, section 10.)"""
        K, M, N = self.K, self.M, self.N
        P, C = len(self.prob.rig_R), len(self.prob.intr)
        pose_cov, intr_cov = np.zeros((P, 6, 6)), np.zeros((C, 5, C, 5))
        w = self.weight(s)
        dof = max(1, 2 * N - K - 3 * M)
        sigma2 = max(float(np.sum(w * s) / dof), 1e-12)
        if not K:
            return pose_cov, intr_cov, math.sqrt(sigma2), None, None
        Hcc, _, Hpp, _, Hcp = self.normal_equations(
            s, r, intr, Xc, zs, Y, rig_R, rig_t, None, priors=False, X=X, motion=motion
        )
        Hpp_inv = np.linalg.inv(Hpp + 1e-12 * np.eye(3)[None])
        T2 = _times_point_blocks(Hcp, Hpp_inv).reshape(K, 3 * M)
        S = (Hcc - T2 @ Hcp.reshape(K, 3 * M).T) / sigma2
        cols, sig = self.prior_columns()
        S[cols, cols] += 1 / sig**2
        try:
            cov = np.linalg.inv(S + 1e-12 * np.eye(K))
        except np.linalg.LinAlgError:
            return None, None, math.sqrt(sigma2), None, None
        for p in self.free:
            i = 6 * self.slot[p]
            pose_cov[p] = cov[i : i + 6, i : i + 6]
        for c in range(C):
            for d in range(C):
                ci, di = self.intr_col[c], self.intr_col[d]
                a, b = np.flatnonzero(ci >= 0), np.flatnonzero(di >= 0)
                intr_cov[c, :, d][np.ix_(a, b)] = cov[np.ix_(ci[a], di[b])]
        m = self.motion_col
        motion_cov = cov[m : m + 6, m : m + 6].copy() if self.n_motion else None
        b = self.body_col
        body_cov = (
            cov[b : b + 3 * self.B, b : b + 3 * self.B].reshape(self.B, 3, self.B, 3).copy()
            if self.B
            else None
        )
        return pose_cov, intr_cov, math.sqrt(sigma2), motion_cov, body_cov

    def damped_step(self, eqs, lam, cost, rig_R, rig_t, intr, X, motion):
        """A Levenberg-Marquardt step: the reduced camera system (the points eliminated by the
        Schur complement) solved with damping ``lam``, raised until the cost decreases (or
        past 1e8). Returns ``((cost, R, t, intr, X, motion, r, s, Y, Xc, zs, pr), lam)``."""
        Hcc, gc, Hpp, gp, Hcp = eqs
        K, M = self.K, self.M
        Hcp2 = Hcp.reshape(K, 3 * M)  # (K, M, 3): the reduced system by one matrix product
        while True:
            Hcc_d = Hcc + lam * np.diag(np.diag(Hcc)) + 1e-12 * np.eye(K)
            Hpp_d = Hpp + lam * Hpp * np.eye(3)[None] + 1e-12 * np.eye(3)[None]
            try:
                Hpp_inv = np.linalg.inv(Hpp_d)
                if K:
                    T2 = _times_point_blocks(Hcp, Hpp_inv).reshape(K, 3 * M)
                    S = Hcc_d - T2 @ Hcp2.T
                    dc = np.linalg.solve(S, -gc + T2 @ gp.ravel())
                    back = (Hcp2.T @ dc).reshape(M, 3)
                else:
                    dc, back = np.zeros(0), 0.0
            except np.linalg.LinAlgError:
                # a system singular in floating point: more damping, as for a step that failed
                lam *= 4
                if lam > 1e8:
                    raise
                continue
            dp = np.einsum("mbc,mc->mb", Hpp_inv, -gp - back)
            nR, nt, ni = rig_R.copy(), rig_t.copy(), intr.copy()
            for p in self.free:
                d = dc[6 * self.slot[p] : 6 * self.slot[p] + 6]
                nR[p] = Rotation.from_rotvec(d[:3]).as_matrix() @ rig_R[p]
                nt[p] = rig_t[p] + d[3:]
            ni[self.mask] = intr[self.mask] + dc[self.n_pose : self.motion_col]
            nm = motion.copy()
            if self.n_motion:
                nm[:6] += dc[self.motion_col : self.motion_col + 6]
            if self.B:
                nm[6:] += dc[self.body_col : self.K]
            nX = X + dp
            ncost, nr, ns, nY, nXc, nzs, npr = self.evaluate(nR, nt, ni, nX, nm)
            if ncost < cost:
                break
            lam *= 4
            if lam > 1e8:
                break
        return (ncost, nR, nt, ni, nX, nm, nr, ns, nY, nXc, nzs, npr), lam
