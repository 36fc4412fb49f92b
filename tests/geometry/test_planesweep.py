from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.geometry.planesweep import index_to_depth, inverse_depth_planes, plane_homography
from rigdata.sim.rig import small_rotation


def test_planes_uniform_in_inverse_depth():
    d = inverse_depth_planes(256, 0.2, 100.0)
    assert np.isclose(d[0], 0.2) and np.isclose(d[-1], 100.0)
    assert np.allclose(np.diff(1 / d), (1 / 100 - 1 / 0.2) / 255)
    assert np.allclose(index_to_depth(np.arange(256), 0.2, 100.0, 256), d)


def test_homography_maps_points_on_the_plane():
    rng = np.random.default_rng(0)
    K1 = PinholeCamera(640, 480, 500, 500, 320, 240)
    K2 = PinholeCamera(640, 480, 1000, 1000, 330, 235)
    rel = Pose(small_rotation(rng, 3), np.array([0.12, -0.03, 0.01]))
    z = 2.5
    uv = np.array([[10.0, 20.0], [320, 240], [600, 400]])
    X = K1.unproject(uv, np.full(3, z))
    expect, _ = K2.project(rel.apply(X))
    H = plane_homography(K1, K2, rel, z)
    p = np.c_[uv, np.ones(3)] @ H.T
    assert np.allclose(p[:, :2] / p[:, 2:], expect, atol=1e-9)
