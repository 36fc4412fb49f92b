"""``rigdata bench two-view``: fit and check the calibrated two-view confidence (issue 27, item 4).

A two-view capture has one partner per view, so the paper's confidence (the product of two
consistencies) does not apply; :mod:`rigdata.geometry.two_view_confidence` predicts instead the
probability that a pixel's disparity is within 1 px. This benchmark makes the data to fit it
and to check it, from simulated captures with exact truth:

* from each capture given (``--fit`` and ``--test``: folders holding rigdata captures made by
  ``rigdata simulate``), pairs of wide views, the centre phone's with the nearest and with the
  farthest other phone's (``--pairs 2``; up to 4), each as a two-view capture with the
  simulator's exact calibration, in the layout of ``bench real``'s (``p0_tele`` the first
  view, ``p0_wide`` the second);
* each built with ``rigdata build-gt`` (``--pipeline``, ``--set``; the MVS's distinctiveness
  and texture maps on), both views as references;
* every pixel with truth and an estimate is labelled right when its disparity error
  ``f B |1/z - 1/z_true|`` (MVS focal ``f``, baseline ``B``) is within 1 px;
* the model is fitted (logistic regression, ``two_view_confidence.fit``) on a sample of the
  ``--fit`` pixels, and both it and the square rule are scored on the ``--fit`` and the
  ``--test`` pairs: reliability (largest gap, ECE; :func:`rigdata.audit.reliability.reliability`),
  density at C >= 0.5 and bad-1 / bad-2 there.

Writes ``OUT/model.json`` (give it as ``confidence.two_view_model``; rigdata's built-in one,
``two_view_confidence.BUILTIN``, is the model this wrote on the tuning captures, see the
README), ``OUT/two_view.json`` with the figures, ``OUT/reliability.png``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path

import click
import numpy as np

from rigdata.bench.real import clear_pair_capture
from rigdata.options import pipeline_opt, set_opt

__all__ = ["bench_two_view", "pair_capture", "pair_samples"]

log = logging.getLogger(__name__)


def pair_capture(src: Path, a: str, b: str, dest: Path) -> dict:
    """Views ``a`` and ``b`` of the simulated capture ``src`` as a two-view capture in
    ``dest`` (``a`` as ``p0_tele``, ``b`` as ``p0_wide``) with the simulator's exact
    calibration (``dest/calibration.json``). The capture and its truth calibration are checked
    first (a clear error, never a traceback). Returns {"capture", "calibration", "truth":
    {new view id: truth depth path}, "baseline_m"}."""
    from rigdata.io.jsonio import read_json, write_json

    cap, calib = _checked(src)
    man = read_json(cap.manifest_path)
    truth = read_json(src / "truth" / "calibration.json")
    entries = {v["id"]: v for v in man["views"]}
    poses = {v: calib[v][1] for v in (a, b)}
    clear_pair_capture(dest)
    (dest / "images").mkdir(parents=True)
    new = {a: ("p0_tele", "tele"), b: ("p0_wide", "wide")}
    views, cviews = [], {}
    for old, (vid, camera) in new.items():
        img = dest / "images" / f"{vid}.png"
        try:
            os.link(cap.view(old).image, img)
        except OSError:
            shutil.copyfile(cap.view(old).image, img)
        e = {k: x for k, x in entries[old].items() if k != "dual_pixel"}
        views.append(e | {"id": vid, "phone": "p0", "camera": camera, "image": f"images/{vid}.png"})
        cviews[vid] = {
            "phone": "p0",
            "camera": camera,
            "intrinsics": truth["views"][old]["intrinsics"],
            "cam_from_world": poses[old].to_json(),
        }
    ident = {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]}
    tele_from_wide = (poses[a] @ poses[b].inverse()).to_json()
    rig = {"wide": ident, "tele": tele_from_wide}
    cid = f"{man['capture_id']}-pair-{a}-{b}"
    write_json(
        dest / "capture.json",
        {
            "schema_version": "1.0",
            "capture_id": cid,
            "views": views,
            "rig": {"center_phone": "p0", "phones": [{"id": "p0", "cam_from_rig": rig}]},
            "metadata": {"source": "rig", "device": f"views {a}, {b} of {man['capture_id']}"},
        },
    )
    write_json(
        dest / "calibration.json",
        {
            "schema_version": "1.0",
            "capture_id": cid,
            "source": "user",
            "views": cviews,
            "rig": {"cam_from_rig": {"p0": rig}},
        },
    )
    return {
        "capture": dest,
        "calibration": dest / "calibration.json",
        "truth": {new[v][0]: src / "truth" / "depth" / f"{v}.exr" for v in (a, b)},
        "baseline_m": float(np.linalg.norm(poses[a].center - poses[b].center)),
    }


def _checked(src: Path):
    """The simulated capture ``src`` and its truth calibration, both checked:
    (Capture, {view: (camera, cam_from_world)})."""
    from rigdata.io.calibration import load_calibration
    from rigdata.io.capture import load_capture
    from rigdata.io.layout import TruthLayout

    cap = load_capture(src)
    return cap, load_calibration(TruthLayout.of_capture(src).calibration, cap)


def _pairs(src: Path, n: int) -> list[tuple[str, str]]:
    """The centre phone's wide view with the wide views of the ``n`` other phones, nearest and
    farthest first alternately (by the truth's camera centres)."""
    cap, calib = _checked(src)
    ref = f"{cap.center_phone}_wide"
    if ref not in calib:
        from rigdata.errors import InputError

        raise InputError(f"the truth calibration has no {ref} (the centre phone's wide)", src)

    def c(v):
        return calib[v][1].center

    others = sorted(
        (v for v in calib if v.endswith("_wide") and v != ref),
        key=lambda v: np.linalg.norm(c(v) - c(ref)),
    )
    order = []
    while others and len(order) < n:
        order.append(others.pop(0))
        if others and len(order) < n:
            order.append(others.pop())
    return [(ref, o) for o in order]


def _depth_range(pair: dict) -> tuple[float, float]:
    """(near, far) m: the 0.5th and 99.5th percentiles of the pair's truth depth with bench
    real's margins (near / 1.15, far / 0.85)."""
    from rigdata.io.images import read_exr

    zs = [read_exr(p) for p in pair["truth"].values()]
    z = np.concatenate([x[x > 0] for x in zs])
    lo, hi = np.percentile(z, [0.5, 99.5])
    return float(lo / 1.15), float(hi / 0.85)


def pair_samples(work: Path, pair: dict) -> dict:
    """Every view of a built pair, over its pixels with truth: {view: {"feats" (N, F) the
    model's inputs, "err" (N,) disparity error px (inf = no estimate), "conf" (N,) the
    stage's C (the square rule), "known" (N,) bool an estimate}}."""
    from rigdata.audit.mvs import truth_at_mvs
    from rigdata.geometry import two_view_confidence as tvc
    from rigdata.io.images import read_exr
    from rigdata.io.jsonio import read_json
    from rigdata.io.layout import WorkLayout

    lay = WorkLayout(work)
    mvs_doc = read_json(lay.record("mvs"))
    mcfg = mvs_doc["config"]
    conf_cfg = read_json(lay.record("confidence"))["config"]
    cams = read_json(lay.mvs_cameras)
    spacing = (1 / mcfg["near_m"] - 1 / mcfg["far_m"]) / (mcfg["num_planes"] - 1)
    out = {}
    for v in mvs_doc["stats"]["views"]:
        d = read_exr(lay.depth(v))
        t = truth_at_mvs(read_exr(pair["truth"][v]), cams[v], d.shape)
        fx = cams[v]["params"][0]
        pre_p = lay.conf_preband(v)
        square = read_exr(pre_p) if pre_p.is_file() else read_exr(lay.conf(v))
        feats = tvc.features(
            np.sqrt(np.maximum(square, 0)),
            conf_cfg["sigma_px"],
            read_exr(lay.distinct(v)),
            read_exr(lay.texture(v)),
            d,
            spacing,
            max(1, conf_cfg["edge_band_px"]),
            conf_cfg["edge_jump_planes"],
            read_exr(lay.cost(v)),
        )
        valid = t > 0
        err = np.where(
            d > 0,
            fx * pair["baseline_m"] * np.abs(1 / np.where(d > 0, d, 1) - 1 / np.where(valid, t, 1)),
            np.inf,
        )
        out[v] = {
            "feats": feats[valid],
            "err": err[valid],
            "conf": read_exr(lay.conf(v))[valid],
            "known": (d > 0)[valid],
        }
    return out


def _score(conf: np.ndarray, err: np.ndarray, tol: float) -> dict:
    """Reliability, density at C >= 0.5 and bad-1 / bad-2 there, over pixels with truth
    (``err`` inf = no estimate)."""
    from rigdata.audit.reliability import reliability

    rel = reliability(conf, err, np.ones(conf.shape, bool), tol=tol, bins=10)
    m = conf >= 0.5
    e = err[m]
    return {
        "density_c05": float(m.mean()),
        "bad1_c05": float(np.mean(e > 1)) if e.size else float("nan"),
        "bad2_c05": float(np.mean(e > 2)) if e.size else float("nan"),
        "max_gap": rel["max_gap"],
        "ece": rel["ece"],
        "reliability": rel,
    }


def _captures(folders: tuple[Path, ...]) -> list[Path]:
    """The simulated captures (folders with capture.json and truth/) in or under ``folders``."""
    from rigdata.errors import InputError

    caps = []
    for f in folders:
        found = (
            [f]
            if (f / "capture.json").is_file()
            else sorted(
                p.parent for p in f.glob("**/capture.json") if (p.parent / "truth").is_dir()
            )
        )
        if not found:
            raise InputError("no simulated capture (capture.json with truth/) in or under it", f)
        caps += found
    return caps


def bench_two_view(
    out: Path,
    fit_dirs: tuple[Path, ...],
    test_dirs: tuple[Path, ...] = (),
    pipeline: Path | None = None,
    overrides: tuple[str, ...] = (),
    pairs: int = 2,
    samples: int = 50_000,
    seed: int = 0,
    echo=print,
) -> dict:
    """Build the pairs of ``fit_dirs``' and ``test_dirs``' captures into ``out``, fit the
    two-view model on the first, score it and the square rule on both."""
    from rigdata import config
    from rigdata.geometry import two_view_confidence as tvc
    from rigdata.io.atomic import claim_output_dir
    from rigdata.io.images import write_png
    from rigdata.io.jsonio import write_json
    from rigdata.io.ownership import check_name
    from rigdata.stages import build_gt
    from rigdata.viz.charts import reliability_chart

    out = Path(out)
    claim_output_dir(out, "bench-two-view", "the benchmark folder (bench two-view --out)")
    config.build(pipeline, ("mvs.distinctiveness=true", *overrides))  # bad settings: before work
    tol = 1.0
    rng = np.random.default_rng(seed)
    data: dict[str, list] = {"fit": [], "test": []}
    t0 = time.perf_counter()
    for split, dirs in (("fit", fit_dirs), ("test", test_dirs)):
        for cap in _captures(dirs):
            for a, b in _pairs(cap, pairs):
                # a folder of this benchmark's own, named from the capture: one plain name
                name = check_name(f"{cap.name}-{a}-{b}", "a pair's folder name")
                pair = pair_capture(cap, a, b, out / "pairs" / name / "capture")
                # an earlier run's work folder is reused where its stage records match (same
                # pair, same settings): rigdata's own cache, so that a refit is quick
                work = out / "pairs" / name / "work"
                # depth planes spanning the pair's truth with bench real's margins, so that a
                # plane step is a fraction of a pixel of disparity as on the real pair
                near, far = _depth_range(pair)
                cfgs = config.build(
                    pipeline,
                    (
                        "mvs.distinctiveness=true",
                        f"mvs.near_m={near:.4f}",
                        f"mvs.far_m={far:.4f}",
                        *overrides,
                        # the stage's own C stays the square rule with its band (the row it
                        # is scored as); the model is applied here, from the same inputs
                        "confidence.two_view_model=",
                    ),
                )
                build_gt.run(cfgs, pair["capture"], work, pair["calibration"], progress=False)
                for v, s in pair_samples(work, pair).items():
                    data[split].append((f"{name}/{v}", s))
                echo(f"two-view: {split} {name}: built ({time.perf_counter() - t0:.0f} s)")
    if not data["fit"]:
        from rigdata.errors import InputError

        raise InputError("no pair to fit on", out)
    X, y = [], []
    for _, s in data["fit"]:
        k = np.flatnonzero(s["known"])
        take = rng.choice(k, size=min(samples, k.size), replace=False) if k.size else k
        X.append(s["feats"][take])
        y.append(s["err"][take] <= tol)
    model = tvc.fit(np.concatenate(X), np.concatenate(y)) | {
        "tol_px": tol,
        "fitted_on": [n for n, _ in data["fit"]],
        "pipeline": str(pipeline) if pipeline else None,
        "overrides": list(overrides),
    }
    write_json(out / "model.json", model)
    res: dict = {"model": model, "splits": {}}
    charts = {}
    for split, rows in data.items():
        if not rows:
            continue
        err = np.concatenate([s["err"] for _, s in rows])
        square = np.concatenate([s["conf"] for _, s in rows])
        known = np.concatenate([s["known"] for _, s in rows])
        pred = tvc.predict(model, np.concatenate([s["feats"] for _, s in rows]), known)
        res["splits"][split] = {
            "pairs": len(rows) // 2,
            "pixels": int(err.size),
            "square_rule": _score(square, err, tol),
            "model": _score(pred, err, tol),
        }
        for rule, key in (("square rule", "square_rule"), ("model", "model")):
            r = res["splits"][split][key]
            charts[f"{split}: {rule}"] = r["reliability"]
            echo(
                f"two-view {split:4s} {rule:11s}: density at C>=0.5 {r['density_c05']:.3f}, "
                f"bad-1 {100 * r['bad1_c05']:.2f} %, bad-2 {100 * r['bad2_c05']:.2f} %, "
                f"reliability largest gap {100 * r['max_gap']:.1f} points, ECE "
                f"{100 * r['ece']:.1f}"
            )
    write_png(
        out / "reliability.png",
        reliability_chart(charts, "simulated pairs: reliability of C (1 px)"),
    )
    res["seconds"] = round(time.perf_counter() - t0, 1)
    (out / "two_view.json").write_text(json.dumps(res, indent=1))
    return res


@click.command("two-view")
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Folder for the pair captures, their work folders, model.json and two_view.json.",
)
@click.option(
    "--fit",
    "fit_dirs",
    multiple=True,
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="A simulated capture, or a folder of them, to fit the model on (repeatable).",
)
@click.option(
    "--test",
    "test_dirs",
    multiple=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Simulated captures to score the fitted model on, never fitted on (repeatable).",
)
@pipeline_opt
@set_opt
@click.option(
    "--pairs",
    default=2,
    show_default=True,
    type=click.IntRange(1, 4),
    help="Pairs per capture: the centre phone's wide with the nearest, the farthest, ... phone's.",
)
@click.option(
    "--samples",
    default=50_000,
    show_default=True,
    type=click.IntRange(1000, 10_000_000),
    help="Pixels sampled per view to fit on.",
)
def two_view_cmd(out, fit_dirs, test_dirs, pipeline, overrides, pairs, samples):
    """Fit the calibrated two-view confidence on simulated pairs and score it beside the square
    rule (see rigdata/bench/two_view.py); model.json is a confidence.two_view_model."""
    res = bench_two_view(
        out,
        tuple(fit_dirs),
        tuple(test_dirs),
        pipeline,
        tuple(overrides),
        pairs,
        samples,
        echo=lambda m: click.echo(m, err=True),
    )
    click.echo(json.dumps({k: v for k, v in res.items() if k != "model"} | {"model": "model.json"}))
