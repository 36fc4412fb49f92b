"""The torch confidence (confidence.backend = "torch") on CPU against the numba/numpy path."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rigdata.geometry.consistency import pair_consistency, top2_product_diverse  # noqa: E402
from rigdata.geometry.torch_consistency import (  # noqa: E402
    near_depth_edge_torch,
    pair_consistency_torch,
    top2_product_torch,
)
from rigdata.stages.confidence import near_depth_edge  # noqa: E402
from tests.geometry.test_consistency import _views  # noqa: E402


def test_pair_consistency_equals_the_numba_kernel(tiny_capture):
    V = _views(tiny_capture)
    ki, pi, di = V["p2_wide"]
    rng = np.random.default_rng(0)
    noisy = (di * rng.uniform(0.97, 1.03, di.shape)).astype(np.float32)
    noisy[::7, ::5] = 0  # unknown pixels
    for other in ("p0_tele", "p4_wide"):
        kj, pj, dj = V[other]
        dj = dj.copy()
        dj[::3, ::11] = 0
        for sigma in (1.0, 2.5):
            want = pair_consistency(noisy, ki, pi, dj, kj, pj, sigma)
            got = pair_consistency_torch(
                torch.as_tensor(noisy), ki, pi, torch.as_tensor(dj), kj, pj, sigma
            )
            assert got.dtype == torch.float32 and 0.05 < float((got > 0).float().mean())
            np.testing.assert_allclose(got.numpy(), want, atol=1e-5)


def test_top2_product_equals_numpy_with_and_without_the_angle_rule():
    rng = np.random.default_rng(1)
    cs = [rng.random((30, 40)).astype(np.float32) for _ in range(5)]
    cs[2][:5] = cs[0][:5]  # ties
    baselines = [
        np.array(b, float) for b in ([1, 0, 0], [-1, 0.05, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1])
    ]
    for angle in (0.0, 20.0, 60.0):
        want = top2_product_diverse(cs, baselines, angle)
        got = top2_product_torch(torch.as_tensor(np.stack(cs)), baselines, angle)
        np.testing.assert_allclose(got.numpy(), want, atol=1e-7)
    with pytest.raises(ValueError):
        top2_product_torch(torch.as_tensor(np.stack(cs[:1])), baselines[:1], 0.0)


def test_the_edge_band_equals_the_opencv_one():
    rng = np.random.default_rng(2)
    mvs_cfg = {"near_m": 0.2, "far_m": 100.0, "num_planes": 256}
    depth = np.where(rng.random((50, 70)) < 0.5, 2.0, 9.0).astype(np.float32)
    depth = np.repeat(np.repeat(depth[::5, ::5], 5, 0), 5, 1)  # blocks: jumps between them
    depth *= rng.uniform(0.99, 1.01, depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0  # unknown
    for band, far in ((1, 1), (3, 3), (5, 5), (5, 2), (3, 0)):
        want = near_depth_edge(depth, mvs_cfg, band, 4.0, far)
        got = near_depth_edge_torch(torch.as_tensor(depth), mvs_cfg, band, 4.0, far).numpy()
        assert 0.05 < want.mean() < 0.95
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("k", [2, 3, 5, 9])
def test_kth_pair_product_torch_matches_numpy(k):
    from rigdata.geometry.consistency import kth_pair_product
    from rigdata.geometry.torch_consistency import kth_pair_product_torch

    rng = np.random.default_rng(k)
    cs = [rng.random((6, 9)).astype(np.float32) for _ in range(5)]
    got = kth_pair_product_torch(torch.as_tensor(np.stack(cs)), k).numpy()
    np.testing.assert_allclose(got, kth_pair_product(cs, k), atol=1e-7)
