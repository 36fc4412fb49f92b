"""``rigdata evaluate``: the supplement's B.4 metrics of a checkpoint on a shard split.

For every sample of the split the model's D_ref is compared with the right view's
ground truth: MAE, RMSE, bad-1.25/2/3, each weighted by C_gt (all pixels) and by C_occ
(pixels occluded in the left view); plain and affine-fitted (the paper's "*" rows:
alpha, beta by weighted least squares against the ground truth, per image). Metrics
are computed per image and averaged over the images (images with no occluded weight
are left out of the occluded columns).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import torch

from rigdata.errors import InputError
from rigdata.io.layout import ShardsLayout
from rigdata.train.data import loader
from rigdata.train.metrics import THRESHOLDS, weighted_affine_fit, weighted_metrics
from rigdata.train.model import Du2Net
from rigdata.train.trainer import load_checkpoint

__all__ = ["run", "evaluate_model", "summary", "format_table"]

log = logging.getLogger(__name__)
METRICS = ["mae", "rmse"] + [f"bad_{d:g}" for d in THRESHOLDS]


def _mean(rows: list[dict]) -> dict:
    out = {}
    for k in METRICS:
        v = [r[k] for r in rows if not math.isnan(r[k])]
        out[k] = float(np.mean(v)) if v else float("nan")
    return out


@torch.no_grad()
def evaluate_model(
    model: Du2Net,
    shards: str | Path,
    split: str = "test",
    prediction_dir: str | Path | None = None,
    progress: bool = True,
) -> tuple[dict[str, list[dict]], list[str]]:
    """Per-sample metrics of ``model`` (put in eval mode, then back in the mode it was in) on a
    split: ``({"all": [...], "all*": [...], "occ": [...], "occ*": [...]}, keys)``."""
    from tqdm import tqdm

    per: dict[str, list[dict]] = {"all": [], "all*": [], "occ": [], "occ*": []}
    keys: list[str] = []
    pdir = Path(prediction_dir) if prediction_dir else None
    if pdir:
        pdir.mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    try:
        for b in tqdm(
            loader(shards, split, 1, 0),
            desc=f"evaluate {model.variant}",
            unit="sample",
            disable=not progress,
        ):
            o = model(b)
            pred = o["ref"][0, 0].cpu().numpy()
            gt, c, occ = (b[k][0, 0].numpy() for k in ("disp", "conf", "occ"))
            a, bb = weighted_affine_fit(pred, gt, c)
            fit = a + bb * pred
            per["all"].append(weighted_metrics(pred, gt, c))
            per["all*"].append(weighted_metrics(fit, gt, c))
            per["occ"].append(weighted_metrics(pred, gt, occ))
            ao, bo = weighted_affine_fit(pred, gt, occ) if occ.sum() > 0 else (0.0, 1.0)
            per["occ*"].append(weighted_metrics(ao + bo * pred, gt, occ))
            keys.append(b["key"][0])
            if pdir:
                _save_prediction(pdir, b["key"][0], pred, gt, c, b["right"][0].numpy())
    finally:
        model.train(was_training)
    return per, keys


def summary(per: dict[str, list[dict]]) -> dict:
    """The mean over images of every metric, per weighting (``all``, ``all*``, ``occ``, ``occ*``)."""
    return {k: _mean(v) for k, v in per.items()}


def run(
    checkpoint: str | Path,
    shards: str | Path,
    split: str = "test",
    device: str = "cpu",
    prediction_dir: str | Path | None = None,
    out_json: str | Path | None = None,
    progress: bool = True,
) -> dict:
    from rigdata.io import shards as shards_io

    ck = load_checkpoint(checkpoint, device)
    shards_io.check_shards(shards, split)
    model = Du2Net(ck["variant"]).to(device)
    model.load_state_dict(ck["model"])
    per, keys = evaluate_model(model, shards, split, prediction_dir, progress)
    if not keys:
        raise InputError(f"no {split} samples to evaluate", ShardsLayout(shards).index)
    res = {
        "checkpoint": str(checkpoint),
        "variant": ck["variant"],
        "step": ck["step"],
        "split": split,
        "samples": len(keys),
        "weighting": "per image, then the mean over images",
        "metrics": summary(per),
        "per_sample": {k: {p: per[p][i] for p in per} for i, k in enumerate(keys)},
    }
    if out_json:
        Path(out_json).parent.mkdir(parents=True, exist_ok=True)
        Path(out_json).write_text(json.dumps(res, indent=1))
    return res


def _save_prediction(pdir: Path, key: str, pred, gt, conf, right) -> None:
    from rigdata.io.images import write_exr, write_png
    from rigdata.viz.previews import colorize, label

    write_exr(pdir / f"{key}.exr", pred.astype(np.float32))
    dmax = (
        max(1.0, float(np.percentile(gt[conf > 0.5], 99)))
        if (conf > 0.5).any()
        else max(1.0, float(pred.max()))
    )
    tiles = [
        label((right.transpose(1, 2, 0) * 255).astype(np.uint8), "right"),
        label(colorize(gt, 0, dmax, conf >= 0.5), "ground truth (conf >= 0.5)"),
        label(colorize(pred, 0, dmax), "prediction D_ref"),
    ]
    write_png(pdir / f"{key}.png", np.concatenate(tiles, axis=1))


def format_table(results: list[dict]) -> str:
    """The paper's Table 2 layout: one row per model (and its * row), all pixels || occluded pixels."""
    head = ["MAE", "RMSE"] + [f"d>{d:g}" for d in THRESHOLDS]
    lines = [
        f"{'':<16}|{'All Pixels':^40}||{'Occluded Pixels':^40}",
        f"{'Method':<16}|"
        + "".join(f"{h:>8}" for h in head)
        + "||"
        + "".join(f"{h:>8}" for h in head),
    ]

    def cells(m):
        return "".join(
            f"{m[k]:>8.3f}" if k in ("mae", "rmse") else f"{100 * m[k]:>7.1f}%" for k in METRICS
        )

    for r in results:
        for star in ("", "*"):
            m = r["metrics"]
            lines.append(
                f"{r['variant'] + star:<16}|"
                + cells(m["all" + star])
                + "||"
                + cells(m["occ" + star])
            )
    lines.append(
        f"({results[0]['samples']} {results[0]['split']} samples; bad-delta in % of C-weighted pixels; "
        "* = affine-fitted to the ground truth)"
    )
    return "\n".join(lines)
