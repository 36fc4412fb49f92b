from __future__ import annotations

import numpy as np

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
