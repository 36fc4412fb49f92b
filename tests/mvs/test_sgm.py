"""Semi-global aggregation of the cost volume (rigdata.mvs.sgm): the recursion against a
plain-numpy one, what it does on a textureless patch, and its settings."""

import numpy as np
import pytest

from rigdata.errors import InputError
from rigdata.mvs import sweep as mvs_sweep
from rigdata.mvs.sgm import SCALE, SgmVolume
from rigdata.stages.mvs import MvsConfig

DIRS = ((1, 0), (0, 1), (1, 1), (-1, 1), (-1, 0), (0, -1), (-1, -1), (1, -1))


def _reference_sum(C, guide, p1, p2, grad, paths):
    """S = the sum over the paths of Hirschmüller's L_r, by the definition: C (H, W, D)."""
    H, W, D = C.shape
    dirs = DIRS[:2] + DIRS[4:6] if paths == 4 else DIRS
    S = np.zeros_like(C, dtype=np.float64)
    for dx, dy in dirs:
        L = np.full_like(C, np.nan, dtype=np.float64)
        ys = range(H) if dy >= 0 else range(H - 1, -1, -1)
        xs = list(range(W) if dx >= 0 else range(W - 1, -1, -1))
        if dy == 0:
            ys = range(H)
        for y in ys:
            for x in xs:
                qx, qy = x - dx, y - dy
                if not (0 <= qx < W and 0 <= qy < H):
                    L[y, x] = C[y, x]
                    continue
                q = L[qy, qx]
                assert not np.isnan(q).any()
                g = abs(guide[y, x] - guide[qy, qx])
                pen = max(p1, p2 * grad / g if g > grad else p2)
                up = np.r_[q[1:], np.inf] + p1
                down = np.r_[np.inf, q[:-1]] + p1
                v = np.minimum.reduce([q, up, down, np.full(D, q.min() + pen)])
                L[y, x] = C[y, x] + v - q.min()
        S += L
    return S


@pytest.mark.parametrize("paths", [4, 8])
def test_the_aggregation_is_hirschmullers_recursion(paths):
    rng = np.random.default_rng(paths)
    H, W, D = 7, 9, 12
    C = np.round(rng.uniform(0, 100, (H, W, D)) * SCALE) / SCALE
    guide = rng.uniform(0, 255, (H, W)).astype(np.float32)
    vol = SgmVolume(guide, D, 3.0, 20.0, 8.0, paths)
    for k in range(D):
        vol.put(k, C[:, :, k].astype(np.float32))
    cost, idx, smin, sprev, snext = vol.solve()
    S = _reference_sum(C, guide, 3.0, 20.0, 8.0, paths).reshape(H * W, D)
    want = S.argmin(1)
    assert np.array_equal(idx, want)
    np.testing.assert_allclose(cost, C.reshape(H * W, D)[np.arange(H * W), want], atol=1e-6)
    # the parabola's three costs: the pixel's own where they have a minimum at the plane
    flat, rows = C.reshape(H * W, D), np.arange(H * W)
    inner = (want > 0) & (want < D - 1)
    q = np.round(flat * SCALE)
    own = np.zeros(H * W, bool)
    own[inner] = (q[rows[inner], want[inner] - 1] > q[rows[inner], want[inner]]) & (
        q[rows[inner], want[inner] + 1] > q[rows[inner], want[inner]]
    )
    summed = inner & ~own
    assert own.any()
    np.testing.assert_allclose(smin[own], flat[rows[own], want[own]], atol=1e-6)
    np.testing.assert_allclose(sprev[own], flat[rows[own], want[own] - 1], atol=1e-6)
    np.testing.assert_allclose(snext[summed], S[rows[summed], want[summed] + 1], rtol=1e-4)
    np.testing.assert_allclose(sprev[summed], S[rows[summed], want[summed] - 1], rtol=1e-4)
    ends = ~inner & ~own
    assert np.isinf(sprev[want == 0]).all() and np.isinf(snext[want == D - 1]).all()
    np.testing.assert_allclose(smin[ends], S.min(1)[ends], rtol=1e-4)


def test_without_penalties_it_is_the_plain_argmin():
    rng = np.random.default_rng(3)
    H, W, D = 6, 5, 10
    C = rng.uniform(0, 100, (H, W, D)).astype(np.float32)
    vol = SgmVolume(np.zeros((H, W), np.float32), D, 0.0, 0.0, 8.0, 8)
    for k in range(D):
        vol.put(k, C[:, :, k])
    _, idx, _, _, _ = vol.solve()
    assert np.array_equal(idx.reshape(H, W), np.round(C * SCALE).argmin(2))


def test_a_textureless_patch_takes_the_plane_its_surroundings_agree_on():
    """A flat-grey square on a textured plane: inside it every plane costs about the same and
    the plain argmin follows the noise; the aggregation carries the surroundings' plane in."""
    from tests.geometry.scenes import step_scene

    # the far plane (z = 2 m) at texture u 230..320, v 155..245: reference pixels x 74..103,
    # y 33..62 (f = 80 px, centre 63.5, 47.5)
    cam, views, poses = step_scene(0, H=96, W=128, flat=(230, 320, 155, 245))
    ref, truth = views[0]
    srcs = [(img, cam, pose) for (img, _), pose in zip(views[1:], poses[1:], strict=True)]
    assert ref[40:56, 80:97].std() < 1.0
    wrong = {}
    for paths in (0, 8):
        cfg = MvsConfig(
            width=0, height=0, num_planes=48, near_m=0.5, far_m=8.0,
            sgm_paths=paths, sgm_p1=16.0, sgm_p2=128.0,
        )  # fmt: skip
        d, best, _ = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, cfg)
        bad = np.abs(d - truth) / truth > 0.05
        inner = np.zeros(bad.shape, bool)
        inner[39:57, 80:98] = True
        wrong[paths] = (bad[inner].mean(), bad[~inner].mean())
        assert np.isfinite(best).all()
    assert wrong[0][0] > 0.2, wrong  # the plain argmin is lost in the patch
    assert wrong[8][0] < 0.05, wrong
    assert wrong[8][1] <= wrong[0][1] + 0.01, wrong


def test_settings_are_checked():
    from rigdata.errors import InputError

    with pytest.raises(InputError, match="sgm_paths"):
        MvsConfig(sgm_paths=6)
    with pytest.raises(InputError, match="sgm_p2"):
        MvsConfig(sgm_paths=8, sgm_p1=10.0, sgm_p2=5.0)
    with pytest.raises(InputError, match="sgm_p1"):
        MvsConfig(sgm_paths=8, sgm_p1=-1.0)


def test_the_torch_sweep_aggregates_as_the_numba_one():
    pytest.importorskip("torch")
    import dataclasses

    from tests.geometry.scenes import step_scene

    cam, views, poses = step_scene(0, H=72, W=96, flat=(230, 320, 155, 245))
    ref, _ = views[0]
    srcs = [(img, cam, pose) for (img, _), pose in zip(views[1:], poses[1:], strict=True)]
    cfg = MvsConfig(
        width=0, height=0, num_planes=32, near_m=0.5, far_m=8.0, sgm_paths=8,
        sgm_p1=16.0, sgm_p2=128.0,
    )  # fmt: skip
    d_n, c_n, i_n = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, cfg)
    tcfg = dataclasses.replace(cfg, backend="torch", device="cpu")
    d_t, c_t, i_t = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, tcfg)
    known = (d_n > 0) & (d_t > 0)
    assert known.mean() > 0.9
    # the torch filter rounds differently: the same plane, the sub-plane offsets close
    assert np.mean(np.abs(i_n - i_t)[known] <= 0.5) > 0.99
    assert np.median(np.abs(i_n - i_t)[known]) < 0.02


def test_the_stage_aggregates_with_the_views_colours(tiny_capture, tmp_path):
    """`rigdata build-gt`'s MVS with mvs.sgm_paths = 8 on a `tiny` capture (truth calibration):
    every view gets a depth, the profile counts the aggregation's seconds, and more pixels are
    within one plane of the truth than with the streaming argmin."""
    from rigdata import config
    from rigdata.audit.mvs import truth_at_mvs
    from rigdata.geometry.depth_edges import plane_spacing
    from rigdata.io.images import read_exr
    from rigdata.io.jsonio import read_json
    from rigdata.io.layout import TruthLayout, WorkLayout
    from rigdata.stages import build_gt

    share = {}
    for paths in (0, 8):
        work = tmp_path / f"w{paths}"
        cfgs = config.build(None, [f"mvs.sgm_paths={paths}", "mvs.num_planes=64"])
        build_gt.run(
            cfgs, tiny_capture, work, calibration=tiny_capture / "truth/calibration.json",
            progress=False,
        )  # fmt: skip
        lay, truth = WorkLayout(work), TruthLayout(tiny_capture / "truth")
        rec = read_json(lay.record("mvs"))
        assert (rec["stats"]["profile_s"]["sgm"] > 0) == bool(paths)
        sp = plane_spacing(rec["config"])
        cams = read_json(lay.mvs_cameras)
        ok = n = 0
        for v in rec["stats"]["views"]:
            d = read_exr(lay.depth(v))
            t = truth_at_mvs(read_exr(truth.depth(v)), cams[v], d.shape)
            m = (t > 0) & (d > 0)
            ok += (np.abs(1 / d[m] - 1 / t[m]) / sp <= 1).sum()
            n += (t > 0).sum()
        share[paths] = ok / n
    assert share[8] > share[0] + 0.02, share


def test_views_swept_at_once_hold_their_volumes_within_the_budget(monkeypatch):
    """With the aggregation, a many-core machine (16 numba threads here) sweeps only as many
    views at once as their volumes fit in three quarters of the memory budget; without it, as
    many as it has threads. An explicit mvs.view_threads is counted by the memory check
    itself."""
    import numba

    from rigdata.geometry.camera import PinholeCamera
    from rigdata.mvs.sgm import volume_bytes
    from rigdata.stages.mvs import views_at_once

    cams = {f"v{i}": PinholeCamera(1008, 756, 800.0, 800.0, 504.0, 378.0) for i in range(10)}
    per = volume_bytes(1008, 756, 256)
    monkeypatch.setattr(numba, "get_num_threads", lambda: 16)
    monkeypatch.setenv("RIGDATA_MEMORY_GB", "4")
    assert views_at_once(MvsConfig(sgm_paths=8), cams).view_threads == int(3e9 // per) == 2
    assert views_at_once(MvsConfig(sgm_paths=8, view_threads=1), cams).view_threads == 1
    assert views_at_once(MvsConfig(sgm_paths=0), cams).view_threads == 0  # all 16
    with pytest.raises(InputError, match="sgm_paths 8"):
        MvsConfig(sgm_paths=8, view_threads=16)  # 16 volumes: 21 GB against 4
    monkeypatch.setenv("RIGDATA_MEMORY_GB", "40")
    assert views_at_once(MvsConfig(sgm_paths=8), cams).view_threads == 0
