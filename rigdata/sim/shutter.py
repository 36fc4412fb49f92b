"""Rolling-shutter readout under handheld shake for ``rigdata simulate --realism rolling``
(issue 26).

A phone's CMOS sensor does not expose all its rows at once: it reads them out one after the
other, top to bottom, over its readout time (Android's ``SENSOR_ROLLING_SHUTTER_SKEW``). A rig
held in the hands never stands still, so every row of a view is taken from a slightly different
pose, and a view is no longer a pinhole image. What this module models (Meingast, Geyer &
Sastry 2005; Hedborg et al. 2012 use the same constant-velocity model of the camera during one
readout):

- :func:`draw`: the rig's shake, a constant angular velocity of :data:`ANGULAR_DEG_S`
  (0.5-3 deg/s, about a random axis: a rig held still by hand) about the centre phone's wide
  camera, and a constant translational velocity of up to :data:`LINEAR_MPS` (3 cm/s) in a
  random direction;
- :data:`READOUT_MS`: each camera's readout time (wide 20 ms, as the raw metadata of
  :mod:`rigdata.sim.phones` states; tele 15 ms), recorded per view in the capture's
  ``metadata.frames`` (``rolling_shutter_skew_ns``) as a phone records it;
- :func:`row_times`: row ``y`` of a view is exposed ``readout (y + 0.5) / H`` after its phone's
  exposure starts (plus half the exposure time with ``--realism blur``);
- :func:`row_poses`: the camera's pose at every row's instant (:class:`RowPoses`, which the
  renderer traces row by row) and :func:`mid_pose`, its pose at the middle row's instant: the
  view's truth calibration, the global-shutter pose closest to what it saw;
- :func:`rolling_mask`: the pixels whose truth point the mid pose would image more than
  :data:`MASK_PX` (0.5 px) away: ``truth/masks/rolling_<view>.png``.

The truth stays exact: each pixel's truth depth is the z of the surface point its own row's
ray hits, in that row's camera frame (within 0.1 mm of the mid pose's frame at these speeds).
Not modelled: the shake's blur within one exposure (up to 0.05 deg at 3 deg/s and 16 ms), and
a moving object's position changing from row to row (it is where its phone's trigger puts it,
:mod:`rigdata.sim.motion`).

Layer: ``sim``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from rigdata.geometry.camera import Camera, Pose

__all__ = [
    "ANGULAR_DEG_S",
    "LINEAR_MPS",
    "MASK_PX",
    "READOUT_MS",
    "RowPoses",
    "ShakePlan",
    "draw",
    "mid_pose",
    "rolling_mask",
    "row_poses",
    "row_times",
]

#: the rig's angular speed while held by hand, deg/s
ANGULAR_DEG_S = (0.5, 3.0)
#: the rig's largest translational speed while held by hand, m/s
LINEAR_MPS = 0.03
#: each camera's rolling-shutter readout time (top row to bottom row), ms
READOUT_MS = {"wide": 20.0, "tele": 15.0}
#: a pixel is in truth/masks/rolling_ when the mid pose would image its point this far away, px
MASK_PX = 0.5


@dataclass(frozen=True)
class ShakePlan:
    """The rig's motion during a capture: ``omega_rad_s`` (3,) world-frame angular velocity
    (rad/s) about ``pivot`` (3,) world point (m), ``velocity_mps`` (3,) world frame (m/s);
    constant over the capture. Time 0 is the rig's reference instant (the poses of the rig as
    built)."""

    omega_rad_s: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    pivot: tuple[float, float, float]

    def rig_motion_inverse(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``M(t)^-1`` for times ``t`` (N,) s, where ``M(t)`` moves a point fixed to the rig
        from where it was at time 0 to where it is at ``t``: ``M(t) X = R(t) (X - c) + c + v t``.
        Returns R (N, 3, 3), t (N, 3) of ``X -> R X + t``."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        R = Rotation.from_rotvec(np.outer(t, self.omega_rad_s)).as_matrix()  # (N, 3, 3)
        Rt = np.transpose(R, (0, 2, 1))
        c = np.asarray(self.pivot)
        shift = c[None] + np.outer(t, self.velocity_mps)  # c + v t
        return Rt, c[None] - np.einsum("nij,nj->ni", Rt, shift)

    def to_json(self) -> dict:
        w = np.asarray(self.omega_rad_s)
        return {
            "angular_velocity_deg_s": [float(v) for v in np.degrees(w)],
            "angular_speed_deg_s": float(np.degrees(np.linalg.norm(w))),
            "velocity_mps": [float(v) for v in self.velocity_mps],
            "speed_mps": float(np.linalg.norm(self.velocity_mps)),
            "pivot": [float(v) for v in self.pivot],
            "readout_ms": dict(READOUT_MS),
            "model": "constant angular and linear velocity; each row at its own instant",
        }


@dataclass(frozen=True)
class RowPoses:
    """A camera's ``cam_from_world`` per image row: ``R`` (H, 3, 3), ``t`` (H, 3)."""

    R: np.ndarray
    t: np.ndarray

    def row(self, y: int) -> Pose:
        return Pose(self.R[y], self.t[y])


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def draw(rng: np.random.Generator, pivot: np.ndarray, max_deg_s: float = 3.0) -> ShakePlan:
    """The rig's shake (module docstring) about ``pivot`` (3,) world point, m. ``max_deg_s``
    scales both ranges (the default gives :data:`ANGULAR_DEG_S` and :data:`LINEAR_MPS`; 15 is
    a rig carried while walking)."""
    k = max_deg_s / ANGULAR_DEG_S[1]
    w = _unit(rng) * np.radians(rng.uniform(ANGULAR_DEG_S[0] * k, ANGULAR_DEG_S[1] * k))
    v = _unit(rng) * rng.uniform(0.0, LINEAR_MPS * k)
    return ShakePlan(
        tuple(float(x) for x in w), tuple(float(x) for x in v), tuple(float(x) for x in pivot)
    )


def row_times(height: int, role: str, start_s: float, exposure_s: float = 0.0) -> np.ndarray:
    """(H,) s: the middle of every row's exposure, for a view whose exposure starts (its top
    row's) at ``start_s`` and lasts ``exposure_s``."""
    y = np.arange(height, dtype=np.float64)
    return start_s + READOUT_MS[role] / 1000 * (y + 0.5) / height + exposure_s / 2


def _at(plan: ShakePlan, pose0: Pose, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world(t) = cam_from_world(0) M(t)^-1``: R (N, 3, 3), t (N, 3)."""
    Rm, tm = plan.rig_motion_inverse(t)
    R = np.einsum("ij,njk->nik", pose0.R, Rm)
    return R, tm @ pose0.R.T + pose0.t[None]


def row_poses(plan: ShakePlan, pose0: Pose, times_s: np.ndarray) -> RowPoses:
    """The camera of time-0 pose ``pose0`` at every row's instant ``times_s`` (H,) s."""
    R, t = _at(plan, pose0, times_s)
    return RowPoses(R, t)


def mid_pose(plan: ShakePlan, pose0: Pose, times_s: np.ndarray) -> Pose:
    """The camera's pose at its middle row's instant (the view's truth calibration)."""
    R, t = _at(plan, pose0, np.array([times_s[len(times_s) // 2]]))
    return Pose(R[0], t[0])


def rolling_mask(
    cam: Camera, poses: RowPoses, mid: Pose, depth: np.ndarray, px: float = MASK_PX
) -> tuple[np.ndarray, np.ndarray]:
    """Where the rolling shutter moved a view's image: for each pixel (H, W) with truth
    ``depth`` (z in its row's frame, m; 0 = none), the surface point it shows, projected by the
    ``mid`` pose. Returns (mask (H, W) bool: more than ``px`` px away, shift (H, W) float32 px,
    NaN without truth)."""
    H, W = depth.shape
    uv = cam.pixel_grid().reshape(H, W, 2)
    X = cam.unproject(uv.reshape(-1, 2), depth.reshape(-1)).reshape(H, W, 3)
    # world point of each pixel: X_w = R_y^T (X - t_y)
    Xw = np.einsum("yji,yxj->yxi", poses.R, X - poses.t[:, None, :])
    uv2, z2 = cam.project(mid.apply(Xw.reshape(-1, 3)))
    shift = np.linalg.norm(uv2.reshape(H, W, 2) - uv, axis=-1).astype(np.float32)
    shift[(depth <= 0) | ~np.isfinite(depth) | (z2.reshape(H, W) <= 0)] = np.nan
    return np.nan_to_num(shift, nan=0.0) > px, shift
