"""``rigdata simulate`` and ``rigdata validate``: captures in, checked."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from rigdata.options import out_dir_opt, preset_opt


@click.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--count",
    "-n",
    default=1,
    show_default=True,
    type=click.IntRange(1, 10_000),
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
@click.option(
    "--realism",
    default="none",
    show_default=True,
    metavar="EFFECTS",
    help="What real phones do to the images: none; phone (every effect built so far); isp (the "
    "per-phone image processing: white_balance, exposure, tone, sharpen, tele_soft, vignette, "
    "jpeg); motion (a moving object, unsynchronised triggers: --trigger-ms); specular (glossy "
    "surfaces whose highlights move with the view); blur (with motion: the moving object blurred "
    "within each phone's 2-16 ms exposure, truth at its middle); mirror (one near box or "
    "sphere mirror-like: it shows a reflection, at another depth than its surface); rolling "
    "(rolling-shutter readout, wide 20 ms and tele 15 ms, while the rig shakes in the hands: "
    "--shake-deg-s); transparent (another near box or sphere is thin glass: it shows what is "
    "behind it, at another depth than its surface); or a "
    "comma list of those "
    "effects. Seeded, "
    "recorded in truth/optics.json, with truth/masks/ of the pixels each scene effect touched; "
    "the truth stays exact (ids ...-real-s<seed>-<i>).",
)
@click.option(
    "--trigger-ms",
    default=3.0,
    show_default=True,
    type=click.FloatRange(0, 100),
    help="With --realism motion (or phone): each phone's exposure starts at a random offset "
    "within +-this many milliseconds while one object moves at 0.2-2 m/s; every view's "
    "truth is exact at its own time, truth/masks/moving_<view>.png marks what moved.",
)
@click.option(
    "--shake-deg-s",
    default=3.0,
    show_default=True,
    type=click.FloatRange(0, 90),
    help="With --realism rolling (or phone): the rig turns at up to this many deg/s (from a "
    "sixth of it; 3 = held still by hand, 15 = carried while walking) and moves at up to "
    "1 cm/s per deg/s; truth/masks/rolling_<view>.png marks the pixels moved more than 0.5 px.",
)
@click.option(
    "--layout",
    default="capture",
    show_default=True,
    type=click.Choice(["capture", "phones"]),
    help="capture: rigdata's capture folders; phones: what the phones would give "
    "(OUT/<raw>/<phone>/<camera>/<ts>.jpg|.yuv, .json camera2 metadata, DP PGMs), for `rigdata import`, "
    "with the truth in OUT/<raw>-truth/<capture id>/.",
)
@click.option(
    "--jpeg-quality",
    default=95,
    show_default=True,
    type=click.IntRange(1, 100),
    help="With --layout phones.",
)
@click.option(
    "--image-format",
    default="jpeg",
    show_default=True,
    type=click.Choice(["jpeg", "nv21"]),
    help="With --layout phones: JPEG, or NV21 buffers with their .yuv.txt.",
)
@click.option(
    "--sync-jitter-ms",
    default=0.2,
    show_default=True,
    type=click.FloatRange(0, 1000),
    help="With --layout phones: each phone starts up to this long after the trigger.",
)
@click.option(
    "--texture-masks",
    is_flag=True,
    help="Also write truth/masks/{repeated,stripes,textureless}_<view>.png: the pixels whose "
    "surface wears a repeated (checker, dots), a stripe or no texture, so that the ground "
    "truth can be measured there (`rigdata bench gt --texture-masks`). The images do not change.",
)
@click.option(
    "--unknown-masks",
    default="",
    metavar="KINDS",
    help="A comma list of truth mask kinds (mirror, transparent, moving, blurred, specular, "
    "rolling; each needs its --realism effect) whose union is also written as each view's "
    "masks/unknown_<view>.png and named in capture.json as its unknown_mask: the pixels a "
    "user marked by hand for the ground truth to leave unknown (what the confidence cannot "
    "catch, e.g. glass). The images and the truth do not change. With --layout phones: "
    "each frame's <ts>_unknown.png, which `rigdata import` reads.",
)
@click.pass_obj
def simulate(
    obj,
    out: Path,
    count: int,
    seed: int,
    preset: str,
    textures: str,
    distortion: str,
    realism: str,
    trigger_ms: float,
    shake_deg_s: float,
    layout: str,
    jpeg_quality: int,
    image_format: str,
    sync_jitter_ms: float,
    texture_masks: bool,
    unknown_masks: str,
) -> None:
    """Render synthetic rig captures with exact truth into OUT/<capture_id>/.

    Each capture is a directory exactly as a rig writes it (capture.json, images/, dp/) plus
    truth/ (per-view z-depth EXR, calibration.json, optics.json, preview.png) that no
    pipeline stage reads. The same seed gives byte-identical output. With --layout phones the
    same captures are written as the phones' raw output instead (see `rigdata import`).
    """
    kinds = tuple(k.strip() for k in unknown_masks.split(",") if k.strip())
    if layout == "phones":
        from rigdata.sim import phones

        raw, truth = phones.run(
            out,
            count,
            seed,
            preset,
            textures,
            distortion,
            jpeg_quality,
            image_format,
            sync_jitter_ms,
            realism,
            trigger_ms=trigger_ms,
            texture_masks=texture_masks,
            shake_deg_s=shake_deg_s,
            unknown_masks=kinds,
        )
        click.echo(f"raw: {raw}\ntruth: {truth}")
        return
    from rigdata.sim import simulate as sim

    for p in sim.run(
        out,
        count=count,
        seed=seed,
        preset=preset,
        progress=obj["progress"],
        textures=textures,
        distortion=distortion,
        realism=realism,
        trigger_ms=trigger_ms,
        texture_masks=texture_masks,
        shake_deg_s=shake_deg_s,
        unknown_masks=kinds,
    ):
        click.echo(str(p))


@click.command("import")
@click.argument("raw", type=click.Path(file_okay=False, path_type=Path))
@out_dir_opt("Capture folder (new, empty, or an earlier import's).")
@click.option(
    "--max-sync-ms",
    default=1.0,
    show_default=True,
    type=float,
    help="A group whose frames spread over more than this is refused (recorded in OUT/import.json).",
)
@click.option(
    "--clock-offsets",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="JSON {phone: offset_ns}, subtracted from that phone's timestamps.",
)
@click.option(
    "--center-phone", default=None, help="The centre phone (default: the middle phone id)."
)
@click.option(
    "--prefix", default=None, help="Capture ids are PREFIX-<leader ms> (default: RAW's name)."
)
def import_cmd(
    raw: Path, out: Path, max_sync_ms: float, clock_offsets, center_phone, prefix
) -> None:
    """Raw phone output (RAW/<phone>/<camera>/<ts>.jpg|.png|.yuv, <ts>.json camera2 metadata,
    <ts>_left/right.pgm dual pixels) into validated captures, grouped by timestamp.

    Exit 2 on bad input (nothing written) or when any group is refused for its spread (the
    others are imported). See rigdata/ingest.py.
    """
    from rigdata import ingest

    r = ingest.run(raw, out, max_sync_ms, clock_offsets, center_phone, prefix)
    for c in r.captures:
        click.echo(str(c))
    for g in r.refused:
        click.echo(
            f"refused: the group of leader frame {g['leader_timestamp_ns']} spreads over "
            f"{g['spread_ms']:.3f} ms (> {max_sync_ms} ms): phone {g['phone']} is "
            f"{g['off_median_ms']:+.3f} ms off the median",
            err=True,
        )
    click.echo(
        f"import: {len(r.captures)} captures, {len(r.refused)} groups refused; {out / 'import.json'}"
    )
    if r.refused:
        sys.exit(2)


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
