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


def test_source_footprint_holds_every_pixel_that_sees_the_source():
    from rigdata.geometry.planesweep import source_footprint

    rng = np.random.default_rng(1)
    K1 = PinholeCamera(200, 150, 160, 160, 100, 75)
    K2 = PinholeCamera(180, 140, 150, 150, 92, 70)
    ys, xs = np.mgrid[0:150, 0:200]
    p = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    seen_some = False
    for _ in range(40):
        rel = Pose(small_rotation(rng, 8), rng.normal(0, 0.15, 3))
        z = float(rng.uniform(0.2, 5))
        H = plane_homography(K1, K2, rel, z, normalize=False)
        q = H @ p
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = q[0] / q[2], q[1] / q[2]
        ins = (q[2] > 0) & (x > -1) & (x < 180) & (y > -1) & (y < 140)
        box = source_footprint(H, (200, 150), (180, 140), 0)
        if box is None:
            assert not ins.any()
            continue
        x0, y0, x1, y1 = box
        inb = (xs.ravel() >= x0) & (xs.ravel() < x1) & (ys.ravel() >= y0) & (ys.ravel() < y1)
        assert not (ins & ~inb).any()  # nothing that sees the source is left out
        assert ins.any()
        # and the box is tight: within two pixels of the pixels that see the source
        assert xs.ravel()[ins].min() - x0 <= 2 and x1 - 1 - xs.ravel()[ins].max() <= 2
        seen_some |= 0 < ins.mean() < 1
    assert seen_some
    # a plane behind the source camera: nothing
    far = Pose(np.eye(3), np.array([0.0, 0.0, -10.0]))
    behind = plane_homography(K1, K2, far, 1.0, normalize=False)
    assert source_footprint(behind, (200, 150), (180, 140), 3) is None


def test_batched_homographies_equal_one_at_a_time():
    from rigdata.geometry.planesweep import plane_homographies

    rng = np.random.default_rng(2)
    K1 = PinholeCamera(640, 480, 500, 500, 320, 240)
    K2 = PinholeCamera(640, 480, 1000, 1000, 330, 235)
    rel = Pose(small_rotation(rng, 3), np.array([0.12, -0.03, 0.01]))
    d = inverse_depth_planes(16, 0.2, 100.0)
    for norm in (True, False):
        Hs = plane_homographies(K1, K2, rel, d, normalize=norm)
        one = np.stack([plane_homography(K1, K2, rel, float(z), normalize=norm) for z in d])
        assert Hs.shape == (16, 3, 3)
        np.testing.assert_allclose(Hs, one, rtol=1e-12, atol=1e-12 * np.abs(one).max())
