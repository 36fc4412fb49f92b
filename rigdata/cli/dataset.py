"""Many captures into a dataset: ``rigdata run``, ``pack``, ``verify``."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rigdata.io.layout import ShardsLayout
from rigdata.options import force_opt, out_dir_opt, pipeline_opt, set_opt


@click.command()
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
@click.option(
    "--val-fraction",
    type=float,
    default=None,
    help="Fraction of captures in a validation split, 'val' (default 0: none), for early "
    "stopping (train-reference --eval-split val).",
)
@force_opt
@pipeline_opt
@set_opt
@click.pass_obj
def pack(
    obj,
    works,
    shards: Path,
    shard_size_mb,
    test_fraction,
    val_fraction,
    force: bool,
    pipeline,
    overrides,
) -> None:
    """WebDataset tar shards of finished work folders (WORKS: work folders or folders of them).

    One sample per capture (key = capture id): rectified left/right PNG, the dual-pixel pair
    (16-bit PNG, unwarped), disp/conf/occ left/right and W_l, W_r, W_r in dual-pixel coords
    (.npy float32), meta.json. Reproducible bytes; deterministic train/val/test split by hash
    of the capture id; SHARDS/index.json (schemas/shard-index.schema.json) written last.
    """
    import dataclasses

    from rigdata import config
    from rigdata.stages import pack as stage

    cfg = config.build(pipeline, overrides)["pack"]
    repl = {
        k: v
        for k, v in (
            ("shard_size_mb", shard_size_mb),
            ("test_fraction", test_fraction),
            ("val_fraction", val_fraction),
        )
        if v is not None
    }
    cfg = dataclasses.replace(cfg, **repl)  # re-checks the ranges (test + val at most 1)
    r = stage.run(cfg, list(works), shards, force=force, progress=obj["progress"])
    rate = r.bytes / 1e6 / r.seconds if r.seconds else float("nan")
    click.echo(
        f"pack: {r.samples} samples in {len(r.shards)} shards, {r.bytes / 1e6:.1f} MB"
        + (" (reused: sources unchanged)" if r.reused else f", {r.seconds:.2f} s, {rate:.0f} MB/s")
    )
    for s in r.skipped:
        click.echo(f"skipped {s['work']}: {s['reason']}")
    click.echo(str(r.index))


@click.command()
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


@click.command("run")
@click.argument(
    "captures",
    nargs=-1,
    required=True,
    type=click.Path(path_type=Path),
    metavar="[PIPELINE.toml] CAPTURES...",
)
@pipeline_opt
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
@set_opt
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


@click.command("export")
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["middlebury", "eth3d", "kitti", "depth-png"]),
    help="middlebury: im0/im1.png, disp0/disp1.pfm (unknown = inf), conf0.pfm, calib.txt; eth3d: "
    "im0/im1.png, disp0GT.pfm, mask0nocc.png, calib.txt; kitti: image_2/, image_3/, disp_occ_0/ "
    "(uint16 disparity x 256, 0 = unknown); depth-png: every view's depth (uint16 mm) and "
    "confidence (uint8) with the cameras as a COLMAP text model (work folders only).",
)
@out_dir_opt("Export folder (new, empty, or an earlier export).")
@click.option(
    "--min-confidence",
    default=0.5,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Pixels with a lower confidence are exported as unknown.",
)
@click.pass_obj
def export(obj, sources, fmt, out, min_confidence) -> None:
    """The ground truth of SOURCES (work folders, folders of them, or one shard folder) in a
    format other tools read, in the layout of the public dataset (see rigdata/export.py).

    Only pixels with confidence >= --min-confidence count as known. What each format loses:
    KITTI quantises disparity to 1/256 px; depth PNG to 1 mm and at most 65.535 m.
    """
    from rigdata import export as ex

    r = ex.run(list(sources), fmt, out, min_confidence, progress=obj["progress"])
    click.echo(f"export: {r['samples']} samples as {fmt} in {out}")
