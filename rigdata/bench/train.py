"""``rigdata bench train``: the Du2Net training step's time (forward, backward, Adam, batch 1)."""

from __future__ import annotations

import json
import logging
import time

import click
import numpy as np

log = logging.getLogger(__name__)


def bench_train(
    width: int = 560,
    height: int = 448,
    dp_width: int = 1250,
    dp_height: int = 1000,
    device: str = "cpu",
    steps: int = 5,
    variant: str = "du2net",
) -> dict:
    """One Du2Net training step (forward, backward, Adam) at ``width x height``, batch 1, with
    dual-pixel images of ``dp_width x dp_height``; median over ``steps`` after one warm-up."""
    import torch

    from rigdata.train.losses import total_loss
    from rigdata.train.model import Du2Net

    dev = torch.device(device)
    torch.manual_seed(0)
    m = Du2Net(variant).to(dev)
    opt = torch.optim.Adam(m.parameters(), lr=3e-5)
    left, right = (
        torch.rand(1, 3, height, width, device=dev),
        torch.rand(1, 3, height, width, device=dev),
    )
    dp = torch.rand(1, 2, dp_height, dp_width, device=dev)
    ys, xs = torch.meshgrid(
        torch.arange(height, device=dev, dtype=torch.float32),
        torch.arange(width, device=dev, dtype=torch.float32),
        indexing="ij",
    )
    s = 0.7  # rectified px -> DP px, about the paper preset's
    w_r = torch.stack(
        [(xs - width / 2) * s + dp_width / 2, (ys - height / 2) * s + dp_height / 2], -1
    )[None]
    gt = torch.rand(1, 1, height, width, device=dev) * 64
    conf = torch.ones_like(gt)
    lam = {"dp": 1.0, "dc": 10.0, "unref": 1.0, "ref": 1.0}
    times = []
    for i in range(steps + 1):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        o = m({"left": left, "right": right, "dp": dp, "w_r": w_r})
        loss, _ = total_loss(o, gt, conf, lam)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    name = (
        torch.cuda.get_device_name(dev)
        if dev.type == "cuda"
        else f"cpu ({torch.get_num_threads()} threads)"
    )
    return {
        "variant": variant,
        "size": [width, height],
        "dp_size": [dp_width, dp_height],
        "device": name,
        "step_ms_median": round(1000 * float(np.median(times)), 1),
        "step_ms": [round(1000 * t, 1) for t in times],
    }


@click.command("train")
@click.option(
    "--size",
    default="560x448",
    show_default=True,
    help="Rectified size, W x H (paper: 448x560).",
)
@click.option("--dp-size", default="1250x1000", show_default=True, help="Dual-pixel size, W x H.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--steps", default=5, show_default=True)
@click.option(
    "--variant",
    default="du2net",
    show_default=True,
    type=click.Choice(["du2net", "dc-only", "rgb-refine"]),
)
def train_cmd(size, dp_size, device, steps, variant):
    """Du2Net training step time (forward + backward + Adam, batch 1)."""
    w, h = (int(x) for x in size.lower().split("x"))
    dw, dh = (int(x) for x in dp_size.lower().split("x"))
    click.echo(json.dumps(bench_train(w, h, dw, dh, device, steps, variant)))
