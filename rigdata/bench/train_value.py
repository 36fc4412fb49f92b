"""``rigdata bench train-value``: does rigdata's ground truth train a better model? (issue 28)

One command: simulate ``count`` captures, build them with ``rigdata run`` (the packed samples
carry the simulator's exact disparity too, ``pack.truth_labels``), split by capture (the pack's
hash split), then train the reference Du2Net on the same inputs with each label source
(:mod:`rigdata.train.labels`: ``rigdata``, ``sgbm``, ``truth``) and each ``--variants`` model on
rigdata's labels, over several training seeds, and evaluate every model on the test captures
against the exact truth (B.4 metrics, all and occluded pixels, plain and affine-fitted).

The protocol is the one a team would follow with each label source alone: every run trains on
random crops with per-view photometric jitter (:func:`rigdata.train.data.augment`), a cosine
learning rate with warm-up, is evaluated on the validation captures *against its own labels*
every ``eval_every`` steps, stops early when that stops improving, and its best model
(``best.pt``) is the one scored on the test captures against the exact truth. The
``du2net`` variant on rigdata's labels is the ``rigdata`` source's run (the same training):
it is not trained twice.

``OUT/`` (a folder the benchmark claims): ``captures/``, ``data/`` (the run: work folders,
shards, report), ``runs/<source-or-variant>-s<seed>/`` (each training run: checkpoint,
log.jsonl, loss.png, eval-test-truth.json), ``predictions/<run>/`` (per test sample the
predicted disparity and a picture: right image, ground truth, prediction), ``train-value.json``.
Everything already there is reused: a rerun after an interruption goes on where it stopped.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import click
import numpy as np

log = logging.getLogger(__name__)

SOURCES = ("rigdata", "sgbm", "truth")
VARIANTS = ("du2net", "dc-only", "rgb-refine")
#: the figures of the table (all pixels and occluded pixels, plain and affine-fitted; then the
#: MAE where rigdata's labels are confident and where they are not, :func:`label_regions`)
COLUMNS = (
    ("all", "mae"),
    ("all*", "mae"),
    ("all", "bad_2"),
    ("occ", "mae"),
    ("occ*", "mae"),
    ("labelled", "mae"),
    ("unlabelled", "mae"),
)
#: C_gt from which a pixel counts as labelled by rigdata in :func:`label_regions`
LABELLED_CONF = 0.5


def _captures(root: Path, preset: str, count: int, seed: int) -> list[Path]:
    from rigdata.sim import simulate as sim

    found = sorted(p for p in root.glob("*") if (p / "capture.json").is_file())
    if len(found) >= count:
        return found[:count]
    return sim.run(root, count=count, seed=seed, preset=preset, progress=False)


def _train_and_evaluate(name: str, shards: Path, out: Path, cfg, progress: bool) -> dict:
    """One training run (reused when finished, resumed when cut short) and the evaluation of
    its best model (the last one without ``eval_every``) on the test split against the exact
    truth."""
    from rigdata.errors import InputError
    from rigdata.io.jsonio import read_json
    from rigdata.io.shards import load_index
    from rigdata.train import evaluate as ev
    from rigdata.train import trainer
    from rigdata.train.checkpoint import load_checkpoint

    run = out / "runs" / name
    ck = run / "checkpoint.pt"
    if (run / "config.json").is_file():  # a run of earlier shards is never mixed in
        saved = read_json(run / "config.json")
        if saved.get("shards_digest") != load_index(shards)["source_digest"]:
            raise InputError(
                "this run was trained on other shards (the dataset changed since): give another "
                "--out, or remove this run folder",
                run,
            )
        # nor a run of another model (before these options every run had the paper's l1
        # cost and an undetached fit)
        was = saved.get("train") or {}
        for key, default in (("dc_cost", "l1"), ("detach_fit", False)):
            if was.get(key, default) != getattr(cfg, key):
                raise InputError(
                    f"this run's {key} is {was.get(key, default)}, not {getattr(cfg, key)} "
                    "(another model): give another --out, or remove this run folder",
                    run,
                )
    done = ck.is_file() and load_checkpoint(ck)["step"] >= cfg.steps
    t0 = time.perf_counter()
    if not done:  # an early-stopped run resumes into its stop at once
        trainer.run(cfg, shards, run, resume=ck.is_file(), progress=progress)
    secs = time.perf_counter() - t0
    best = run / "best.pt"
    use = best if cfg.eval_every and best.is_file() else ck
    steps_run = load_checkpoint(ck)["step"]
    best_step = load_checkpoint(use)["step"] if use != ck else steps_run
    res = ev.run(
        use,
        shards,
        "test",
        prediction_dir=out / "predictions" / name,
        out_json=run / "eval-test-truth.json",
        progress=False,
        against="truth",
    )
    return {
        "run": name,
        "train_seconds": round(secs, 1),
        "steps_run": steps_run,
        "best_step": best_step,
        "metrics": res["metrics"] | label_regions(shards, out / "predictions" / name),
    }


def _nanmean(v: list[float]) -> float:
    a = np.asarray(v, float)
    return float(a[np.isfinite(a)].mean()) if np.isfinite(a).any() else float("nan")


def label_regions(shards: Path, pred_dir: Path, split: str = "test") -> dict:
    """Where a model's test error lies: its predictions (``pred_dir/<key>.exr``, as ``rigdata
    evaluate --prediction-dir`` writes them) against the exact truth on the pixels rigdata's
    labels hold confidently (``labelled``: C_gt >= ``LABELLED_CONF``, where those labels are
    near exact, so a model's error there is its own, not its labels') and on the other pixels
    with truth (``unlabelled``); ``labelled_share`` the fraction of the truth's pixels
    labelled. Means over images: ``{"labelled": {"mae"}, "unlabelled": {"mae"},
    "labelled_share": float}`` (px; NaN where a region is empty)."""
    from rigdata.io.images import read_exr
    from rigdata.io.ownership import child
    from rigdata.train.data import loader
    from rigdata.train.metrics import weighted_metrics

    lab, unl, share = [], [], []
    truth = loader(shards, split, 1, 0, labels="truth")
    ours = loader(shards, split, 1, 0, labels="rigdata")
    for t, r in zip(truth, ours, strict=True):
        key = t["key"][0]
        gt, valid = t["disp"][0, 0].numpy(), t["conf"][0, 0].numpy() > 0
        conf = r["conf"][0, 0].numpy() >= LABELLED_CONF
        pred = read_exr(child(pred_dir, key, "the sample key", ".exr"))
        pred = pred[..., 0] if pred.ndim == 3 else pred
        if pred.shape != gt.shape:
            from rigdata.errors import InputError

            raise InputError(f"prediction {pred.shape} for a {gt.shape} sample {key}", pred_dir)
        lab.append(weighted_metrics(pred, gt, valid & conf)["mae"])
        unl.append(weighted_metrics(pred, gt, valid & ~conf)["mae"])
        share.append(float((valid & conf).sum() / max(valid.sum(), 1)))
    return {
        "labelled": {"mae": _nanmean(lab)},
        "unlabelled": {"mae": _nanmean(unl)},
        "labelled_share": float(np.mean(share)) if share else float("nan"),
    }


#: a training run's deadline with ``jobs`` > 1: this many seconds a step, plus
#: ``RUN_DEADLINE_BASE_S`` for its evaluations (a `small` CPU step takes 0.2-0.35 s)
RUN_DEADLINE_PER_STEP_S = 5.0
RUN_DEADLINE_BASE_S = 1800.0


def _echo_run(echo, r: dict) -> None:
    echo(
        f"{r['run']}: all MAE {r['metrics']['all']['mae']:.3f} px, occluded MAE "
        f"{r['metrics']['occ']['mae']:.3f} px (best of {r['steps_run']} steps at step "
        f"{r['best_step']}; {r['train_seconds']} s)"
    )


def _train_job(name: str, shards: Path, out: Path, cfg, threads: int) -> dict:
    """One run in a worker process of :func:`_run_all`, on ``threads`` native threads."""
    import torch

    torch.set_num_threads(threads)
    return _train_and_evaluate(name, shards, out, cfg, progress=False) | {"threads": threads}


def _run_all(plan: list, shards: Path, out: Path, jobs: int, progress: bool, echo) -> dict:
    """Every ``(name, config)`` of ``plan`` trained and tested (:func:`_train_and_evaluate`):
    one after the other in this process with ``jobs`` = 1; else ``jobs`` at once, each in a
    worker process of an embedded Dask cluster with the cores shared among them (two `small`
    runs on one core each took 0.32 and 0.39 s a step, one run on two 0.215 s: 1.2x the steps
    a second; the model's convolutions do not keep two threads busy). Every run writes only
    its own run and
    prediction folders, so they cannot collide. Returns ``{name: result}``."""
    from rigdata.errors import RigdataError

    if jobs <= 1 or len(plan) <= 1:
        res = {}
        for name, cfg in plan:
            res[name] = _train_and_evaluate(name, shards, out, cfg, progress)
            _echo_run(echo, res[name])
        return res
    from distributed import wait
    from tqdm import tqdm

    from rigdata.runner import local_cluster

    client, cluster, _, threads = local_cluster(min(jobs, len(plan)))
    res: dict = {}
    bar = tqdm(total=len(plan), desc="training runs", unit="run", disable=not progress)
    try:
        futs = {
            client.submit(_train_job, name, shards, out, cfg, threads, pure=False): name
            for name, cfg in plan
        }
        deadline = max(RUN_DEADLINE_BASE_S + RUN_DEADLINE_PER_STEP_S * c.steps for _, c in plan)
        pending = set(futs)
        while pending:  # no run finishing within one run's deadline: the cluster is stuck
            done, pending = wait(pending, timeout=deadline, return_when="FIRST_COMPLETED")
            if not done:
                raise RigdataError(
                    f"no training run finished within {deadline:.0f} s: stopped "
                    f"{', '.join(sorted(futs[f] for f in pending))} (a rerun resumes them)"
                )
            for f in done:
                try:
                    r = f.result()
                except RigdataError:
                    raise
                except Exception as e:  # a worker that died (memory) or a bug: name the run
                    raise RigdataError(
                        f"training run {futs[f]} failed: {type(e).__name__}: {e}"
                    ) from e
                res[futs[f]] = r
                _echo_run(echo, r)
                bar.update()
    finally:
        bar.close()
        client.close()
        cluster.close()
    return res


def constant_baseline(shards: Path, split: str = "test") -> dict:
    """The floor a trained model must beat: each test image predicted as one constant, the
    median of its own exact disparity (an oracle that knows the scene's depth scale and
    nothing else). Mean over images of the MAE on all pixels with truth and on the occluded
    ones (C_occ-weighted), px."""
    from rigdata.train.data import loader
    from rigdata.train.metrics import weighted_metrics

    alls, occs = [], []
    for b in loader(shards, split, 1, 0, labels="truth"):
        gt, c, occ = (b[k][0, 0].numpy() for k in ("disp", "conf", "occ"))
        if not (c > 0).any():
            continue
        pred = np.full_like(gt, float(np.median(gt[c > 0])))
        alls.append(weighted_metrics(pred, gt, c)["mae"])
        if occ.sum() > 0:
            occs.append(weighted_metrics(pred, gt, occ)["mae"])
    return {
        "all_mae": float(np.mean(alls)) if alls else None,
        "occ_mae": float(np.mean(occs)) if occs else None,
        "what": "each image one constant: the median of its exact disparity",
    }


def _table(rows: list[dict], group: str) -> dict:
    """Per group (label source or variant): mean and spread (min, max, std) over the seeds."""
    out: dict = {}
    for g in sorted({r[group] for r in rows}, key=lambda x: [*SOURCES, *VARIANTS].index(x)):
        sel = [r for r in rows if r[group] == g]
        out[g] = {"seeds": [r["seed"] for r in sel]}
        for w, m in COLUMNS:
            v = np.array([r["metrics"][w][m] for r in sel], float)
            v = v[np.isfinite(v)]
            out[g][f"{w}_{m}"] = (
                {
                    "mean": float(v.mean()),
                    "std": float(v.std()),
                    "min": float(v.min()),
                    "max": float(v.max()),
                }
                if len(v)
                else None
            )
    return out


def _format(table: dict, title: str) -> list[str]:
    head = "".join(
        f"{w + ' ' + m + (' %' if m.startswith('bad') else ' px'):>20s}" for w, m in COLUMNS
    )
    lines = [title, f"{'':12s}{head}"]
    for g, row in table.items():
        cells = ""
        for w, m in COLUMNS:
            c = row[f"{w}_{m}"]
            scale = 100 if m.startswith("bad") else 1
            txt = "-" if c is None else f"{scale * c['mean']:.3f} ± {scale * c['std']:.3f}"
            cells += f"{txt:>20s}"
        lines.append(f"{g:12s}{cells}")
    return lines


def bench_train_value(
    out: Path,
    preset: str = "small",
    count: int = 24,
    data_seed: int = 2800,
    steps: int = 1000,
    seeds: tuple[int, ...] = (0, 1, 2),
    sources: tuple[str, ...] = SOURCES,
    variants: tuple[str, ...] = (),
    pipeline: Path | None = None,
    calibration: str = "sfm",
    lr: float = 3e-4,
    workers: int = 1,
    test_fraction: float = 0.25,
    val_fraction: float = 0.125,
    crop: tuple[int, int] = (96, 128),
    photometric: bool = True,
    eval_every: int | None = None,
    patience: int = 6,
    dc_cost: str = "cosine",
    jobs: int = 1,
    progress: bool = True,
    echo=print,
) -> dict:
    """See the module docstring. ``calibration``: ``sfm`` (rigdata's whole pipeline) or
    ``truth`` (each capture's truth calibration: MVS and confidence alone). Returns the figures
    (also in ``OUT/train-value.json``). ``jobs``: training runs at once (:func:`_run_all`)."""
    from rigdata import runner
    from rigdata.errors import InputError
    from rigdata.io.atomic import claim_output_dir
    from rigdata.io.jsonio import write_json
    from rigdata.train import trainer
    from rigdata.train.labels import LabelSource

    for s in sources:
        if s not in set(LabelSource):
            raise InputError(f"--sources: unknown label source {s!r} (rigdata, sgbm, truth)")
    for v in variants:
        if v not in VARIANTS:
            raise InputError(f"--variants: unknown variant {v!r} ({', '.join(VARIANTS)})")
    if calibration not in ("sfm", "truth"):
        raise InputError(f"--calibration must be sfm or truth, not {calibration!r}")
    # every setting checked before any work
    every = max(1, steps // 10) if eval_every is None else eval_every
    with_val = val_fraction > 0 and every > 0
    base = trainer.TrainConfig(
        steps=steps,
        lr=lr,
        log_every=max(1, steps // 50),
        workers=0,
        lr_schedule="cosine",
        warmup_steps=min(100, steps // 20),
        crop_height=crop[0],
        crop_width=crop[1],
        photometric=photometric,
        eval_every=every if with_val else 0,
        eval_split="val",
        early_stop_patience=patience if with_val else 0,
        # the DC volume's range from the data: the paper's 0..128 px leaves 11 of 17
        # hypotheses beyond any `small` pixel (see rigdata/train/model.py)
        max_disparity_px=0,
        # the paper's l1 cost learns no stereo at this size (rigdata/train/model.py): cosine
        dc_cost=dc_cost,
        # and the DP fit does not steer the DC branch (rigdata/train/model.py)
        detach_fit=True,
    )
    out = Path(out)
    claim_output_dir(out, "bench-train-value", "the benchmark folder (bench train-value --out)")
    t0 = time.perf_counter()
    caps = _captures(out / "captures", preset, count, data_seed)
    overrides = (
        "pack.truth_labels=true",
        f"pack.test_fraction={test_fraction}",
        f"pack.val_fraction={val_fraction}",
    ) + (("sfm.calibration_file=truth/calibration.json",) if calibration == "truth" else ())
    from rigdata.io.layout import RunLayout
    from rigdata.io.shards import load_index

    shards = RunLayout(out / "data").shards
    if not (shards / "index.json").is_file():  # built once: a rerun never changes the dataset
        built = runner.run(
            pipeline,
            [out / "captures"],
            out / "data",
            workers,
            overrides=overrides,
            progress=progress,
        )
        if built.pack is None or not built.pack.samples:
            raise InputError("no capture could be built: nothing to train on", out / "data")
        shards = Path(built.pack.out)
    idx = load_index(shards)
    n_train, n_test = len(idx["split"]["train"]), len(idx["split"]["test"])
    n_val = len(idx["split"].get("val", ()))
    if not n_train or not n_test or (with_val and not n_val):
        raise InputError(
            f"the split has {n_train} train, {n_val} val and {n_test} test captures: need "
            "each (more --count, or other fractions)",
            shards,
        )
    build_s = time.perf_counter() - t0
    from dataclasses import replace

    floor = constant_baseline(shards)
    echo(
        f"floor: one constant per test image (its truth's median): all MAE "
        f"{floor['all_mae']:.3f} px, occluded MAE {floor['occ_mae'] or float('nan'):.3f} px"
    )

    rows, vrows = [], []
    groups = [(rows, "source", src, f"{src}-s", {"labels": src}) for src in sources] + [
        (vrows, "variant", v, f"variant-{v}-s", {"variant": v}) for v in variants
    ]
    plan = []  # (rows it goes to, group, value, seed, run name, config)
    for dest, group, value, prefix, kw in groups:
        for seed in seeds:
            name = f"{prefix}{seed}"
            if group == "variant" and value == "du2net":  # the rigdata source's own training
                name = f"rigdata-s{seed}"
            plan.append((dest, group, value, seed, name, replace(base, seed=seed, **kw)))
    # a variant's du2net run is the rigdata source's: trained once, by whichever comes first
    unique: dict = {}
    for p in plan:
        unique.setdefault(p[4], p[5])
    done = _run_all(list(unique.items()), shards, out, jobs, progress, echo)
    for dest, group, value, seed, name, _cfg in plan:
        dest.append(done[name] | {group: value, "seed": seed})
    res = {
        "preset": preset,
        "captures": len(caps),
        "built": idx["samples"],
        "train_captures": n_train,
        "val_captures": n_val,
        "test_captures": n_test,
        "protocol": {
            "crop": list(crop),
            "photometric": photometric,
            "lr_schedule": "cosine",
            "warmup_steps": base.warmup_steps,
            "eval_every": base.eval_every,
            "early_stop_patience": base.early_stop_patience,
            "max_disparity_px": "from the training split (its largest confident label + 10 %)",
            "dc_cost": dc_cost,
            "detach_fit": True,
            "validation": "the val captures against each run's own labels; the best model "
            "is tested",
            "jobs": jobs,
        },
        "data_seed": data_seed,
        "calibration": calibration,
        "pipeline": str(pipeline) if pipeline else None,
        "steps": steps,
        "lr": lr,
        "seeds": list(seeds),
        "evaluated_against": "the simulator's exact disparity of the test captures",
        "constant_floor": floor,
        "sources": _table(rows, "source") if rows else {},
        "variants": _table(vrows, "variant") if vrows else {},
        "runs": rows + vrows,
        "build_seconds": round(build_s, 1),
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    if rows:
        for line in _format(
            res["sources"],
            "label source (test captures, against the exact truth; mean ± std over seeds)",
        ):
            echo(line)
    if vrows:
        for line in _format(res["variants"], "variant (rigdata's labels)"):
            echo(line)
    echo(
        f"{len(caps)} captures ({n_train} train / {n_val} val / {n_test} test), "
        f"{res['wall_seconds']:.0f} s in all"
    )
    write_json(out / "train-value.json", res)
    return res


@click.command("train-value")
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Benchmark folder (captures/, data/, runs/, predictions/, train-value.json); reused.",
)
@click.option(
    "-p",
    "--preset",
    type=click.Choice(["paper", "small", "tiny"]),
    default="small",
    show_default=True,
)
@click.option(
    "--count",
    type=click.IntRange(2, 10_000),
    default=24,
    show_default=True,
    help="Simulated captures.",
)
@click.option("--data-seed", type=int, default=2800, show_default=True, help="Simulator seed.")
@click.option(
    "--steps",
    type=click.IntRange(1, 10_000_000),
    default=1000,
    show_default=True,
    help="Training steps per run.",
)
@click.option(
    "--seeds", default="0,1,2", show_default=True, help="Training seeds (comma-separated)."
)
@click.option(
    "--sources",
    default=",".join(SOURCES),
    show_default=True,
    help="Label sources to compare (comma-separated): rigdata, sgbm, truth.",
)
@click.option(
    "--variants",
    default="dc-only,rgb-refine",
    show_default=True,
    help="Also train these variants on rigdata's labels (comma-separated): "
    "du2net, dc-only, rgb-refine; '' = none.",
)
@click.option(
    "--calibration",
    type=click.Choice(["sfm", "truth"]),
    default="sfm",
    show_default=True,
    help="sfm: rigdata's whole pipeline; truth: each capture's truth calibration.",
)
@click.option("--lr", type=click.FloatRange(0, 1, min_open=True), default=3e-4, show_default=True)
@click.option(
    "--workers",
    type=click.IntRange(1, 64),
    default=2,
    show_default=True,
    help="Captures built at once.",
)
@click.option(
    "--crop",
    default="96x128",
    show_default=True,
    metavar="HxW",
    help="Random training crops of the rectified maps (multiples of 8; 0x0 = whole images).",
)
@click.option(
    "--augment/--no-augment",
    default=True,
    show_default=True,
    help="Per-view photometric jitter during training.",
)
@click.option(
    "--val-fraction",
    type=click.FloatRange(0, 1),
    default=0.125,
    show_default=True,
    help="Captures in the validation split (early stopping against each run's own labels; 0 = "
    "none: every run trains all --steps and its last model is tested).",
)
@click.option(
    "--eval-every",
    type=click.IntRange(0),
    default=None,
    help="Steps between validations (default: a tenth of --steps).",
)
@click.option(
    "--patience",
    type=click.IntRange(0),
    default=6,
    show_default=True,
    help="Validations without a lower MAE before a run stops (0 = never stop early). At the "
    "default 6 of 10 only a run stuck in its first 40 % stops: at 1000 steps the models are "
    "still learning, and three validation captures are noisy.",
)
@click.option(
    "--dc-cost",
    type=click.Choice(["cosine", "l1"]),
    default="cosine",
    show_default=True,
    help="The DC cost volume's matching cost: cosine (unit-length features) or the paper's l1, "
    'which learns no stereo at this size (README, "Training that learns stereo on a CPU").',
)
@click.option(
    "--jobs",
    type=click.IntRange(1, 64),
    default=2,
    show_default=True,
    help="Training runs at once, each in its own process with the cores shared among them "
    "(two single-threaded runs do more steps a second than one on two cores); 1 = one after "
    "the other in this process.",
)
@click.option(
    "--quick",
    is_flag=True,
    help="A minute's check of the whole command: 3 tiny captures, truth calibration, 2 steps, one seed.",
)
@click.option(
    "--pipeline",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Pipeline TOML for the build (default pipelines/fast.toml's settings).",
)
@click.pass_obj
def train_value_cmd(
    obj,
    out,
    preset,
    count,
    data_seed,
    steps,
    seeds,
    sources,
    variants,
    calibration,
    lr,
    workers,
    crop,
    augment,
    val_fraction,
    eval_every,
    patience,
    dc_cost,
    jobs,
    quick,
    pipeline,
):
    """Models trained on rigdata's labels, on SGBM pseudo-labels and on the exact truth (and
    the variants), evaluated on held-out captures against the exact truth; the last line is a
    JSON object with the figures. See rigdata/bench/train_value.py."""
    try:
        seed_list = tuple(int(x) for x in seeds.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(
            f"not a comma-separated list of integers: {seeds!r}", param_hint="--seeds"
        ) from None
    from rigdata.options import parse_crop

    crop_hw = (0, 0) if crop.strip() in ("0", "0x0") else parse_crop(crop)
    if pipeline is None:
        pipeline = Path(__file__).resolve().parents[2] / "pipelines" / "fast.toml"
        pipeline = pipeline if pipeline.is_file() else None
    kw = dict(
        preset=preset,
        count=count,
        data_seed=data_seed,
        steps=steps,
        seeds=seed_list,
        sources=tuple(s.strip() for s in sources.split(",") if s.strip()),
        variants=tuple(v.strip() for v in variants.split(",") if v.strip()),
        pipeline=pipeline,
        calibration=calibration,
        lr=lr,
        workers=workers,
        crop=crop_hw,
        photometric=augment,
        val_fraction=val_fraction,
        eval_every=eval_every,
        patience=patience,
        dc_cost=dc_cost,
        jobs=jobs,
    )
    if quick:  # no validation split: 3 captures make 2 train / 1 test
        kw |= dict(
            preset="tiny",
            count=3,
            steps=2,
            seeds=(0,),
            calibration="truth",
            test_fraction=0.34,
            val_fraction=0.0,
            crop=(32, 48),
        )
        kw["data_seed"] = 32  # 2 train / 1 test at 0.34
    res = bench_train_value(
        out, progress=obj["progress"], echo=lambda m: click.echo(m, err=True), **kw
    )
    click.echo(json.dumps(res))
