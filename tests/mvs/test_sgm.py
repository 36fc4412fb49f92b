"""Semi-global aggregation of the cost volume (rigdata.mvs.sgm): the recursion against a
plain-numpy one, what it does on a textureless patch, and its settings."""

import numpy as np
import pytest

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
    np.testing.assert_allclose(smin, S.min(1), rtol=1e-4)
    assert np.array_equal(idx, want)
    np.testing.assert_allclose(cost, C.reshape(H * W, D)[np.arange(H * W), want], atol=1e-6)
    inner = (want > 0) & (want < D - 1)
    rows = np.arange(H * W)[inner]
    np.testing.assert_allclose(sprev[inner], S[rows, want[inner] - 1], rtol=1e-4)
    np.testing.assert_allclose(snext[inner], S[rows, want[inner] + 1], rtol=1e-4)
    assert np.isinf(sprev[want == 0]).all() and np.isinf(snext[want == D - 1]).all()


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
    with pytest.raises(InputError, match="sgm_paths"):
        MvsConfig(sgm_paths=8, backend="torch")
    with pytest.raises(InputError, match="sgm_p1"):
        MvsConfig(sgm_paths=8, sgm_p1=-1.0)
