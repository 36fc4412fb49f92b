"""``rigdata simulate`` and ``rigdata validate``: captures in, checked."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rigdata.options import preset_opt


@click.command()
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
@preset_opt("small")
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


@click.command()
@click.argument("captures", nargs=-1, required=True, type=click.Path(path_type=Path))
def validate(captures: tuple[Path, ...]) -> None:
    """Check CAPTURE directories against the capture contract (schemas/capture.schema.json).

    Lists every problem (the file and what is wrong). Exit 0 when all are valid, 2 otherwise.
    """
    from rigdata.io.capture import validate as check

    bad = 0
    for c in captures:
        rep = check(c)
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
