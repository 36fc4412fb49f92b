"""Fusiello rectification: exact epipolar geometry, a cross-check against cv2.stereoRectify, real chessboards."""

from __future__ import annotations

import glob
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigdata.geometry.camera import PinholeCamera, Pose, look_at_rotation
from rigdata.geometry.rectify import (
    depth_to_rectified_disparity,
    fusiello_rotation,
    rectify_pair,
    resample_depth,
    vertical_error_sigma,
    warp_map,
)
from rigdata.sim.rig import small_rotation

CHESS = Path("/usr/share/doc/opencv-doc/examples/data")


def _project_rect(pair, side, X):
    P = pair.pose(side)
    x = (pair.K @ P.apply(X).T).T
    return x[:, :2] / x[:, 2:3]


def _pair(rng, baseline_dir):
    """A tele (left) / wide (right) pair like one phone's, baseline along ``baseline_dir`` (wide frame)."""
    wide = PinholeCamera(1344, 1008, 1030.0, 1031.0, 671.2, 505.3)
    tele = PinholeCamera(1344, 1008, 2070.0, 2068.0, 668.0, 502.1)
    R_w = small_rotation(rng, 3.0)
    pose_w = Pose(R_w, rng.normal(0, 0.05, 3))
    c_t_in_w = -0.013 * np.asarray(baseline_dir, float) + rng.normal(0, 0.001, 3)
    R_tw = small_rotation(rng, 0.5)
    tele_from_wide = Pose(R_tw, -R_tw @ c_t_in_w)
    return (tele, tele_from_wide @ pose_w), (wide, pose_w)


@pytest.mark.parametrize("baseline_dir", [(1, 0, 0), (0, 1, 0)], ids=["horizontal", "vertical"])
def test_epipolar_lines_horizontal_and_disparity_positive(baseline_dir):
    rng = np.random.default_rng(0)
    (cl, pl), (cr, pr) = _pair(rng, baseline_dir)
    pair = rectify_pair(cl, pl, cr, pr, 560, 448, 0.75 * 2069.0)
    # random points in front of the pair, 0.3 .. 50 m
    z = np.exp(rng.uniform(np.log(0.3), np.log(50), 500))
    uv = np.stack([rng.uniform(0, 560, 500), rng.uniform(0, 448, 500)], -1)
    Xr = np.linalg.inv(pair.K) @ np.concatenate([uv, np.ones((500, 1))], 1).T * z
    X = pair.pose("right").inverse().apply(Xr.T)
    xl, xr = _project_rect(pair, "left", X), _project_rect(pair, "right", X)
    assert np.max(np.abs(xl[:, 1] - xr[:, 1])) < 1e-8  # exactly rectified
    disp = xl[:, 0] - xr[:, 0]  # x_left = x_right + disp_right
    assert np.all(disp > 0)  # the tele is on the left, whatever the baseline's direction
    np.testing.assert_allclose(disp, pair.focal_px * pair.baseline_m / z, rtol=1e-9)
    # the maps send a rectified pixel to where the source camera sees the same point
    for side, cam, pose, x in (("left", cl, pl, xl), ("right", cr, pr, xr)):
        H = pair.H_left if side == "left" else pair.H_right
        q = (H @ np.concatenate([x, np.ones((500, 1))], 1).T).T
        q = q[:, :2] / q[:, 2:3]
        uv_src, _ = cam.project(pose.apply(X))
        np.testing.assert_allclose(q, uv_src, atol=1e-6)


def test_depth_to_disparity_matches_projection():
    rng = np.random.default_rng(1)
    (cl, pl), (cr, pr) = _pair(rng, (1, 0, 0))
    pair = rectify_pair(cl, pl, cr, pr, 80, 60, 1500.0)
    xy = warp_map(pair.H_right, 80, 60)
    z_rect = rng.uniform(0.5, 5, (60, 80))
    grid = np.stack(np.meshgrid(np.arange(80.0), np.arange(60.0)), -1)
    Xr = (
        np.concatenate([grid, np.ones((60, 80, 1))], -1)
        @ np.linalg.inv(pair.K).T
        * z_rect[..., None]
    )
    z_src = pr.apply(pair.pose("right").inverse().apply(Xr))[
        ..., 2
    ]  # the source view's own z-depth
    disp = depth_to_rectified_disparity(z_src, xy, cr, pr, pair)
    np.testing.assert_allclose(disp, pair.focal_px * pair.baseline_m / z_rect, rtol=1e-5)


def test_resample_depth_keeps_edges():
    depth = np.ones((10, 10), np.float32)
    depth[:, 5:] = 10.0
    xy = np.stack(np.meshgrid(np.linspace(0, 9, 37), np.linspace(0, 9, 13)), -1).astype(np.float32)
    d, idx = resample_depth(depth, xy)
    assert set(np.unique(np.round(d, 5))) <= {
        1.0,
        10.0,
    }  # no depth invented between the two surfaces
    # a smooth ramp in inverse depth is interpolated
    ramp = (1 / np.linspace(1.0, 1.01, 10)[None, :].repeat(4, 0)).astype(np.float32)
    d2, _ = resample_depth(ramp, np.array([[[4.5, 1.5]]], np.float32))
    assert abs(1 / d2[0, 0] - 0.5 * (1 / ramp[1, 4] + 1 / ramp[1, 5])) < 1e-5
    assert resample_depth(depth, np.array([[[-3.0, 2.0]]], np.float32))[0][0, 0] == 0  # outside


def test_cross_check_against_opencv_stereo_rectify():
    rng = np.random.default_rng(2)
    cam = PinholeCamera(640, 480, 600.0, 600.0, 320.0, 240.0)
    pose_l = Pose.identity()
    R = small_rotation(rng, 2.0)
    c_r = np.array([0.1, 0.004, -0.003])
    pose_r = Pose(R, -R @ c_r)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        cam.K,
        np.zeros(5),
        cam.K,
        np.zeros(5),
        (640, 480),
        pose_r.R,
        pose_r.t.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=-1,
    )
    pair = rectify_pair(cam, pose_l, cam, pose_r, 640, 480, 600.0)
    ours_l, ours_r = pair.rotation_from_source(pose_l), pair.rotation_from_source(pose_r)
    # both put the rectified x axis along the baseline ...
    assert abs(ours_l[0] @ R1[0]) > 1 - 1e-9 and ours_l[0] @ R1[0] > 0
    # ... and differ at most by a small roll about it (the free choice of the new y axis)
    for a, b in ((ours_l, R1), (ours_r, R2)):
        d = a @ b.T
        ang = np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1)))
        assert ang < 2.0, ang
    # both rectify: points project to equal rows
    X = np.concatenate([rng.uniform(-1, 1, (200, 2)), rng.uniform(1, 10, (200, 1))], 1)
    xl, xr = _project_rect(pair, "left", X), _project_rect(pair, "right", X)
    assert np.max(np.abs(xl[:, 1] - xr[:, 1])) < 1e-8

    def cv_rows(Rr, P, pose):
        x = (P[:, :3] @ Rr @ pose.apply(X).T).T
        return x[:, 1] / x[:, 2]

    assert np.max(np.abs(cv_rows(R1, P1, pose_l) - cv_rows(R2, P2, pose_r))) < 1e-6


def _chessboards():
    lefts = sorted(glob.glob(str(CHESS / "left[0-9][0-9].jpg")))
    if not lefts:
        pytest.skip(
            f"opencv-doc sample chessboards not found in {CHESS} (apt-get install opencv-doc; scripts/setup.sh does)"
        )
    pattern = (9, 6)
    obj = np.zeros((9 * 6, 3), np.float32)
    obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2)
    objs, L, R = [], [], []
    for lp in lefts:
        rp = lp.replace("left", "right")
        gl = cv2.imread(lp, cv2.IMREAD_GRAYSCALE)
        gr = cv2.imread(rp, cv2.IMREAD_GRAYSCALE)
        if gl is None or gr is None:
            continue
        okl, cl = cv2.findChessboardCorners(gl, pattern)
        okr, cr = cv2.findChessboardCorners(gr, pattern)
        if not (okl and okr):
            continue
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
        objs.append(obj)
        L.append(cv2.cornerSubPix(gl, cl, (11, 11), (-1, -1), crit))
        R.append(cv2.cornerSubPix(gr, cr, (11, 11), (-1, -1), crit))
    return objs, L, R, gl.shape[::-1]


def test_real_chessboard_pairs_against_stereo_rectify():
    """A real stereo rig (opencv-doc's left/right chessboards): rigdata's rectification leaves
    no more vertical disparity on the corners than cv2.stereoRectify does."""
    objs, L, R, size = _chessboards()
    assert len(objs) >= 8
    _, K1, D1, _, _ = cv2.calibrateCamera(objs, L, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(objs, R, size, None, None)
    rms, K1, D1, K2, D2, Rm, T, _, _ = cv2.stereoCalibrate(
        objs, L, R, K1, D1, K2, D2, size, flags=cv2.CALIB_FIX_INTRINSIC
    )
    assert rms < 1.0
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, D1, K2, D2, size, Rm, T, alpha=0)
    cv_l = np.concatenate([cv2.undistortPoints(c, K1, D1, R=R1, P=P1).reshape(-1, 2) for c in L])
    cv_r = np.concatenate([cv2.undistortPoints(c, K2, D2, R=R2, P=P2).reshape(-1, 2) for c in R])
    cv_vert = float(np.sqrt(np.mean((cv_l[:, 1] - cv_r[:, 1]) ** 2)))

    cam1 = PinholeCamera(size[0], size[1], K1[0, 0], K1[1, 1], K1[0, 2], K1[1, 2])
    cam2 = PinholeCamera(size[0], size[1], K2[0, 0], K2[1, 1], K2[0, 2], K2[1, 2])
    pose1, pose2 = Pose.identity(), Pose(Rm, T.ravel())
    f = 0.5 * (P1[0, 0] + P1[1, 1])
    pair = rectify_pair(cam1, pose1, cam2, pose2, size[0], size[1], f)

    def ours(c, K, D, H):
        und = cv2.undistortPoints(c, K, D, P=K).reshape(-1, 2)  # distortion-free source pixels
        p = np.concatenate([und, np.ones((len(und), 1))], 1) @ np.linalg.inv(H).T
        return p[:, :2] / p[:, 2:3]

    our_l = np.concatenate([ours(c, K1, D1, pair.H_left) for c in L])
    our_r = np.concatenate([ours(c, K2, D2, pair.H_right) for c in R])
    our_vert = float(np.sqrt(np.mean((our_l[:, 1] - our_r[:, 1]) ** 2)))
    print(
        f"chessboards: {len(objs)} pairs, vertical disparity RMS rigdata {our_vert:.4f} px, "
        f"stereoRectify {cv_vert:.4f} px (stereoCalibrate RMS {rms:.3f} px)"
    )
    assert our_vert <= 1.05 * cv_vert + 0.01
    assert np.median(our_l[:, 0] - our_r[:, 0]) > 0  # the left camera is on the left


def test_fusiello_rejects_degenerate():
    p = Pose.identity()
    with pytest.raises(ValueError):
        fusiello_rotation(p, p)
    R = look_at_rotation(np.array([1.0, 0, 0]))
    with pytest.raises(ValueError):  # baseline along the optical axes
        fusiello_rotation(Pose(R, np.zeros(3)), Pose(R, -R @ np.array([1.0, 0, 0])))


def test_vertical_error_sigma_matches_monte_carlo():
    """The propagated vertical misalignment equals the spread of the misalignment measured
    when the source intrinsics are drawn from their covariance and scene points are imaged by
    those true cameras, then rectified by the warps of the estimated ones."""
    rng = np.random.default_rng(3)
    (cam_l, pose_l), (cam_r, pose_r) = _pair(rng, (1, 0, 0))
    pair = rectify_pair(cam_l, pose_l, cam_r, pose_r, 1000, 750, 1500.0)
    # the principal points' common shift in angle (cy / f alike in both: what trades against
    # the phone's rotation in SfM) large, the rest small: the cross terms matter
    A = rng.normal(0, 1, (6, 6))
    cov = 0.1 * A @ A.T
    common = np.array([0, 0, cam_l.fy, 0, 0, cam_r.fy]) / 1000
    cov += 16 * np.outer(common, common)
    z = 1.2
    d = pair.focal_px * pair.baseline_m / z
    pred = vertical_error_sigma(pair, cam_l.K, cam_r.K, cov, d, samples=5)
    blocks = [cov[:3, :3], np.zeros((3, 3)), np.zeros((3, 3)), cov[3:, 3:]]
    indep = vertical_error_sigma(pair, cam_l.K, cam_r.K, np.block([blocks[:2], blocks[2:]]), d)
    assert indep["rms_px"] > 5 * pred["rms_px"]
    g = np.linspace(0, 999, 5), np.linspace(0, 749, 5)
    gx, gy = np.meshgrid(*g)
    pts = np.concatenate([np.stack([gx.ravel(), gy.ravel()], 1), [[499.5, 374.5]]])
    # scene points seen at pts (left) with disparity d: back-projected by the rectified left camera
    rays = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(pair.K).T
    X = (pair.R.T @ (z * rays).T).T + pair.c_left
    dys = []
    for delta in rng.multivariate_normal(np.zeros(6), cov, 3000):
        y = []
        for (cam, pose, H), (df, dcx, dcy) in zip(
            ((cam_l, pose_l, pair.H_left), (cam_r, pose_r, pair.H_right)), delta.reshape(2, 3)
        ):
            a = cam.fy / cam.fx
            Kt = cam.K + np.array([[df, 0, dcx], [0, a * df, dcy], [0, 0, 0]])
            s = (Kt @ pose.apply(X).T).T
            q = s @ np.linalg.inv(H).T
            y.append(q[:, 1] / q[:, 2])
        dys.append(y[0] - y[1])
    emp = np.std(np.array(dys), axis=0)
    assert np.sqrt(np.mean(emp[:-1] ** 2)) == pytest.approx(pred["rms_px"], rel=0.06)
    assert emp[:-1].max() == pytest.approx(pred["max_px"], rel=0.08)
    assert emp[-1] == pytest.approx(pred["centre_px"], rel=0.08)
    # no covariance, no misalignment; and the corners are worse than the centre (focal error)
    zero = vertical_error_sigma(pair, cam_l.K, cam_r.K, np.zeros((6, 6)), d)
    assert zero["max_px"] == 0.0
    assert pred["max_px"] > pred["centre_px"]
