"""Du²Net building blocks: affine fit, DP volume warp, soft-argmax, shapes of every variant."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rigdata.train.model import Du2Net, affine_fit, confidence_volume, soft_argmax, warp_dp_volume  # noqa: E402


def test_affine_fit_matches_lstsq_on_the_augmented_system():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 2, (2, 300))
    y = 3.0 + 0.7 * x + rng.normal(0, 0.3, (2, 300))
    g = 0.1
    a, b = affine_fit(torch.tensor(x), torch.tensor(y), g)
    for i in range(2):
        # rows [1, d_i] -> y_i, plus sqrt(g) [1, 0] -> 0 and sqrt(g) [0, 1] -> sqrt(g)
        A = np.concatenate(
            [np.stack([np.ones(300), x[i]], 1), [[np.sqrt(g), 0]], [[0, np.sqrt(g)]]]
        )
        rhs = np.concatenate([y[i], [0, np.sqrt(g)]])
        ref = np.linalg.lstsq(A, rhs, rcond=None)[0]
        np.testing.assert_allclose([a[i].item(), b[i].item()], ref, rtol=1e-9)


def test_affine_fit_is_differentiable_and_regularised():
    x = torch.zeros(
        1, 10, dtype=torch.float64, requires_grad=True
    )  # no information: stays near (0, 1)
    y = torch.zeros(1, 10, dtype=torch.float64)
    a, b = affine_fit(x, y, 0.1)
    assert abs(a.item()) < 1e-9 and abs(b.item() - 1) < 1e-9
    (a + b).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def _vol(B=1, D=17, H=6, W=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(torch.randn(B, D, H, W, generator=g, dtype=torch.float64), 1)


def _grid(B, H, W, dx=0.0, dy=0.0):
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    return torch.stack([xs + dx, ys + dy], -1).expand(B, H, W, 2)


def test_dp_volume_warp_identity_and_shift():
    vol = _vol()
    dp_values = torch.linspace(-4, 4, 17, dtype=torch.float64)
    a0, b1 = torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64)
    same = warp_dp_volume(vol, _grid(1, 6, 7), dp_values, a0, b1, dp_values)
    torch.testing.assert_close(same, vol, rtol=1e-12, atol=1e-12)
    # a known shift of the sampling grid by +2 px in x moves the volume by 2 px; outside = 0
    sh = warp_dp_volume(vol, _grid(1, 6, 7, dx=2.0), dp_values, a0, b1, dp_values)
    torch.testing.assert_close(sh[..., :5], vol[..., 2:], rtol=1e-12, atol=1e-12)
    assert torch.all(sh[..., 5:] == 0)
    # the affine moves it along disparity: alpha = 1 DC px with beta = 1 is 2 hypotheses (0.5 apart)
    al = warp_dp_volume(
        vol, _grid(1, 6, 7), dp_values, torch.ones(1, dtype=torch.float64), b1, dp_values
    )
    torch.testing.assert_close(al[:, 2:], vol[:, :-2], rtol=1e-12, atol=1e-12)
    assert torch.all(al[:, :2] == 0)


def test_soft_argmax_of_one_hot():
    values = torch.arange(17, dtype=torch.float64) * 8
    conf = torch.zeros(2, 17, 3, 4, dtype=torch.float64)
    conf[0, 5] = 1
    conf[1, 16] = 1
    d = soft_argmax(conf, values)
    assert d.shape == (2, 3, 4)
    assert torch.all(d[0] == 40) and torch.all(d[1] == 128)
    c = confidence_volume(torch.tensor([[0.0, 10.0]]).view(1, 2, 1, 1), t=0.5)
    assert c[0, 0].item() > 0.999  # low cost = high confidence


@pytest.mark.parametrize("variant", ["du2net", "dc-only", "rgb-refine"])
def test_variants_shapes_and_gradients(variant):
    torch.manual_seed(0)
    m = Du2Net(variant)
    left, right = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    dp = torch.rand(1, 2, 20, 28)
    w_r = _grid(1, 32, 48).float() * 0.55
    o = m({"left": left, "right": right, "dp": dp, "w_r": w_r})
    for k in ("dc", "unref", "ref"):
        assert o[k].shape == (1, 1, 32, 48)
    assert (o["dp_fit"] is None) == (variant == "dc-only")
    o["ref"].mean().backward()
    grads = {n for n, p in m.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    if variant == "du2net":
        assert any(n.startswith("refine.dp") for n in grads)  # DP features feed the refinement
    if variant != "dc-only":
        assert any(n.startswith("dp_cost") for n in grads)  # and the fused volume
    with pytest.raises(ValueError):
        m(
            {
                "left": torch.rand(1, 3, 30, 48),
                "right": torch.rand(1, 3, 30, 48),
                "dp": dp,
                "w_r": w_r,
            }
        )
    # the model takes what it declares, and says what is missing
    assert m.inputs[:2] == ("left", "right") and (("dp" in m.inputs) == (variant != "dc-only"))
    if variant != "dc-only":
        with pytest.raises(ValueError, match="dp"):
            m({"left": left, "right": right})
    else:
        assert m({"left": left, "right": right})["ref"].shape == (1, 1, 32, 48)
