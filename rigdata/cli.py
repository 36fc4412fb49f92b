"""The ``rigdata`` command line. Thin wrappers: every command calls a stage's ``run``."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from rigdata import __version__
from rigdata.errors import RigdataError
from rigdata.io.layout import ShardsLayout, WorkLayout

log = logging.getLogger("rigdata")


class _Group(click.Group):
    """Turns rigdata errors into a clear message and exit code, never a traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except RigdataError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(e.exit_code)
        except OSError as e:  # the environment (disk full, read-only, permissions): not a bug
            from rigdata.io.atomic import describe_os_error

            why = describe_os_error(e)
            if why is None:
                if ctx.obj and ctx.obj.get("debug"):
                    raise
                click.echo(
                    f"internal error: {type(e).__name__}: {e} (rerun with --debug for a traceback)",
                    err=True,
                )
                sys.exit(1)
            click.echo(f"error: {why}", err=True)
            sys.exit(2)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, SystemExit):
            raise
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            sys.exit(130)
        except Exception as e:  # a bug, not bad input: still no traceback unless asked
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(
                f"internal error: {type(e).__name__}: {e} (rerun with --debug for a traceback)",
                err=True,
            )
            sys.exit(1)


@click.group(
    cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}
)
@click.version_option(__version__, prog_name="rigdata")
@click.option("-v", "--verbose", count=True, help="Debug logging (-vv: Dask's own messages too).")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors; no progress bars.")
@click.option("--debug", is_flag=True, help="Show tracebacks of internal errors.")
@click.pass_context
def main(ctx: click.Context, verbose: int, quiet: bool, debug: bool) -> None:
    """rigdata: ground-truth depth datasets from five-phone rig captures (the Du²Net pipeline).

    \b
    Stages:  simulate -> validate -> sfm -> build-gt -> rectify -> occlusion -> pack -> verify
             -> train-reference -> evaluate;  `run` does validate..pack for many captures on Dask
    Conventions: OpenCV camera frame (x right, y down, z forward), poses cam_from_world,
    metres, quaternions (w, x, y, z), pixel centres at integer coordinates, z-depth.
    """
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    logging.getLogger().setLevel(
        level
    )  # also when a handler was installed before (an embedding program)
    for noisy in ("distributed", "dask", "tornado", "bokeh"):  # Dask's chatter only with -vv
        logging.getLogger(noisy).setLevel(logging.DEBUG if verbose >= 2 else logging.ERROR)
    ctx.obj = {"debug": debug, "progress": not quiet and sys.stderr.isatty()}


@main.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--count",
    "-n",
    default=1,
    show_default=True,
    type=click.IntRange(1),
    help="Captures to render.",
)
@click.option(
    "--seed",
    "-s",
    default=0,
    show_default=True,
    type=int,
    help="Base seed; capture i uses (seed, i).",
)
@click.option(
    "--preset",
    "-p",
    default="small",
    show_default=True,
    type=click.Choice(["paper", "small", "tiny"]),
    help="paper: 1344x1008 views, 1250x1000 DP (W x H); small: 448x336; tiny: 160x120.",
)
@click.option(
    "--textures",
    default="noise",
    show_default=True,
    type=click.Choice(["noise", "natural"]),
    help="noise: procedural tiles; natural: photographs (opencv-doc's sample data) in their place. "
    "Both keep the flat, stripe and repeated surfaces.",
)
@click.option(
    "--distortion",
    default="none",
    show_default=True,
    type=click.Choice(["none", "phone"]),
    help="phone: every camera behind a lens with radial distortion (COLMAP RADIAL k1, k2) of the "
    "order of phone lenses, different per camera; truth/calibration.json carries it, the "
    "manifest's prior intrinsics a factory-calibration estimate of it. Same geometry and scene.",
)
@click.pass_obj
def simulate(
    obj, out: Path, count: int, seed: int, preset: str, textures: str, distortion: str
) -> None:
    """Render synthetic rig captures with exact truth into OUT/<capture_id>/.

    Each capture is a directory exactly as a rig writes it (capture.json, images/, dp/) plus
    truth/ (per-view z-depth EXR, calibration.json, optics.json, preview.png) that no
    pipeline stage reads. The same seed gives byte-identical output.
    """
    from rigdata.sim import simulate as sim

    for p in sim.run(
        out,
        count=count,
        seed=seed,
        preset=preset,
        progress=obj["progress"],
        textures=textures,
        distortion=distortion,
    ):
        click.echo(str(p))


@main.command()
@click.argument("captures", nargs=-1, required=True, type=click.Path(path_type=Path))
def validate(captures: tuple[Path, ...]) -> None:
    """Check CAPTURE directories against the capture contract (schemas/capture.schema.json).

    Lists every problem (the file and what is wrong). Exit 0 when all are valid, 2 otherwise.
    """
    from rigdata.stages import validate as stage

    bad = 0
    for c in captures:
        rep = stage.run(c)
        for p in rep.problems:
            click.echo(str(p), err=True)
        if rep.ok:
            n = len(rep.capture.views)
            click.echo(f"ok: {c} ({rep.capture.capture_id}, {n} views)")
        else:
            bad += 1
            click.echo(f"invalid: {c} ({len(rep.errors) or 1} problem(s))", err=True)
    if bad:
        sys.exit(2)


_pipeline_opt = click.option(
    "--pipeline",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Pipeline TOML (e.g. pipelines/du2net.toml); defaults in code otherwise.",
)
_set_opt = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="STAGE.KEY=VALUE",
    help="Override a pipeline value, e.g. --set sfm.attempts=2 (repeatable).",
)


def _capture_work_opts(fn):
    """CAPTURE, -o WORK, --calibration, --force, --pipeline, --set: shared by sfm and build-gt."""
    for deco in reversed(
        [
            click.argument("capture", type=click.Path(path_type=Path)),
            click.option(
                "-o",
                "--out",
                "work",
                required=True,
                type=click.Path(file_okay=False, path_type=Path),
                help="Work directory (one per capture); each stage writes WORK/<stage>/.",
            ),
            click.option(
                "--calibration",
                type=click.Path(exists=True, path_type=Path),
                default=None,
                help="A rig calibrated beforehand, which skips SfM: a calibration.json "
                "(schemas/calibration.schema.json) or a COLMAP sparse model folder (cameras/images "
                ".bin or .txt; images matched to views by name, scaled metric by the manifest's "
                "prior cam_from_rig).",
            ),
            click.option(
                "--force",
                is_flag=True,
                help="Redo stages even if their records match config and inputs.",
            ),
            _pipeline_opt,
            _set_opt,
        ]
    ):
        fn = deco(fn)
    return fn


@main.command()
@_capture_work_opts
def sfm(
    capture: Path, work: Path, calibration: Path | None, force: bool, pipeline, overrides
) -> None:
    """Metric rig poses and intrinsics for CAPTURE with pycolmap (SIFT, exhaustive matching,
    incremental mapping with each phone as a two-sensor rig).

    Writes WORK/sfm/: model/ (COLMAP), calibration.json, preview.png, stage.json. Exit 2 when SfM
    registers too few views, falls apart or finds degenerate poses; nothing is written then.
    """
    from rigdata import config
    from rigdata.stages import sfm as stage

    cfg = config.build(pipeline, overrides)["sfm"]
    r = stage.run(cfg, capture, work, calibration=calibration, force=force)
    st = r.stats
    err = st.get("mean_reprojection_error_px")
    click.echo(
        f"sfm: {st.get('registered_views')}/{st.get('views')} views registered"
        + (
            f", mean reprojection error {err:.3f} px, {st.get('num_tracks')} tracks"
            if err is not None
            else ""
        )
        + (" (reused)" if r.reused else "")
    )
    click.echo(str(r.calibration))


@main.command("build-gt")
@_capture_work_opts
@click.pass_obj
def build_gt(obj, capture: Path, work: Path, calibration, force: bool, pipeline, overrides) -> None:
    """Ground truth for every view of CAPTURE: sfm -> plane-sweep MVS -> multi-view confidence.

    \b
    WORK/sfm/         COLMAP model, calibration.json
    WORK/mvs/         depth_<view>.exr (metres, z-depth, 0 = unknown) at the MVS size
    WORK/confidence/  conf_<view>.exr (0..1)
    Each stage folder has stage.json and preview.png. A rerun skips stages whose config
    and inputs are unchanged. Paper settings: --pipeline pipelines/du2net.toml.
    """
    from rigdata import config
    from rigdata.stages import build_gt as stage

    cfgs = config.build(pipeline, overrides)
    r = stage.run(
        cfgs, capture, work, calibration=calibration, force=force, progress=obj["progress"]
    )
    cov = r.confidence.stats.get("mean_coverage_0.5")
    click.echo(
        f"build-gt: {len(r.mvs.depth)} depth maps, mean coverage (conf >= 0.5) {cov:.1%}; "
        + ", ".join(f"{k} {v:.1f} s" for k, v in r.seconds.items())
    )
    click.echo(str(Path(work)))


_work_arg = click.argument("work", type=click.Path(file_okay=False, path_type=Path))
_force_opt = click.option(
    "--force", is_flag=True, help="Redo the stage even if its record matches config and inputs."
)


@main.command()
@_work_arg
@click.option(
    "--capture",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The capture directory (default: the one WORK/sfm/stage.json names).",
)
@_force_opt
@_pipeline_opt
@_set_opt
def rectify(work: Path, capture: Path | None, force: bool, pipeline, overrides) -> None:
    """Fusiello rectification of the centre phone's tele (left) / wide (right) pair of WORK.

    \b
    WORK/rectify/    left.png right.png, disp_left/right.exr (positive px:
                     x_left = x_right + disp_right), conf_left/right.exr,
                     warp_left/right.exr (W_l, W_r: source pixel of each rectified pixel),
                     warp_right_dp.exr (W_r in the dual-pixel images' grid),
                     dp_a.png dp_b.png (the dual-pixel pair, not warped),
                     rectification.json, preview.png, stage.json
    Needs build-gt's outputs. Paper settings: --pipeline pipelines/du2net.toml (560x448 crop).
    """
    from rigdata import config
    from rigdata.stages import rectify as stage

    r = stage.run(config.build(pipeline, overrides)["rectify"], work, capture, force=force)
    st = r.stats
    click.echo(
        f"rectify: {st['size'][0]}x{st['size'][1]}, f {st['focal_px']:.1f} px, baseline "
        f"{1000 * st['baseline_m']:.2f} mm, disparity {st['disparity_px'][0]:.1f}..{st['disparity_px'][1]:.1f} px"
        + (" (reused)" if r.reused else "")
    )
    click.echo(str(r.dir))


@main.command("occlusion")
@_work_arg
@_force_opt
@_pipeline_opt
@_set_opt
def occlusion_mask(work: Path, force: bool, pipeline, overrides) -> None:
    """Occlusion confidence C_occ of both rectified views (supplement B.2, Delta = occlusion.delta_px).

    Writes WORK/occlusion/occ_left.exr, occ_right.exr, preview.png, stage.json. Needs rectify.
    `rigdata occlusion-mask` is the same command (its name in the paper's pipeline).
    """
    from rigdata import config
    from rigdata.stages import occlusion as stage

    r = stage.run(config.build(pipeline, overrides)["occlusion"], work, force=force)
    click.echo(
        f"occlusion: C_occ > 0 on {r.stats['occluded_fraction_left']:.2%} of the left view, "
        f"{r.stats['occluded_fraction_right']:.2%} of the right view"
        + (" (reused)" if r.reused else "")
    )
    click.echo(str(WorkLayout(work).stage("occlusion")))


main.add_command(occlusion_mask, "occlusion-mask")  # the documented alias


@main.command()
@click.argument("works", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    "shards",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Shard folder to write (replaced atomically).",
)
@click.option(
    "--shard-size",
    "shard_size_mb",
    type=float,
    default=None,
    help="Shard size cap in MB (default 512).",
)
@click.option(
    "--test-fraction",
    type=float,
    default=None,
    help="Fraction of captures in the test split (default 0.25).",
)
@_force_opt
@_pipeline_opt
@_set_opt
@click.pass_obj
def pack(
    obj, works, shards: Path, shard_size_mb, test_fraction, force: bool, pipeline, overrides
) -> None:
    """WebDataset tar shards of finished work folders (WORKS: work folders or folders of them).

    One sample per capture (key = capture id): rectified left/right PNG, the dual-pixel pair
    (16-bit PNG, unwarped), disp/conf/occ left/right and W_l, W_r, W_r in dual-pixel coords
    (.npy float32), meta.json. Reproducible bytes; deterministic train/test split by hash of
    the capture id; SHARDS/index.json (schemas/shard-index.schema.json) written last.
    """
    import dataclasses

    from rigdata import config
    from rigdata.stages import pack as stage

    cfg = config.build(pipeline, overrides)["pack"]
    repl = {
        k: v
        for k, v in (("shard_size_mb", shard_size_mb), ("test_fraction", test_fraction))
        if v is not None
    }
    cfg = dataclasses.replace(cfg, **repl)
    r = stage.run(cfg, list(works), shards, force=force, progress=obj["progress"])
    rate = r.bytes / 1e6 / r.seconds if r.seconds else float("nan")
    click.echo(
        f"pack: {r.samples} samples in {len(r.shards)} shards, {r.bytes / 1e6:.1f} MB"
        + (" (reused: sources unchanged)" if r.reused else f", {r.seconds:.2f} s, {rate:.0f} MB/s")
    )
    for s in r.skipped:
        click.echo(f"skipped {s['work']}: {s['reason']}")
    click.echo(str(r.index))


@main.command()
@click.argument("shards", type=click.Path(path_type=Path))
@click.pass_obj
def verify(obj, shards: Path) -> None:
    """Re-hash every shard of SHARDS against index.json and decode every sample. Exit 2 on any problem."""
    from rigdata.stages import pack as stage

    problems = stage.verify(shards, progress=obj["progress"])
    for p in problems:
        click.echo(f"error: {p}", err=True)
    if problems:
        click.echo(f"verify: {len(problems)} problem(s) in {shards}", err=True)
        sys.exit(2)
    from rigdata.io.jsonio import read_json

    idx = read_json(ShardsLayout(shards).index)
    click.echo(
        f"verify: ok, {len(idx['shards'])} shards, {idx['samples']} samples, all checksums match"
    )


@main.command("run")
@click.argument(
    "captures",
    nargs=-1,
    required=True,
    type=click.Path(path_type=Path),
    metavar="[PIPELINE.toml] CAPTURES...",
)
@_pipeline_opt
@click.option(
    "-o",
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Output folder: work/<capture>/, shards/, report.html, report.json.",
)
@click.option(
    "--workers",
    type=click.IntRange(1),
    default=None,
    help="Worker processes of the embedded LocalCluster (default: one per core).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDR",
    help="Join an existing Dask cluster (tcp://host:port) instead of starting one.",
)
@click.option(
    "--connect-timeout",
    type=float,
    default=30.0,
    show_default=True,
    metavar="SECONDS",
    help="Deadline for reaching --scheduler; a peer that does not answer as Dask does fails within it.",
)
@click.option(
    "--worker-timeout",
    type=click.FloatRange(1, 3600),
    default=60.0,
    show_default=True,
    metavar="SECONDS",
    help="With --scheduler: the cluster must have a worker within this, and a cluster left "
    "without workers this long fails the captures still pending.",
)
@click.option(
    "--stall-timeout",
    type=click.FloatRange(10, 7 * 86400),
    default=3600.0,
    show_default=True,
    metavar="SECONDS",
    help="Captures still pending when none has finished for this long are failed (a stuck cluster).",
)
@click.option(
    "--native-threads",
    type=click.IntRange(0),
    default=0,
    help="Native threads (numba, OpenCV) per worker; 0 = cores / workers.",
)
@click.option("--no-pack", is_flag=True, help="Stop after occlusion (no shards).")
@_set_opt
@click.pass_obj
def run_cmd(
    obj,
    captures,
    pipeline: Path | None,
    out: Path,
    workers,
    scheduler,
    connect_timeout,
    worker_timeout,
    stall_timeout,
    native_threads,
    no_pack,
    overrides,
) -> None:
    """Every stage for many CAPTURES (capture folders, or folders holding them), on Dask, then pack.

    The pipeline is --pipeline P.toml, as for every other command (the older form, a .toml
    file as the first argument, still works).

    Resumable: a rerun (also after kill -9) recomputes nothing that had finished. A failing
    capture never stops the others; the summary lists each failure and the exit code is 2
    when any capture failed. A second run on the same OUT is refused while one is running.
    """
    from rigdata import runner

    captures = list(captures)
    if captures and captures[0].suffix == ".toml" and captures[0].is_file():  # the positional alias
        if pipeline is not None:
            raise click.UsageError(
                "give the pipeline once: --pipeline P.toml or as the first argument"
            )
        pipeline = captures.pop(0)
    if not captures:
        raise click.UsageError("no CAPTURES given")
    r = runner.run(
        pipeline,
        captures,
        out,
        workers=workers,
        scheduler=scheduler,
        connect_timeout=connect_timeout,
        worker_timeout=worker_timeout,
        stall_timeout=stall_timeout,
        overrides=tuple(overrides),
        native_threads=native_threads,
        progress=obj["progress"],
        pack=not no_pack,
    )
    c = r.counts()
    click.echo(
        f"run: {len(r.outcomes)} captures: {c['done']} done, {c['skipped']} skipped (already done), "
        f"{c['failed']} failed; {r.seconds:.1f} s"
    )
    for o in r.failed:
        click.echo(f"failed {o.capture_id}: {o.reason}")
    if r.pack is not None:
        click.echo(
            f"shards: {r.pack.out} ({r.pack.samples} samples{', reused' if r.pack.reused else ''})"
        )
        for sk in r.pack.skipped:
            click.echo(f"not packed {sk['work']}: {sk['reason']}")
    if r.pack_error:
        click.echo(f"packing failed: {r.pack_error}", err=True)
    click.echo(f"report: {r.report}")
    if r.failed or r.pack_error:
        sys.exit(2)


@main.command("train-reference")
@click.argument("shards", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--out",
    "run_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Run folder: config.json, checkpoint.pt, log.jsonl, loss.png.",
)
@click.option(
    "--steps", type=click.IntRange(1), default=None, help="Training steps (paper: 2,000,000)."
)
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda (cuda:N).")
@click.option(
    "--variant",
    type=click.Choice(["du2net", "dc-only", "rgb-refine"]),
    default="du2net",
    show_default=True,
    help="du2net; dc-only (DC volume only, StereoNet-like); rgb-refine (refinement with RGB only).",
)
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly where it stopped.")
@click.option(
    "--lr", type=float, default=None, help="Learning rate (paper: 3e-5, /10 at 75% of the steps)."
)
@click.option("--batch-size", type=click.IntRange(1), default=None, help="Batch size (paper: 1).")
@click.option(
    "--workers",
    type=click.IntRange(0),
    default=None,
    help="DataLoader worker processes (default 1).",
)
@click.option(
    "--checkpoint-every",
    type=click.IntRange(1),
    default=None,
    help="Steps between checkpoints (default 500).",
)
@click.option(
    "--log-every",
    type=click.IntRange(1),
    default=None,
    help="Steps between log lines (default 10).",
)
@click.option("--seed", type=int, default=None)
@click.option(
    "--eval-every",
    type=click.IntRange(0),
    default=None,
    metavar="N",
    help="Evaluate on the test split every N steps (and at the end) into RUN/eval.jsonl; 0 = never (default).",
)
@click.option(
    "--grad-clip",
    type=click.FloatRange(0),
    default=None,
    metavar="NORM",
    help="Clip the gradients' total L2 norm to NORM; 0 = no clipping.  [default: 10]",
)
@click.pass_obj
def train_reference(
    obj,
    shards,
    run_dir,
    steps,
    device,
    variant,
    resume,
    lr,
    batch_size,
    workers,
    checkpoint_every,
    log_every,
    seed,
    eval_every,
    grad_clip,
) -> None:
    """Train the bundled Du²Net reference model on rigdata SHARDS (the train split).

    Reads the shards through index.json (checksums verified), webdataset feeding a DataLoader.
    Adam, lr 3e-5 dropping to 3e-6 at 75% of the steps, batch 1, weighted Huber loss on the
    four outputs (lambda_DC = 10), gradients clipped (--grad-clip). With --eval-every N the
    test split is evaluated every N steps (RUN/eval.jsonl). Checkpoints are atomic; --resume
    continues exactly.
    """
    from rigdata.train import trainer

    cfg = trainer.with_overrides(
        trainer.TrainConfig(),
        steps=steps,
        device=device,
        variant=variant,
        lr=lr,
        batch_size=batch_size,
        workers=workers,
        checkpoint_every=checkpoint_every,
        log_every=log_every,
        seed=seed,
        eval_every=eval_every,
        grad_clip_norm=grad_clip,
    )
    if resume and steps is None:
        from rigdata.train.trainer import load_checkpoint

        ck = load_checkpoint(run_dir / "checkpoint.pt", device)
        cfg = trainer.with_overrides(
            cfg, **{k: ck["config"][k] for k in ("steps", "lr", "batch_size", "seed")}
        )
    r = trainer.run(cfg, shards, run_dir, resume=resume, progress=obj["progress"])
    last = r.losses[-1] if r.losses else {}
    click.echo(
        f"train-reference: {cfg.variant} at step {r.step}/{cfg.steps}, loss {last.get('total', float('nan')):.4f} "
        f"(ref {last.get('ref', float('nan')):.4f}), {r.seconds:.1f} s"
    )
    click.echo(str(run_dir / "checkpoint.pt"))


@main.command()
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.argument("shards", type=click.Path(file_okay=False, path_type=Path))
@click.option("--split", default="test", show_default=True, type=click.Choice(["train", "test"]))
@click.option("--device", default="cpu", show_default=True)
@click.option(
    "--prediction-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Save each predicted disparity (EXR) and a preview (PNG) here.",
)
@click.option(
    "--out",
    "out_json",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="JSON file for the results (default: next to the checkpoint, eval-<split>.json).",
)
@click.pass_obj
def evaluate(obj, checkpoint, shards, split, device, prediction_dir, out_json) -> None:
    """MAE, RMSE, bad-1.25/2/3 of a checkpoint on a split, weighted by C_gt (all pixels) and
    C_occ (occluded pixels), plain and affine-fitted ("*"), in the paper's table layout."""
    from rigdata.train import evaluate as ev

    out_json = out_json or checkpoint.parent / f"eval-{split}.json"
    res = ev.run(
        checkpoint, shards, split, device, prediction_dir, out_json, progress=obj["progress"]
    )
    click.echo(ev.format_table([res]))
    click.echo(f"written: {out_json}")


@main.command()
@click.argument("work", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--truth",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="The simulated capture's truth/ folder.",
)
def audit(work: Path, truth: Path) -> None:
    """Compare every finished stage in WORK with the simulator's exact truth.

    Prints one table and writes WORK/audit.json.
    """
    from rigdata.stages import audit as stage

    rep = stage.run(work, truth)
    click.echo(stage.format_table(rep))
    click.echo(f"written: {work / 'audit.json'}")


@main.command(
    add_help_option=False,
    context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
)
@click.argument("args", nargs=-1, type=click.UNPROCESSED)
def bench(args) -> None:
    """Benchmarks: mvs | sfm | gt | real | run | pack | train (same as `python -m rigdata.bench ...`);
    `rigdata bench SUB --help` lists each one's options.

    The last line printed is a JSON object with the figures.
    """
    from rigdata import bench as b

    b.main(list(args))


if __name__ == "__main__":  # pragma: no cover
    main()
