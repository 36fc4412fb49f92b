"""The torch plane sweep (mvs.backend = "torch") on CPU against the numba path."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rigdata.checks import check_torch_device  # noqa: E402
from rigdata.mvs import sweep as mvs_sweep  # noqa: E402
from rigdata.mvs.bilateral import BilateralGrid  # noqa: E402
from rigdata.mvs.torch_sweep import TorchGrid, chunk_planes  # noqa: E402
from rigdata.stages.mvs import MvsConfig  # noqa: E402
from tests.geometry.scenes import step_scene as _scene  # noqa: E402


def test_torch_grid_matches_the_numba_grid():
    rng = np.random.default_rng(2)
    g = (rng.random((40, 55)) * 255).astype(np.float32)
    g[:, 25:] = 200
    cost = rng.uniform(0, 100, (3, 40, 55)).astype(np.float32)
    want = np.stack([BilateralGrid(g, 3.0, 12.5).filter(c) for c in cost])
    got = TorchGrid(torch.as_tensor(g), 3.0, 12.5).filter(torch.as_tensor(cost)).numpy()
    np.testing.assert_allclose(got, want, atol=2e-3)


@pytest.mark.parametrize(("cost", "shiftable"), [("zncc", False), ("sad", False), ("zncc", True)])
def test_torch_sweep_agrees_with_numba_on_cpu(cost, shiftable):
    cam, views, poses = _scene()
    cfg = MvsConfig(
        width=0,
        height=0,
        num_planes=48,
        near_m=0.5,
        far_m=8.0,
        cost=cost,
        shiftable_window=shiftable,
    )
    ref, truth = views[0]
    srcs = [(img, cam, pose) for (img, _), pose in zip(views[1:], poses[1:], strict=True)]
    d_numba, c_numba, i_numba = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, cfg)
    tcfg = dataclasses.replace(cfg, backend="torch", torch_memory_gb=0.002)  # several chunks
    assert chunk_planes(ref.size, tcfg.torch_memory_gb) < cfg.num_planes
    d_torch, c_torch, i_torch = mvs_sweep.sweep_view(ref, cam, poses[0], srcs, tcfg)
    assert np.array_equal(d_numba > 0, d_torch > 0)
    known = d_numba > 0
    assert np.mean(np.abs(i_numba - i_torch)[known] <= 1) > 0.99
    # both find the scene: most known pixels within 5 % of the true depth
    for d in (d_numba, d_torch):
        assert np.mean(np.abs(d[known] - truth[known]) / truth[known] < 0.05) > 0.8


def test_torch_backend_settings_are_checked():
    from rigdata.errors import InputError

    with pytest.raises(Exception, match="best_views_fraction"):
        MvsConfig(backend="torch", best_views_fraction=0.5)
    with pytest.raises(Exception, match="mvs.backend"):
        MvsConfig(device="cuda")
    with pytest.raises(Exception, match="device"):
        MvsConfig(backend="torch", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA device"):
            check_torch_device("cuda")
    check_torch_device("cpu")
