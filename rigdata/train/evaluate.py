"""``rigdata evaluate``: the supplement's B.4 metrics of a checkpoint on a shard split.

For every sample of the split the model's D_ref is compared with the right view's
ground truth: MAE, RMSE, bad-1.25/2/3, each weighted by C_gt (all pixels) and by C_occ
(pixels occluded in the left view); plain and affine-fitted (the paper's "*" rows:
alpha, beta by weighted least squares against the ground truth, per image). Metrics
are computed per image and averaged over the images (images with no occluded weight
are left out of the occluded columns).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch

from rigdata import __version__
from rigdata.errors import InputError
from rigdata.io.atomic import claim_output_dir
from rigdata.io.jsonio import write_json
from rigdata.io.layout import ShardsLayout
from rigdata.io.ownership import check_replaceable_json, child
from rigdata.train.checkpoint import check_device, load_checkpoint, model_from_checkpoint
from rigdata.train.data import loader
from rigdata.train.metrics import THRESHOLDS, weighted_affine_fit, weighted_metrics
from rigdata.train.model import Du2Net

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
    against: str = "rigdata",
) -> tuple[dict[str, list[dict]], list[str]]:
    """Per-sample metrics of ``model`` (put in eval mode, then back in the mode it was in) on a
    split: ``({"all": [...], "all*": [...], "occ": [...], "occ*": [...]}, keys)``. ``against``:
    the reference, ``rigdata`` (the shards' ground truth weighted by C_gt) or ``truth`` (the
    simulator's exact disparity, ``pack.truth_labels``, every pixel where it is known weighted
    1; the occluded columns still weight by C_occ)."""
    from tqdm import tqdm

    per: dict[str, list[dict]] = {"all": [], "all*": [], "occ": [], "occ*": []}
    keys: list[str] = []
    pdir = Path(prediction_dir) if prediction_dir else None
    if pdir:  # a new, empty or rigdata-made predictions folder; file names checked (child)
        claim_output_dir(pdir, "predictions", "the prediction folder (--prediction-dir)")
    was_training = model.training
    model.eval()
    try:
        for b in tqdm(
            loader(shards, split, 1, 0, labels=against),
            desc=f"evaluate {model.variant}",
            unit="sample",
            disable=not progress,
        ):
            o = model(b)
            pred = o["ref"][0, 0].cpu().numpy()
            if not np.all(np.isfinite(pred)):  # never reported as a figure (MAE nan, bad-d 0 %)
                raise InputError(
                    f"the model predicts NaN or infinite disparities on sample {b['key'][0]}: "
                    "no metric can be computed; the checkpoint is unusable",
                )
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
    against: str = "rigdata",
) -> dict:
    from rigdata.io import shards as shards_io
    from rigdata.train.labels import LabelSource

    if against not in set(LabelSource) - {LabelSource.SGBM}:
        raise InputError(f"--against {against}: must be rigdata or truth")

    check_device(device)
    if out_json:  # before any work: never replaces the model, the shards or a user's file
        _check_out(Path(out_json), Path(checkpoint), Path(shards))
    if prediction_dir:
        claim_output_dir(prediction_dir, "predictions", "the prediction folder (--prediction-dir)")
    ck = load_checkpoint(checkpoint, device)
    shards_io.check_shards(shards, split)
    if (
        against == "truth"
        and "truth_disp_right.npy" not in shards_io.load_index(shards)["features"]
    ):
        raise InputError(
            "--against truth: these shards hold no exact truth (pack them with --set "
            "pack.truth_labels=true)",
            ShardsLayout(shards).index,
        )
    model = model_from_checkpoint(ck, checkpoint, device)
    per, keys = evaluate_model(model, shards, split, prediction_dir, progress, against)
    if not keys:
        raise InputError(f"no {split} samples to evaluate", ShardsLayout(shards).index)
    res = {
        "created_by": f"rigdata {__version__} evaluate",
        "checkpoint": str(checkpoint),
        "variant": ck["variant"],
        "step": ck["step"],
        "split": split,
        "against": against,
        "samples": len(keys),
        "weighting": "per image, then the mean over images",
        "metrics": summary(per),
        "per_sample": {k: {p: per[p][i] for p in per} for i, k in enumerate(keys)},
    }
    if out_json:
        _check_out(Path(out_json), Path(checkpoint), Path(shards))
        Path(out_json).parent.mkdir(parents=True, exist_ok=True)
        write_json(out_json, _no_nan(res))
    return res


def _check_out(out: Path, checkpoint: Path, shards: Path) -> None:
    """``--out``: a JSON report rigdata may write: not the checkpoint, nothing inside the shard
    folder, and missing or an earlier rigdata report (:func:`check_replaceable_json`)."""
    r = out.resolve()
    if r == checkpoint.resolve():
        raise InputError("--out is the checkpoint itself: give another file name", out)
    if shards.resolve() in r.parents or r == shards.resolve():
        raise InputError("--out is inside the shard folder: give a file outside it", out)
    check_replaceable_json(out, "--out")


def _no_nan(x):
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_no_nan(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _save_prediction(pdir: Path, key: str, pred, gt, conf, right) -> None:
    from rigdata.io.images import write_exr, write_png
    from rigdata.viz.previews import colorize, label

    # the key comes from a shard: a plain name inside pdir, never a path (child checks it)
    write_exr(child(pdir, key, "the sample key", ".exr"), pred.astype(np.float32))
    dmax = (
        max(1.0, float(np.percentile(gt[conf > 0.5], 99)))
        if (conf > 0.5).any()
        else max(1.0, float(pred.max()))
    )
    known = conf >= 0.5
    tiles = [
        label((right.transpose(1, 2, 0) * 255).astype(np.uint8), "right"),
        label(colorize(gt, 0, dmax, known), "ground truth (conf >= 0.5)"),
        label(colorize(pred, 0, dmax), "prediction D_ref"),
        # the error map: |D_ref - ground truth| where the reference is known, 0 (blue) to >= 2 px (red)
        label(colorize(np.abs(pred - gt), 0, 2.0, known), "|error|, 0..2 px"),
    ]
    write_png(child(pdir, key, "the sample key", ".png"), np.concatenate(tiles, axis=1))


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
