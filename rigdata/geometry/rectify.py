"""Fusiello rectification of a calibrated camera pair, warp maps, depth -> disparity (pure numpy).

Fusiello, Trucco, Verri, "A compact algorithm for rectification of stereo pairs"
(MVA 2000). Both rectified cameras keep their centres ``c_l, c_r`` and share one
rotation ``R`` (world -> rectified camera, rows ``r1, r2, r3``) and one intrinsic
matrix ``K``:

* ``r1 = (c_r - c_l) / |c_r - c_l|``: the new x axis runs along the baseline,
  from the left camera to the right one, so the left camera is on the left
  whatever the phones' orientation (a baseline vertical in the sensor frame
  gives a rectified frame turned by 90 degrees);
* ``r2 = k x r1`` normalised, with ``k`` the mean of the two old optical axes;
* ``r3 = r1 x r2``.

A rectified pixel ``p`` (homogeneous, pixel centres at integer coordinates)
maps to the source pixel ``K_src R_src R^T K^-1 p`` of either camera; these
maps are W_l and W_r. With this geometry a point at depth ``z`` (in the
rectified frame) appears at ``x_left = x_right + f B / z``: disparities are
positive, ``x_left = x_right + disp_right`` and ``x_right = x_left - disp_left``
(DESIGN.md's convention).

Written by hand because OpenCV's ``stereoRectify`` assumes one shared camera
model per side with its own ``newCameraMatrix`` choice and does not let us pick
one K for two cameras of different focal lengths; it is used as a cross-check
in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose

__all__ = [
    "RectifiedPair",
    "fusiello_rotation",
    "rectify_pair",
    "rect_to_source_homography",
    "warp_map",
    "resample_depth",
    "depth_to_rectified_disparity",
    "vertical_error_sigma",
]


@dataclass(frozen=True)
class RectifiedPair:
    """The rectified geometry of a left/right pair.

    ``K`` (3, 3) shared rectified intrinsics at the output size ``width x height``;
    ``R`` (3, 3) world -> rectified rotation shared by both cameras;
    ``c_left, c_right`` (3,) camera centres in world coordinates, metres;
    ``H_left, H_right`` (3, 3) rectified pixel -> source pixel homographies.
    """

    K: np.ndarray
    R: np.ndarray
    c_left: np.ndarray
    c_right: np.ndarray
    width: int
    height: int
    H_left: np.ndarray
    H_right: np.ndarray

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.c_right - self.c_left))

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def pose(self, side: str) -> Pose:
        """Rectified ``cam_from_world`` of ``side`` ('left' | 'right')."""
        c = self.c_left if side == "left" else self.c_right
        return Pose(self.R, -self.R @ c)

    def rotation_from_source(self, src_pose: Pose) -> np.ndarray:
        """(3, 3) rotation taking source-camera coordinates to rectified ones (same centre)."""
        return self.R @ src_pose.R.T


def fusiello_rotation(left: Pose, right: Pose) -> np.ndarray:
    """World -> rectified rotation (3, 3) for cameras ``left``/``right`` (cam_from_world)."""
    b = right.center - left.center
    n = np.linalg.norm(b)
    if n < 1e-9:
        raise ValueError("the two cameras share a centre: no baseline to rectify")
    r1 = b / n
    k = left.R[2] + right.R[2]
    r2 = np.cross(k, r1)
    if np.linalg.norm(r2) < 1e-6:
        raise ValueError("the baseline is parallel to the optical axes: cannot rectify")
    r2 /= np.linalg.norm(r2)
    r3 = np.cross(r1, r2)
    return np.stack([r1, r2, r3])


def rect_to_source_homography(
    K_rect: np.ndarray, R_rect: np.ndarray, cam: PinholeCamera, pose: Pose
) -> np.ndarray:
    """(3, 3) homography: rectified pixel -> source pixel of ``cam`` (pure rotation about its centre)."""
    return cam.K @ pose.R @ R_rect.T @ np.linalg.inv(K_rect)


def rectify_pair(
    cam_l: PinholeCamera,
    pose_l: Pose,
    cam_r: PinholeCamera,
    pose_r: Pose,
    width: int,
    height: int,
    focal_px: float,
) -> RectifiedPair:
    """Rectify a pair to a ``width x height`` image with focal ``focal_px``.

    The principal point is placed so that the left camera's principal ray lands at the
    centre of the output: the output is a centre crop of the left (here, telephoto)
    view's field of view, which the wider right view also covers.
    """
    R = fusiello_rotation(pose_l, pose_r)
    # direction of the left camera's principal ray in the rectified frame
    d = R @ pose_l.R.T @ np.linalg.inv(cam_l.K) @ np.array([cam_l.cx, cam_l.cy, 1.0])
    cx = (width - 1) / 2 - focal_px * d[0] / d[2]
    cy = (height - 1) / 2 - focal_px * d[1] / d[2]
    K = np.array([[focal_px, 0, cx], [0, focal_px, cy], [0, 0, 1.0]])
    return RectifiedPair(
        K,
        R,
        pose_l.center,
        pose_r.center,
        int(width),
        int(height),
        rect_to_source_homography(K, R, cam_l, pose_l),
        rect_to_source_homography(K, R, cam_r, pose_r),
    )


def warp_map(H: np.ndarray, width: int, height: int) -> np.ndarray:
    """Source coordinates (height, width, 2) float32 (x, y) of every rectified pixel under ``H``."""
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    p = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = p[..., :2] / p[..., 2:3]
    out[p[..., 2] <= 0] = -1e6  # behind the source camera: outside
    return out.astype(np.float32)


def resample_depth(
    depth: np.ndarray, xy: np.ndarray, rel_tol: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a depth map (h, w) metres at source coords ``xy`` (H, W, 2) without smearing edges.

    Where the four neighbours are all known and their inverse depths agree within
    ``rel_tol`` (relative), the inverse depth is interpolated bilinearly; elsewhere
    (depth edges, unknown neighbours) the nearest neighbour is taken, so no depth
    between a foreground and a background surface is invented. Outside the map: 0.
    Returns the depth (H, W) float32 and the nearest source pixel (H, W, 2) int (x, y),
    -1 outside, for sampling companion maps (confidence) at the same pixels.
    """
    h, w = depth.shape
    x, y = xy[..., 0].astype(np.float64), xy[..., 1].astype(np.float64)
    inside = (x > -0.5) & (x < w - 0.5) & (y > -0.5) & (y < h - 0.5)
    xn = np.clip(np.rint(x), 0, w - 1).astype(np.int64)
    yn = np.clip(np.rint(y), 0, h - 1).astype(np.int64)
    nearest = depth[yn, xn]
    x0 = np.clip(np.floor(x), 0, w - 2).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, h - 2).astype(np.int64)
    fx = np.clip(x - x0, 0, 1)
    fy = np.clip(y - y0, 0, 1)
    d00, d01, d10, d11 = depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]
    known = (d00 > 0) & (d01 > 0) & (d10 > 0) & (d11 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = [np.where(known, 1 / np.where(known, d, 1), 0) for d in (d00, d01, d10, d11)]
        lo = np.minimum(np.minimum(inv[0], inv[1]), np.minimum(inv[2], inv[3]))
        hi = np.maximum(np.maximum(inv[0], inv[1]), np.maximum(inv[2], inv[3]))
        smooth = known & (hi - lo <= rel_tol * hi)
        ib = (
            inv[0] * (1 - fx) * (1 - fy)
            + inv[1] * fx * (1 - fy)
            + inv[2] * (1 - fx) * fy
            + inv[3] * fx * fy
        )
        bil = np.where(smooth, 1 / np.where(smooth, ib, 1), 0)
    out = np.where(smooth, bil, nearest)
    out = np.where(inside, out, 0).astype(np.float32)
    idx = np.stack([np.where(inside, xn, -1), np.where(inside, yn, -1)], axis=-1)
    return out, idx


def depth_to_rectified_disparity(
    depth_src: np.ndarray,
    src_xy: np.ndarray,
    src_cam: PinholeCamera,
    src_pose: Pose,
    pair: RectifiedPair,
) -> np.ndarray:
    """Disparity (H, W) float32 px at rectified pixels from source z-depth samples.

    ``depth_src`` (H, W) metres: the source view's z-depth sampled at ``src_xy`` (H, W, 2),
    the source pixel of each rectified pixel (in ``src_cam``'s pixel grid). The source
    z-depth is turned into the rectified frame's z (the two frames differ by a rotation
    about the same centre), then ``disp = f B / z_rect``. 0 where the depth is unknown.
    """
    rays = np.concatenate([src_xy.astype(np.float64), np.ones(src_xy.shape[:-1] + (1,))], axis=-1)
    rays = rays @ np.linalg.inv(src_cam.K).T  # z = 1 in the source frame
    z_rect_per_unit = rays @ pair.rotation_from_source(src_pose)[2]
    z_rect = depth_src * z_rect_per_unit
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = np.where(
            (depth_src > 0) & (z_rect > 0), pair.focal_px * pair.baseline_m / z_rect, 0.0
        )
    return disp.astype(np.float32)


def _dy_jacobian(H: np.ndarray, K: np.ndarray, aspect: float, pts: np.ndarray) -> np.ndarray:
    """(N, 3) derivatives of the rectified y of rectified pixels ``pts`` (N, 2) with respect to
    the source camera's (f, cx, cy), its rectification ``H`` (rectified -> source pixel) held:
    a scene point seen along ``K^-1 H p`` by the true camera ``K + dK`` is put at
    ``H^-1 (K + dK) K^-1 H p`` by the estimated warp. ``f`` moves ``fx`` by 1 and ``fy`` by
    ``aspect``. The map is projective in ``dK``: central differences are exact to O(eps^2)."""
    rays = np.c_[pts, np.ones(len(pts))] @ (np.linalg.inv(K) @ H).T
    Hinv = np.linalg.inv(H)
    dKs = (
        np.array([[1.0, 0, 0], [0, aspect, 0], [0, 0, 0]]),
        np.array([[0, 0, 1.0], [0, 0, 0], [0, 0, 0]]),
        np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 0]]),
    )
    eps = 1e-3
    J = np.zeros((len(pts), 3))
    for k, dK in enumerate(dKs):
        ys = []
        for sgn in (1, -1):
            q = rays @ (K + sgn * eps * dK).T @ Hinv.T
            ys.append(q[:, 1] / q[:, 2])
        J[:, k] = (ys[0] - ys[1]) / (2 * eps)
    return J


def vertical_error_sigma(
    pair: RectifiedPair,
    K_left: np.ndarray,
    K_right: np.ndarray,
    cov: np.ndarray,
    disparity_px: float,
    samples: int = 9,
) -> dict:
    """The rectified pair's expected vertical misalignment (px, one standard deviation) from
    the joint covariance of the two source cameras' intrinsics (first-order propagation).

    ``K_left, K_right`` (3, 3) the source pinhole matrices the warps were built from; ``cov``
    (6, 6) the joint covariance of (f, cx, cy) of the left camera then the right one, px^2,
    cross terms included (they matter: SfM determines the difference of the two principal
    points much better than either); ``disparity_px`` the disparity at which a left pixel
    ``(x, y)`` is paired with the right pixel ``(x - d, y)``. Evaluated on a ``samples x
    samples`` grid over the rectified image: ``sigma(p)^2 = J S J^T`` with ``J = [J_l, -J_r]``
    the derivatives of the left and right rectified y (:func:`_dy_jacobian`). Returns
    ``rms_px`` (over the grid), ``max_px`` (its worst pixel), ``centre_px``.

    The relative pose of the two cameras does not enter: in rigdata's rig adjustment the
    centre pair's wide<->tele offset is the rig prior, held exact, and a common error of the
    phone's pose moves both cameras together (lens distortion's covariance is left out: the
    warps' distortion is a small correction)."""
    xs = np.linspace(0, pair.width - 1, samples)
    ys = np.linspace(0, pair.height - 1, samples)
    gx, gy = np.meshgrid(xs, ys)
    centre = [(pair.width - 1) / 2, (pair.height - 1) / 2]
    pl = np.concatenate([np.stack([gx.ravel(), gy.ravel()], axis=1), [centre]])
    pr = pl - np.array([disparity_px, 0.0])
    J = np.concatenate(
        [
            _dy_jacobian(pair.H_left, K_left, float(K_left[1, 1] / K_left[0, 0]), pl),
            -_dy_jacobian(pair.H_right, K_right, float(K_right[1, 1] / K_right[0, 0]), pr),
        ],
        axis=1,
    )
    var = np.einsum("ni,ij,nj->n", J, np.asarray(cov, float), J)
    sig = np.sqrt(np.maximum(var, 0.0))
    sig, sig_centre = sig[:-1], float(sig[-1])
    return {
        "rms_px": float(np.sqrt(np.mean(sig**2))),
        "max_px": float(sig.max()),
        "centre_px": sig_centre,
        "disparity_px": float(disparity_px),
        "grid": int(samples),
    }
