"""The torch plane sweep (mvs.backend = "torch") on CPU against the numba path."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rigdata.geometry.bilateral import BilateralGrid  # noqa: E402
from rigdata.geometry.camera import PinholeCamera, Pose  # noqa: E402
from rigdata.geometry.torch_sweep import TorchGrid, chunk_planes  # noqa: E402
from rigdata.stages import mvs  # noqa: E402


def _scene(seed: int = 0, H: int = 72, W: int = 96):
    """A textured fronto-parallel step (near left, far right) seen by a reference camera and
    three shifted sources, rendered by sampling one texture at each camera's ray hit."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur((rng.random((400, 400)) * 230 + 20).astype(np.float32), (0, 0), 1.2)
    cam = PinholeCamera(W, H, 80.0, 80.0, (W - 1) / 2, (H - 1) / 2)
    z_of = lambda X: np.where(X < 0.0, 1.0, 2.0)  # noqa: E731

    def render(center):
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
        rx, ry = (xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy
        # intersect with the near plane first; keep it where it lies left of x = 0
        X1 = center[0] + rx * (1.0 - center[2])
        Y1 = center[1] + ry * (1.0 - center[2])
        X2 = center[0] + rx * (2.0 - center[2])
        Y2 = center[1] + ry * (2.0 - center[2])
        near = X1 < 0
        X, Y = np.where(near, X1, X2), np.where(near, Y1, Y2)
        u = (X * 120 + 200).astype(np.float32)
        v = (Y * 120 + 200).astype(np.float32)
        img = cv2.remap(tex, u, v, cv2.INTER_LINEAR)
        return np.clip(np.rint(img), 1, 255).astype(np.uint8), np.where(near, 1.0, 2.0)

    centers = [np.zeros(3), np.array([0.06, 0, 0]), np.array([-0.06, 0, 0]), np.array([0, 0.05, 0])]
    views = [render(c) for c in centers]
    poses = [Pose(np.eye(3), -c) for c in centers]  # cam_from_world
    _ = z_of
    return cam, views, poses


def test_torch_grid_matches_the_numba_grid():
    rng = np.random.default_rng(2)
    g = (rng.random((40, 55)) * 255).astype(np.float32)
    g[:, 25:] = 200
    cost = rng.uniform(0, 100, (3, 40, 55)).astype(np.float32)
    want = np.stack([BilateralGrid(g, 3.0, 12.5).filter(c) for c in cost])
    got = TorchGrid(torch.as_tensor(g), 3.0, 12.5).filter(torch.as_tensor(cost)).numpy()
    np.testing.assert_allclose(got, want, atol=2e-3)


@pytest.mark.parametrize("cost", ["zncc", "sad"])
def test_torch_sweep_agrees_with_numba_on_cpu(cost):
    cam, views, poses = _scene()
    cfg = mvs.MvsConfig(width=0, height=0, num_planes=48, near_m=0.5, far_m=8.0, cost=cost)
    ref, truth = views[0]
    srcs = [(img, cam, pose) for (img, _), pose in zip(views[1:], poses[1:], strict=True)]
    d_numba, c_numba, i_numba = mvs.sweep_view(ref, cam, poses[0], srcs, cfg)
    tcfg = dataclasses.replace(cfg, backend="torch", torch_memory_gb=0.002)  # several chunks
    assert chunk_planes(ref.size, tcfg.torch_memory_gb) < cfg.num_planes
    d_torch, c_torch, i_torch = mvs.sweep_view(ref, cam, poses[0], srcs, tcfg)
    assert np.array_equal(d_numba > 0, d_torch > 0)
    known = d_numba > 0
    assert np.mean(np.abs(i_numba - i_torch)[known] <= 1) > 0.99
    # both find the scene: most known pixels within 5 % of the true depth
    for d in (d_numba, d_torch):
        assert np.mean(np.abs(d[known] - truth[known]) / truth[known] < 0.05) > 0.8


def test_torch_backend_settings_are_checked():
    from rigdata.errors import InputError

    with pytest.raises(Exception, match="best_views_fraction"):
        mvs.MvsConfig(backend="torch", best_views_fraction=0.5)
    with pytest.raises(Exception, match="mvs.backend"):
        mvs.MvsConfig(device="cuda")
    with pytest.raises(Exception, match="device"):
        mvs.MvsConfig(backend="torch", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA device"):
            mvs.check_torch_device("cuda")
    mvs.check_torch_device("cpu")
