"""The exact correspondence of a rectified pair from the simulator's truth: used by the audit
(``rigdata audit``) and by ``pack.truth_labels`` (the exact disparity as a training label).
Pure geometry: arrays in, arrays out."""

from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import Camera, Pose

__all__ = ["rectified_truth_disparity", "truth_correspondence"]


def truth_correspondence(
    xy_src: np.ndarray,
    z_src_truth: np.ndarray,
    cam_s: Camera,
    pose_s: Pose,
    cam_o: Camera,
    pose_o: Pose,
    depth_o_truth: np.ndarray,
    H_o: np.ndarray,
    vis_tol: float = 0.01,
    est_cam_o: Camera | None = None,
    occluder_min_px: float = 0.0,
    fb_px_m: float = 0.0,
):
    """Follow the true 3D point seen at source pixels ``xy_src`` into the other view.

    ``cam_s``, ``cam_o`` are the true cameras (lens distortion included: ``xy_src`` and the
    other view's pixels are on the images' own, distorted grids); ``est_cam_o`` the camera the
    rectification used for the other view (its undistortion precedes ``H_o^-1``; None = the
    source pixels are already pinhole pixels of ``H_o``).
    Returns the other view's rectified pixel (H, W, 2), whether the point is visible there
    (inside, and not behind a closer surface by more than ``vis_tol`` relative depth), and
    whether it is inside the other source image at all.

    With ``occluder_min_px`` > 0 and the rectified pair's ``fb_px_m`` (focal px x baseline m,
    so that disparity = fb / z), a point also counts as visible where the closer surface is
    less than ``occluder_min_px`` of disparity nearer (``fb (1/z_there - 1/z)``): a grazing
    floor or the junction of two surfaces, resampled, is "behind" its own neighbour by a
    fraction of a pixel, which no stereo test (nor supplement B.2, with its 1 px Delta)
    calls an occlusion.
    """
    from rigdata.geometry.rectify import resample_depth

    X = pose_s.inverse().apply(
        cam_s.unproject(xy_src.astype(np.float64), z_src_truth.astype(np.float64))
    )
    uv, z = cam_o.project(pose_o.apply(X))
    inside = (
        (z > 0)
        & (uv[..., 0] >= -0.5)
        & (uv[..., 0] <= cam_o.width - 0.5)
        & (uv[..., 1] >= -0.5)
        & (uv[..., 1] <= cam_o.height - 0.5)
    )
    z_there, _ = resample_depth(depth_o_truth, uv.astype(np.float32))
    behind = z_there < (1 - vis_tol) * z
    if occluder_min_px > 0 and fb_px_m > 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            nearer_px = fb_px_m * (1 / np.where(z_there > 0, z_there, np.inf) - 1 / z)
        behind &= nearer_px >= occluder_min_px
    visible = inside & (z_there > 0) & ~behind
    uv_p = est_cam_o.undistort_pixels(uv) if est_cam_o is not None else uv
    p = np.concatenate([uv_p, np.ones(uv.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(H_o).T
    with np.errstate(divide="ignore", invalid="ignore"):
        p_rect = p[..., :2] / p[..., 2:3]
    return p_rect, visible, inside


def rectified_truth_disparity(
    xy_s: np.ndarray,
    depth_s_truth: np.ndarray,
    cam_s: Camera,
    pose_s: Pose,
    cam_o: Camera,
    pose_o: Pose,
    depth_o_truth: np.ndarray,
    H_o: np.ndarray,
    side: str,
    est_cam_o: Camera | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact disparity (H, W) float32 px of one rectified view (``side`` right or left:
    ``x_left = x_right + disp_right``, ``x_right = x_left - disp_left``) from its warp ``xy_s``
    (H, W, 2: the source pixel of each rectified pixel), the true depth of its source image
    ``depth_s_truth`` (z, metres), the true cameras and the other view's rectifying homography
    ``H_o``; 0 where unknown (no truth, the point leaves the other rectified view, or lands more
    than 1 px off the row there: a rectification error, not a disparity). Also
    returns ``visible`` (H, W) bool (seen in the other view too) and ``in_other`` (inside it,
    seen or occluded). The disparity of an occluded pixel is its true one (where the point
    would be), as a stereo label defines it."""
    from rigdata.geometry.rectify import resample_depth

    H, W = xy_s.shape[:2]
    z_s, _ = resample_depth(depth_s_truth, xy_s)
    p_o, vis, _ = truth_correspondence(
        xy_s, z_s, cam_s, pose_s, cam_o, pose_o, depth_o_truth, H_o, est_cam_o=est_cam_o
    )
    gx = np.arange(W, dtype=np.float64)[None].repeat(H, 0)
    gy = np.arange(H, dtype=np.float64)[:, None].repeat(W, 1)
    in_other = (
        (z_s > 0) & (p_o[..., 0] >= 0) & (p_o[..., 0] < W) & (p_o[..., 1] >= 0) & (p_o[..., 1] < H)
    )
    d = (p_o[..., 0] - gx) * (1 if side == "right" else -1)
    ok = in_other & np.isfinite(d) & (d > 0) & (np.abs(p_o[..., 1] - gy) < 1.0)
    return np.where(ok, d, 0).astype(np.float32), vis & ok, ok
