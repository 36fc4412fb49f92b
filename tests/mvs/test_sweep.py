"""The MVS stage: its configuration helpers, and the numba backend against the reference."""

import dataclasses

import numpy as np
import pytest

from rigdata.mvs import sweep as mvs_sweep
from rigdata.stages.mvs import MvsConfig


def test_zncc_window_grows_with_the_upsampling_to_the_mvs_size():
    from rigdata import config
    from rigdata.mvs.sweep import scaled_window

    cfg = config.build(None)["mvs"]
    assert cfg.zncc_window == 5
    got = {u: scaled_window(cfg, u).zncc_window for u in (0.75, 1.0, 1.5, 2.25, 3.0)}
    assert got == {0.75: 5, 1.0: 5, 1.5: 7, 2.25: 11, 3.0: 15}
    sad = config.build(None, ["mvs.cost=sad"])["mvs"]
    assert scaled_window(sad, 3.0) is sad


@pytest.mark.parametrize("cost", ["zncc", "sad"])
def test_the_numba_backend_computes_what_the_reference_path_computes(cost):
    """The optimised sweep (footprint boxes, the int32 ZNCC kernel, the range grid, reused
    buffers) against the unoptimised one: the same planes but for float rounding, the same
    pixels seen, the same best costs to 1e-3."""
    from tests.geometry.scenes import step_scene

    cam, views, poses = step_scene()
    ref, truth = views[0]
    srcs = [(img, cam, pose) for (img, _), pose in zip(views[1:], poses[1:], strict=True)]
    cfg = MvsConfig(width=0, height=0, num_planes=48, near_m=0.5, far_m=8.0, cost=cost)
    hooked = {}
    d_new, c_new, i_new = mvs_sweep.sweep_view(
        ref, cam, poses[0], srcs, cfg, slice_hook=lambda k, f: hooked.setdefault(k, f.copy())
    )
    old = dataclasses.replace(cfg, backend="reference")
    d_old, c_old, i_old = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, old)
    assert np.array_equal(d_new > 0, d_old > 0) and (d_new > 0).mean() > 0.5
    known = d_new > 0
    assert np.mean(np.abs(i_new - i_old)[known] <= 1e-3) > 0.999
    np.testing.assert_allclose(c_new[known], c_old[known], atol=1e-3)
    # the slices handed to slice_hook are the filtered costs whose minimum is the best cost
    stack = np.stack([hooked[k] for k in range(cfg.num_planes)])
    np.testing.assert_allclose(stack.min(0)[known], c_new[known], atol=1e-6)
    assert np.mean(np.abs(d_new[known] - truth[known]) / truth[known] < 0.05) > 0.8


def test_shiftable_windows_fatten_a_depth_step_less():
    """At a textured depth step the centred ZNCC window straddles the edge and gives pixels
    near it the other surface's depth (foreground fattening); with mvs.shiftable_window the
    window that lies on the pixel's own side wins: fewer wrong pixels next to the step, about
    as few elsewhere (measured: 15-17 % -> 6-7 % within 5 px of the step, seeds 0-2)."""
    from tests.geometry.scenes import step_scene

    for seed in range(3):
        cam, views, poses = step_scene(seed, H=96, W=128)
        ref, truth = views[0]
        srcs = [(img, cam, pose) for (img, _), pose in zip(views[1:], poses[1:], strict=True)]
        x0 = int(np.where((np.diff(truth, axis=1) != 0).any(0))[0][0])
        near = np.zeros(truth.shape, bool)
        near[:, max(0, x0 - 4) : x0 + 6] = True
        wrong = {}
        for shiftable in (False, True):
            cfg = MvsConfig(
                width=0,
                height=0,
                num_planes=48,
                near_m=0.5,
                far_m=8.0,
                zncc_window=7,
                shiftable_window=shiftable,
            )
            d, _, _ = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, cfg)
            assert (d > 0).all()
            bad = np.abs(d - truth) / truth > 0.05
            wrong[shiftable] = (bad[near].mean(), bad[~near].mean())
        assert wrong[True][0] < 0.6 * wrong[False][0], wrong
        assert wrong[True][1] < wrong[False][1] + 0.01, wrong


def test_shiftable_windows_need_a_windowed_cost():
    from rigdata.errors import InputError

    with pytest.raises(InputError, match="shiftable_window"):
        MvsConfig(cost="sad", shiftable_window=True)


def test_views_are_swept_longest_first_and_yielded_in_view_order():
    import threading

    import numba

    if numba.get_num_threads() < 2:
        pytest.skip("needs two numba threads")
    started, lock = [], threading.Lock()
    # the first two sweeps wait for each other: the two threads have then each taken one view
    # from the pool's queue before any third starts (an instant sweep let a thread take the
    # third view and record it before the other thread recorded the second: a flaky order)
    both = threading.Barrier(2, timeout=30)

    def sweep(v):
        with lock:
            started.append(v)
            first_two = len(started) <= 2
        if first_two:
            both.wait()
        return v * 10

    views = [0, 1, 2, 3, 4]
    work = [1.0, 5.0, 2.0, 9.0, 3.0]
    cfg = MvsConfig(view_threads=2)
    out = list(mvs_sweep.sweep_views(views, sweep, cfg, work))
    assert out == [(v, v * 10) for v in views]
    assert set(started[:2]) == {3, 1}  # the two largest estimates start first
    assert sorted(started) == views


def test_sweep_work_counts_the_footprints():
    from rigdata.geometry.camera import PinholeCamera, Pose

    cam = PinholeCamera(64, 48, 60.0, 60.0, 31.5, 23.5)
    img = np.zeros((48, 64), np.uint8)
    cfg = MvsConfig(num_planes=32, near_m=0.5, far_m=50.0)
    near = Pose(np.eye(3), np.array([0.05, 0.0, 0.0]))  # 5 cm to the side
    far = Pose(np.eye(3), np.array([2.0, 0.0, 0.0]))  # 2 m: near planes leave its view
    w_near = mvs_sweep.sweep_work(
        cam, Pose(np.eye(3), np.zeros(3)), [(img, cam, near)], cfg, every=1
    )
    w_far = mvs_sweep.sweep_work(cam, Pose(np.eye(3), np.zeros(3)), [(img, cam, far)], cfg, every=1)
    assert 0 < w_far < w_near <= 32 * 64 * 48
