from __future__ import annotations

import numpy as np
import pytest

from rigdata.geometry.camera import (
    PinholeCamera,
    Pose,
    quat_to_rotmat,
    rotation_angle_deg,
    rotmat_to_quat,
)
from rigdata.sim.rig import small_rotation


def test_quaternion_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R = small_rotation(rng, 170)
        q = rotmat_to_quat(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(quat_to_rotmat(q), R, atol=1e-12)


def test_pose_algebra():
    rng = np.random.default_rng(1)
    a = Pose(small_rotation(rng, 30), rng.normal(size=3))
    b = Pose(small_rotation(rng, 30), rng.normal(size=3))
    X = rng.normal(size=(10, 3))
    assert np.allclose((a @ b).apply(X), a.apply(b.apply(X)))
    assert np.allclose(a.inverse().apply(a.apply(X)), X)
    assert np.allclose(a.apply(a.center[None])[0], 0)
    assert (
        abs(
            rotation_angle_deg(quat_to_rotmat([np.cos(0.25), np.sin(0.25), 0, 0])) - np.degrees(0.5)
        )
        < 1e-9
    )


def test_project_unproject_and_scaling():
    cam = PinholeCamera(640, 480, 500.0, 510.0, 319.5, 239.5)
    uv = np.array([[0.0, 0.0], [639.0, 479.0], [100.25, 33.5]])
    z = np.array([1.0, 5.0, 0.3])
    uv2, z2 = cam.project(cam.unproject(uv, z))
    assert np.allclose(uv2, uv) and np.allclose(z2, z)
    half = cam.scaled(0.5)
    # the image centre stays the image centre under pixel-centre conventions
    assert (half.width, half.height) == (320, 240)
    assert np.isclose(half.cx, 159.5) and np.isclose(half.cy, 119.5)


def test_lens_cameras_follow_colmap_and_opencv():
    import cv2

    from rigdata.geometry.camera import LensCamera, PinholeCamera, camera_from_json

    pin = PinholeCamera(1344, 1008, 1000.0, 1000.0, 671.5, 503.5)
    opencv = LensCamera(pin, "OPENCV", k1=-0.1, k2=0.03, p1=1e-3, p2=-5e-4)
    X = np.array([[0.3, -0.2, 1.0], [-0.55, 0.4, 2.0], [0.0, 0.0, 3.0]])
    uv, z = opencv.project(X)
    want, _ = cv2.projectPoints(
        X, np.zeros(3), np.zeros(3), pin.K, np.array([-0.1, 0.03, 1e-3, -5e-4])
    )
    np.testing.assert_allclose(uv, want[:, 0], atol=1e-9)
    np.testing.assert_allclose(z, X[:, 2])
    # unproject inverts project, over the whole image (Newton: to 1e-9 px)
    g = opencv.pixel_grid().reshape(-1, 2)[::97]
    np.testing.assert_allclose(
        opencv.project(opencv.unproject(g, np.full(len(g), 2.0)))[0], g, atol=1e-9
    )
    np.testing.assert_allclose(opencv.distort_pixels(opencv.undistort_pixels(g)), g, atol=1e-9)
    # the distortion acts on normalised coordinates: a resized camera moves the same points
    half = opencv.scaled(0.5)
    np.testing.assert_allclose(half.project(X)[0], (uv + 0.5) * 0.5 - 0.5, atol=1e-9)
    # JSON in COLMAP's parameter order, each model
    for cam in (
        opencv,
        LensCamera(pin, "RADIAL", k1=0.05, k2=-0.01),
        LensCamera(pin, "SIMPLE_RADIAL", k1=-0.07),
    ):
        d = cam.to_json()
        assert (
            camera_from_json(d) == cam
            and len(d["params"]) == {"OPENCV": 8, "RADIAL": 5, "SIMPLE_RADIAL": 4}[cam.model]
        )
    assert LensCamera.from_json(LensCamera(pin, "RADIAL", 0.05, -0.01).to_json()).coefficients == {
        "k1": 0.05,
        "k2": -0.01,
    }
    # a pinhole camera is its own undistorted camera; the models' limits are enforced
    assert camera_from_json(pin.to_json()) == pin and not pin.is_distorted
    with pytest.raises(ValueError, match="camera_from_json"):
        PinholeCamera.from_json(opencv.to_json())
    with pytest.raises(ValueError, match="tangential"):
        LensCamera(pin, "RADIAL", k1=0.1, p1=0.01)
    with pytest.raises(ValueError, match="8 parameters"):
        camera_from_json({"model": "OPENCV", "width": 4, "height": 4, "params": [1, 1, 2, 2]})
    with pytest.raises(ValueError, match="unsupported"):
        camera_from_json({"model": "FOV", "width": 4, "height": 4, "params": [1, 2, 2, 0.1]})
    # no pinhole attribute on purpose: code written for pinholes cannot ignore the lens
    assert not hasattr(opencv, "K") and not hasattr(opencv, "fx")
