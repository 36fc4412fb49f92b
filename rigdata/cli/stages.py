"""The per-capture stages: ``rigdata sfm``, ``build-gt``, ``rectify``, ``occlusion``, and
``audit`` (against a simulated capture's truth)."""

from __future__ import annotations

from pathlib import Path

import click

from rigdata.io.layout import WorkLayout
from rigdata.options import force_opt, pipeline_opt, set_opt, work_arg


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
            pipeline_opt,
            set_opt,
        ]
    ):
        fn = deco(fn)
    return fn


@click.command()
@_capture_work_opts
def sfm(
    capture: Path, work: Path, calibration: Path | None, force: bool, pipeline, overrides
) -> None:
    """Metric rig poses and intrinsics for CAPTURE with pycolmap (SIFT, exhaustive matching,
    incremental mapping with each phone as a two-sensor rig).

    Writes WORK/sfm/: model/ (COLMAP), calibration.json (with each view's standard deviations
    and the cross-checks' figures), preview.png, stage.json. Exit 2 when SfM registers too few
    views, falls apart, finds degenerate poses, or stays uncertain (a figure beyond the [sfm]
    bounds, e.g. a camera centre's sigma over sfm.max_centre_sigma_mm) after a retry from
    another initial pair; the message names the view and the figure, nothing is written then.
    --set sfm.accept_uncertain=true keeps an uncertain solution, flagged. Where the capture
    records the views' rolling-shutter readouts (metadata.frames), the final adjustment models
    the rig's motion during them and writes each view's pose at its middle row
    (sfm.rolling_shutter; the motion found is in calibration.json, stats.rig_motion).
    """
    from rigdata import config
    from rigdata.stages import sfm as stage

    cfg = config.build(pipeline, overrides)["sfm"]
    r = stage.run(cfg, work, capture=capture, calibration=calibration, force=force)
    st = r.stats
    if st.get("uncertain"):
        click.echo(
            f"sfm: UNCERTAIN (kept by sfm.accept_uncertain): {'; '.join(st['flags'])}", err=True
        )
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


@click.command("build-gt")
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


@click.command()
@work_arg
@click.option(
    "--capture",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The capture directory (default: the one WORK/sfm/stage.json names).",
)
@force_opt
@pipeline_opt
@set_opt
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

    r = stage.run(config.build(pipeline, overrides)["rectify"], work, capture=capture, force=force)
    st = r.stats
    click.echo(
        f"rectify: {st['size'][0]}x{st['size'][1]}, f {st['focal_px']:.1f} px, baseline "
        f"{1000 * st['baseline_m']:.2f} mm, disparity {st['disparity_px'][0]:.1f}..{st['disparity_px'][1]:.1f} px"
        + (" (reused)" if r.reused else "")
    )
    click.echo(str(r.dir))


@click.command("occlusion")
@work_arg
@force_opt
@pipeline_opt
@set_opt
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


@click.command()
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
    from rigdata import audit as stage

    rep = stage.run(work, truth)
    click.echo(stage.format_table(rep))
    click.echo(f"written: {work / 'audit.json'}")
