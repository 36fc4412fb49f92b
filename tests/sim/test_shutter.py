"""``simulate --realism rolling``: every row of a view from its own pose while the rig shakes.
The row poses follow the constant-velocity model, the renderer traces each row from its pose,
the mask marks the pixels the mid pose would put elsewhere, and the capture records its times."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.io.images import read_exr, read_png
from rigdata.sim import shutter
from rigdata.sim import simulate as sim
from rigdata.sim.render import render_pinhole
from rigdata.sim.scene import Scene, box


def _turn(deg_s: float, axis=(0.0, 1.0, 0.0)) -> shutter.ShakePlan:
    w = np.radians(deg_s) * np.asarray(axis)
    return shutter.ShakePlan(tuple(w), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_row_poses_follow_the_rig_turning_at_constant_speed():
    pose0 = Pose(np.eye(3), np.zeros(3))
    times = shutter.row_times(100, "wide", 0.002)
    assert times[0] == pytest.approx(0.002 + 0.020 * 0.5 / 100)
    assert times[-1] - times[0] == pytest.approx(0.020 * 99 / 100)
    assert shutter.row_times(100, "wide", 0.0, 0.010)[0] == pytest.approx(0.0001 + 0.005)
    rows = shutter.row_poses(_turn(10.0), pose0, times)
    # the camera turns with the rig: a row's rotation angle is the rig's angle at its instant
    ang = np.degrees(np.arccos(np.clip((np.trace(rows.R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(ang, 10.0 * times, rtol=1e-6)
    mid = shutter.mid_pose(_turn(10.0), pose0, times)
    np.testing.assert_allclose(mid.R, rows.R[50])
    # a still rig: every row is the time-0 pose
    still = shutter.row_poses(_turn(0.0), pose0, times)
    np.testing.assert_allclose(still.R, np.broadcast_to(np.eye(3), still.R.shape))
    # a translating rig: the camera centre moves by v t
    plan = shutter.ShakePlan((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), (0.0, 0.0, 0.0))
    r = shutter.row_poses(plan, pose0, np.array([0.0, 0.5]))
    np.testing.assert_allclose(r.row(1).center, [0.005, 0, 0], atol=1e-12)
    # the draw is seeded and within its ranges, scaled by the largest speed
    a = shutter.draw(np.random.default_rng(3), np.zeros(3))
    assert a == shutter.draw(np.random.default_rng(3), np.zeros(3))
    assert 0.5 <= np.degrees(np.linalg.norm(a.omega_rad_s)) <= 3.0
    assert np.linalg.norm(a.velocity_mps) <= shutter.LINEAR_MPS
    b = shutter.draw(np.random.default_rng(3), np.zeros(3), 15.0)
    assert 2.5 <= np.degrees(np.linalg.norm(b.omega_rad_s)) <= 15.0


def test_the_mask_marks_what_the_mid_pose_would_image_elsewhere():
    cam = PinholeCamera(64, 48, 60.0, 60.0, 31.5, 23.5)
    times = shutter.row_times(48, "wide", 0.0)
    depth = np.full((48, 64), 3.0, np.float32)
    depth[:2] = 0  # no truth: never in the mask
    for deg_s in (0.0, 60.0):
        plan = _turn(deg_s)
        rows = shutter.row_poses(plan, Pose.identity(), times)
        mid = shutter.mid_pose(plan, Pose.identity(), times)
        mask, shift = shutter.rolling_mask(cam, rows, mid, depth)
        assert np.isnan(shift[:2]).all() and not mask[:2].any()
        # a turn about y: on the centre column a row moves sideways by f * w * (its time -
        # the middle row's) (off the centre by that times 1 + x^2 / f^2)
        expect = 60.0 * np.radians(deg_s) * np.abs(times - times[24])
        np.testing.assert_allclose(shift[2:, 32], expect[2:], rtol=1e-3, atol=1e-4)
        assert (shift[2:] >= expect[2:, None] - 1e-4).all()
        np.testing.assert_array_equal(mask, np.nan_to_num(shift) > shutter.MASK_PX)
        assert mask[2:4].all() == (deg_s > 0) and not mask[20:28].any()


def test_the_renderer_traces_each_row_from_its_own_pose():
    atlas = np.random.default_rng(0).uniform(0, 1, (1, 32, 32, 3)).astype(np.float32)
    scene = Scene(objects=[box([0, 0, 3], [4, 4, 0.1], 0.0, 0.5, 0, "box0")], atlas=atlas)
    cam = PinholeCamera(40, 30, 40.0, 40.0, 19.5, 14.5)
    pose = Pose.identity()
    times = shutter.row_times(30, "wide", 0.0)
    flat = render_pinhole(scene, cam, pose, 2, np.random.default_rng(1))
    still = render_pinhole(
        scene, cam, shutter.row_poses(_turn(0.0), pose, times), 2, np.random.default_rng(1)
    )
    np.testing.assert_allclose(still[0], flat[0], atol=1e-6)  # the same rays, row by row
    np.testing.assert_allclose(still[1], flat[1], atol=1e-6)
    rows = shutter.row_poses(_turn(200.0, (1.0, 0, 0)), pose, times)
    rgb, z = render_pinhole(scene, cam, rows, 2, np.random.default_rng(1))
    # each row equals a global-shutter render from its own pose (its rows only)
    for y in (0, 15, 29):
        one = render_pinhole(scene, cam, rows.row(y), 2, np.random.default_rng(1))
        np.testing.assert_allclose(rgb[y], one[0][y], atol=1e-5)
        np.testing.assert_allclose(z[y], one[1][y], atol=1e-5)
    assert not np.allclose(rgb, flat[0], atol=1e-3)


def test_a_rolling_capture_records_its_readout_and_keeps_the_truth_exact(tmp_path):
    """--realism rolling: masks per view, the readout in the capture's frames, the truth
    calibration at each view's middle row; other seeds' streams are untouched."""
    kw = dict(count=1, seed=5, preset="tiny", progress=False)
    clean = sim.run(tmp_path / "clean", **kw)[0]
    roll = sim.run(tmp_path / "roll", realism="rolling", shake_deg_s=60.0, **kw)[0]
    man = json.loads((roll / "capture.json").read_text())
    frames = man["metadata"]["frames"]
    assert man["metadata"]["sync"]["spread_ms"] == 0.0
    for v in man["views"]:
        want = 1e6 * shutter.READOUT_MS[v["camera"]]
        assert frames[v["id"]]["rolling_shutter_skew_ns"] == want
    optics = json.loads((roll / "truth/optics.json").read_text())
    rs = optics["rolling_shutter"]
    assert 10.0 <= rs["angular_speed_deg_s"] <= 60.0
    cal_c = json.loads((clean / "truth/calibration.json").read_text())["views"]
    cal_r = json.loads((roll / "truth/calibration.json").read_text())["views"]
    marked = 0
    for v in cal_c:
        assert cal_c[v]["intrinsics"] == cal_r[v]["intrinsics"]
        assert cal_c[v]["cam_from_world"] != cal_r[v]["cam_from_world"]  # the mid-row pose
        mask = read_png(roll / f"truth/masks/rolling_{v}.png") > 0
        marked += int(mask.sum())
        zc, zr = read_exr(clean / f"truth/depth/{v}.exr"), read_exr(roll / f"truth/depth/{v}.exr")
        assert zr.shape == zc.shape and ((zr > 0) == (zc > 0)).mean() > 0.95
        s = optics["views"][v]["rolling_shift_px"]
        assert 0 <= s["median"] <= s["max"]
    assert marked > 0
    # the default shake at the tiny preset moves nothing by half a pixel; the images still differ
    mild = sim.run(tmp_path / "mild", realism="rolling", **kw)[0]
    assert not np.array_equal(
        read_png(clean / "images/p0_wide.png"), read_png(mild / "images/p0_wide.png")
    )
    with pytest.raises(Exception, match="shake_deg_s"):
        sim.run(tmp_path / "bad", realism="rolling", shake_deg_s=-1, **kw)
