"""``rigdata sfm``: metric rig poses and intrinsics with pycolmap (or a given calibration).

Pipeline (pycolmap 4.x API; the COLMAP side is :mod:`rigdata.sfm`):

1. SIFT extraction on the CPU, one camera per view, seeded with the manifest's
   prior intrinsics (``has_prior_focal_length``); exhaustive matching.
2. Incremental mapping **without rig metadata**: every view is its own camera.
   COLMAP's mapper with rigs in the database failed sporadically ("Rig with ID N does
   not exist", colmap issue 3580: half the first attempts on unseen ``small``
   captures). Focal lengths and principal points are refined while the model grows,
   except the centre wide camera's.
3. The rig is imposed afterwards: the model is scaled so that each phone's wide<->tele
   distance matches the prior ``cam_from_rig`` (median over the phones), then a final
   bundle adjustment of the whole rig (one pose per phone, the prior ``cam_from_rig``
   held constant, which fixes the metric scale) with Gaussian priors on every camera's
   focal length and principal point (:mod:`rigdata.geometry.rig_ba`). With five
   near-parallel phones the principal point trades against rotation and the focal
   length against depth; unconstrained, bundle adjustment slid 20-60 px along that
   valley on simulated captures.
4. Checks. Mapping is retried with other seeds and initial pairs when a solution
   fails one (views not registered, high reprojection error, a focal length or
   principal point far from its prior, degenerate poses), within ``max_seconds`` for
   the whole solve; if none passes, the stage fails naming the views and keeps its
   evidence in ``WORK/logs/`` (COLMAP's log, each attempt's summary).

Without any prior ``cam_from_rig`` the phones are solved as independent cameras
and the scale is arbitrary: the calibration is written with
``stats.metric = false`` and a warning.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from rigdata.checks import check_range, config_error
from rigdata.errors import InputError, StageError
from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.io.atomic import claim_output_dir
from rigdata.io.calibration import (
    calibration_doc,
    check_baselines,
    check_calibration_views,
    load_calibration,
)
from rigdata.io.capture import Capture, capture_inputs, load_capture
from rigdata.io.images import read_image, write_png
from rigdata.io.jsonio import write_json
from rigdata.io.layout import WorkLayout
from rigdata.io.ownership import claim_work_dir
from rigdata.sfm import convert, crosscheck, database, mapping, model, moving, rig, track_refine
from rigdata.stages.common import Stage, StageResult, StageWriter, reuse
from rigdata.viz.sfm import sfm_preview

__all__ = ["FinalAdjustment", "SfmConfig", "SfmResult", "run"]

log = logging.getLogger(__name__)
STAGE = "sfm"
#: the version of this stage's algorithm: bump it on any change of what it computes
# 2: mapping without COLMAP rigs, the rig imposed in the prior adjustment; 3: image ids fixed
# by name before the extraction (the same solution on every run), rolling-shutter readouts in
# the adjustment
ALGORITHM = "3"


class FinalAdjustment(StrEnum):
    """The bundle adjustment after mapping."""

    PRIORS = "priors"  # rigdata's rig adjustment with Gaussian priors on the intrinsics
    # pycolmap's: per view, intrinsics free, no prior term; scaled by the rig prior
    COLMAP = "colmap"


class Loss(StrEnum):
    """The robust loss of the rig adjustment's reprojection residuals
    (:data:`rigdata.geometry.rig_ba.LOSSES`)."""

    # 2 s^2 (sqrt(1 + r^2/s^2) - 1): an outlier still pulls, with a bounded force
    SOFT_L1 = "soft_l1"
    # s^2 log(1 + r^2/s^2): an outlier far beyond the scale stops pulling
    CAUCHY = "cauchy"


@dataclass(frozen=True, kw_only=True)
class SfmConfig:
    """SfM settings (``[sfm]`` in a pipeline file)."""

    max_num_features: int = 8192
    max_image_size: int = -1  # -1: full resolution
    # SIFT's difference-of-Gaussians contrast threshold. COLMAP's default 0.0067 (0.02 / 3)
    # found 2000 features a view on a low-contrast paper capture (seed 2: 700 tracks);
    # 0.004 finds 5000-9000 (3200 tracks) and met the accuracy targets on all three seeds
    sift_peak_threshold: float = 0.004
    # SIFT upsamples an image 2x first (first octave -1, COLMAP's default) only when its longer side
    # is below this: small images need it for enough features; at 1344x1008 it took 20 of 57 s of
    # SfM (4x the pixels) for twice the tracks but no better poses (0 = always upsample)
    sift_upsample_below_px: int = 1024
    # impose each phone's prior wide<->tele cam_from_rig in the final adjustment
    use_rig: bool = True
    refine_focal_length: bool = True
    refine_principal_point: bool = True
    min_registered: int = 0  # views that must be registered; 0 = all of them
    max_mean_reproj_error: float = 1.0  # px
    max_image_reproj_error: float = 2.0  # px, per view
    # a view whose pose is its own (a wide, or any view without a rig prior)
    min_image_observations: int = 40
    # a view posed through the rig (a tele, with the prior cam_from_rig imposed): its pose follows
    # from its phone's wide, its own observations only refine its intrinsics against their priors
    min_rig_view_observations: int = 10
    max_focal_deviation: float = 0.05  # relative to the prior; beyond = degenerate
    # principal point moved farther from its prior than this angle of view (px / focal) =
    # degenerate: on a near-parallel rig it trades against rotation. Measured: good
    # solutions <= 0.51 deg (small preset) / 0.11 deg (paper); degenerate ones >= 1.0 deg (worst view)
    max_principal_point_deviation_deg: float = 0.75
    max_rig_extent_m: float = 5.0  # camera centres farther apart than this = degenerate
    max_median_point_depth_m: float = 1000.0  # sparse points farther than this = degenerate
    # every camera centre closer than this to every other = degenerate
    min_baseline_m: float = 0.005
    # mapping attempts (other seeds and initial pairs) when a solution fails a check; one more
    # may follow to settle two solutions that disagree (a tie-break, `max_attempt_centre_mm`)
    attempts: int = 4
    max_attempt_seconds: float = 60.0  # one mapping attempt that runs longer is abandoned
    max_seconds: float = 110.0  # the whole solve (features, matching, every attempt); then it fails
    init_min_tri_angle: float = 4.0  # deg; COLMAP's 16 is too strict for a 10-30 cm rig
    init_min_num_inliers: int = 100
    # trials of an initial pair before COLMAP relaxes its angle and inlier thresholds (COLMAP: 200).
    # A 10-30 cm rig seldom meets 2 deg on a scene 2-65 m away: on a paper capture 400 failed trials
    # took 27 of the mapper's 36 s before the relaxed thresholds accepted the same pair
    init_num_trials: int = 10
    seed: int = 0
    # threads of feature extraction and matching
    num_threads: int = 2
    # threads of COLMAP's mapper and its bundle adjustments. More than 1 makes the solution vary
    # from run to run (the threads' summation order), and with it issue 29's pass/refuse
    # decisions on borderline captures: `small` seed 2 gave split cross-check figures of
    # 3.6, 3.06 and 3.06 mm on three runs with 2 threads, identical figures with 1, at the same
    # SfM time (6.3-7.1 s against 6.5-7.4 s)
    mapper_threads: int = 1
    # a calibration file inside each capture (path relative to it) of a rig calibrated
    # beforehand: used instead of solving, like --calibration; "" = solve
    calibration_file: str = ""
    # a given calibration must name the capture's own id unless this is true (a rig calibrated
    # once and used for many captures)
    calibration_any_capture: bool = False
    # False: the priors held while the model grows, refined in the final prior adjustment only (measured
    # on tuning captures: the same accuracy, 25-35 % less SfM time)
    refine_intrinsics_while_mapping: bool = False
    # once the rig is imposed: at most this many rounds of triangulating every match again with the
    # poses held, then adjusting again (while the tracks grow by 5 %); 0 = none
    retriangulate: int = 3
    final_adjustment: FinalAdjustment = FinalAdjustment.PRIORS
    # the priors' standard deviations (final_adjustment = "priors"): focal relative, principal
    # point in pixels; 0 = no prior on that parameter. Looser than a factory calibration on purpose
    prior_focal_sigma: float = 0.01
    prior_principal_point_sigma_px: float = 4.0
    # lens distortion (a manifest prior of model SIMPLE_RADIAL, RADIAL or OPENCV): SfM holds it
    # at the prior while mapping and refines the radial terms k1, k2 in the final adjustment
    # with this prior standard deviation (absolute; OPENCV's tangential p1, p2 stay at the
    # prior); refine_distortion = false holds all of it
    refine_distortion: bool = True
    prior_distortion_sigma: float = 0.01
    # the robust loss's scale of the reprojection residuals (px). Soft-L1: 1.0 left 2-3 mm centre
    # errors on seeds 3, 4; 0.15 (nearer L1) lost a paper phone that started off (13200-0006:
    # 2.4 m off; README, "A biased minimum"); 0.3 until issue 29's stop 45. Cauchy: 0.2, about
    # twice the refined keypoints' noise (0.06-0.12 px median residual)
    loss_scale_px: float = 0.2
    # the robust loss of the adjustments after the first (the first, which brings the rig-free
    # model's phones into place, is soft-L1 at loss_scale_px whenever retriangulation follows).
    # Cauchy (since issue 29's stop 45): a few wrong tracks (1-5 % of the points, mostly
    # two-view tracks of near phantom points) pulled whole phones 5-45 mm off under soft-L1,
    # which still gives a far outlier a constant pull (README, "Wrong tracks and a redescending
    # loss")
    loss: Loss = Loss.CAUCHY
    # the rig adjustments leave out tracks seen by fewer views (2 = keep every track). 3 since
    # issue 29's stop 45: under the Cauchy loss the wrong tracks left that still pulled phones
    # 6-20 mm off were two-view tracks (often tele-only, of near phantom points), 4-36 a capture;
    # tuning 19100 + 6100: off target 4 -> 1, good flagged 0 -> 0 (README, "Wrong tracks and a
    # redescending loss")
    min_track_length: int = 3
    # after the adjustment, points reprojecting worse are dropped: 2.0 (until issue 29's fourth
    # part) left 9 of 22 tuning small solutions (seed 6100) more than 5 mm or 0.1 deg off, 1.0
    # 5 of 22 (README, "A biased minimum")
    filter_max_reproj_error_px: float = 1.0
    # before each pass of the final adjustment, every observation of a track aligned to the
    # track's first wide observation (affine ECC of a (2 r + 1)-px square patch;
    # rigdata.sfm.track_refine, after Dusmanu et al. 2020): moved only where the patches
    # correlate >= refine_min_zncc and the shift is <= refine_max_shift_px. README, "Keypoints
    # refined by patch alignment"
    refine_tracks: bool = True
    refine_patch_radius_px: int = 7
    refine_min_zncc: float = 0.8
    refine_max_shift_px: float = 1.5
    ba_max_iterations: int = 50
    # the prior adjustment stops when an iteration lowers the cost by less than this (relative):
    # 1e-9 took 60-110 iterations a pass on paper captures for changes far below the audit's precision
    ba_tolerance: float = 1e-6
    # --- uncertainty and the cross-checks against a wrong minimum (issue 29). Every value below
    # was calibrated on tuning captures (small seed 6100 x 24, paper seed 6200 x 12; stop 41: small
    # 19100 x 48 added): README, "SfM that knows when it is wrong". 0 = that check off.
    # the adjustment's formal standard deviations times this factor are the reported ones (formal:
    # 66 % / 83 % of the cameras within 2 sigma on small / paper; x 1.5 with the scale term: 95-98 %
    # before the refined keypoints, 90.0 % on small 6100 + 19100 since; x 1.65: 92.2 %)
    uncertainty_inflation: float = 1.65
    # the metric scale's relative standard deviation, added to every centre's (the scale rests on
    # the 1-2 cm wide<->tele offsets; the covariance misses most of its error)
    uncertainty_scale_sigma: float = 0.005
    # a view's reported centre / rotation standard deviation: twice it must stay within the
    # targets (5 mm); rotation: below the smallest sigma of a tuning solution off by > 0.1 deg
    max_centre_sigma_mm: float = 2.5
    max_rotation_sigma_deg: float = 0.075
    # a phone's metric-scale ratio (prior wide<->tele distance / the rig-free model's) off the
    # phones' median by more than this (relative). Off since issue 29's stop 45 (was 1.5): with
    # the Cauchy loss it flagged no wrong solution that another check missed, on any set, and
    # good ones alone five times (ratios 6.2-10.7 and 1.7e9: a loose tele in the rig-free model,
    # which the rig adjustment then fixes, as for max_rig_offset_mm); the figure is still recorded
    max_scale_spread: float = 0.0
    # a phone's recovered wide<->tele offset (rig-free model, scaled) off its prior: off, since
    # good solutions showed anything up to metres (the rig-free model's tele is often loose)
    max_rig_offset_mm: float = 0.0
    max_rig_offset_deg: float = 0.0
    # two adjustments from halves of the tracks disagree on a view's pose by more than this
    # (tuning: solutions > 5 mm off 6.1-27 mm but one 3.8 mm; the good ones <= 3.8 mm but one 6.9 mm;
    # rotation: good <= 0.18 deg. Stop 41, refined keypoints, small 6100 + 19100: the 60 good
    # solutions' largest split 3.30 mm but one 3.98 mm (flagged by its residuals), an unflagged
    # wrong one 3.72 mm; so 3.5)
    split_check: bool = True
    max_split_centre_mm: float = 3.5
    max_split_rotation_deg: float = 0.2
    split_max_iterations: int = 15
    # where an uncertain attempt was retried: the kept solution and every other attempt's
    # (another initial pair) disagree on a view's pose by more than this (crosscheck.
    # attempt_agreement; README, "A biased minimum"; tuning: good <= 4.2 mm, 0.04 deg)
    max_attempt_centre_mm: float = 6.0
    max_attempt_rotation_deg: float = 0.2
    # a view's median reprojection residual over the pooled median of the views of its kind
    # (wide, tele); tuning, refined keypoints: good solutions <= 1.32, wrong ones <= 1.25 (SIFT's
    # keypoints, all views pooled: good <= 1.29, a wrong minimum 2.0)
    max_residual_ratio: float = 1.5
    # the same for a tele view (0 = max_residual_ratio). A tele's keypoints are aligned to a wide
    # reference at 2-3x its scale and it holds few tracks (33-270 on small): stop 41, small 6100 +
    # 19100, good solutions' teles reached 1.31-1.80 (2 of 60 flagged by a tele alone), their
    # wide views < 1.3, the one wrong minimum above 1.3 at 1.89 on its wide (its tele 1.46). So
    # above the good teles' largest, as max_scale_spread was
    max_residual_ratio_tele: float = 2.0
    # --- the capture's timing (issue 26). Flagged in calibration.json, the stage record, every
    # packed sample's meta.json and the run's report, never a failure: a static scene is fine.
    # the views' exposure starts (metadata.frames offset_ms, the phones' timestamps) spread over
    # more than this: whatever moves is in a different place in each phone's images (the
    # default is `rigdata import --max-sync-ms`'s)
    max_sync_spread_ms: float = 1.0
    # the views' residuals drift from their top rows to their bottoms (a chi-square test over
    # the views, crosscheck.row_drift) with a chance below row_drift_p of that without any
    # drift, and the worst view's drift over max_row_drift_px: the rig moved during the
    # rolling-shutter readout (README, "Rolling shutter": calibrated on tuning captures)
    max_row_drift_px: float = 0.1
    row_drift_p: float = 1e-6
    # the rolling-shutter readouts modelled in the final adjustment, where the capture records
    # every view's (metadata.frames rolling_shutter_skew_ns): one constant angular and
    # translational velocity of the rig during the readouts (rigdata.geometry.rig_ba; Hedborg
    # et al. 2012); the poses are then the views' middle-row poses. The motion found is in the
    # record (stats.rig_motion); false = global shutter, as before (README, "Rolling-shutter
    # adjustment")
    rolling_shutter: bool = True
    # the motion found shifts a view's bottom row against its top by more than this (px), at a
    # chance below row_drift_p without any motion: flagged. The MVS warps a view with its
    # middle row's pose, so its top and bottom rows are up to half this off: 1 px, within the
    # consistency's sigma (1.5 px). Chosen from that, not tuned
    max_readout_shift_px: float = 2.0
    # a floor under each view's drift standard error (px, in quadrature): the ~0.05 px structure
    # a clean capture's residuals keep, visible once the keypoints are refined (README,
    # "Keypoints refined by patch alignment")
    row_drift_floor_px: float = 0.03
    # moving objects (issue 26; rigdata.sfm.moving): where the capture records the views'
    # instants (metadata.frames offset_ms, exposure_time_ns) and they differ, the final
    # adjustment's points are clustered (k-means, moving_body_clusters) and adjusted once more
    # with a velocity for every cluster (multi-body adjustment); the group of clusters that moved
    # alike and explains that best is fitted on its own, and where its velocity's chi-square (3
    # dof) has a chance below moving_body_p without motion and it moved faster than
    # moving_body_min_speed_mps, its points are left out and the adjustment repeated, up to
    # max_moving_bodies bodies. In the record (stats.moving_bodies) and, where one is found, a
    # timing warning (README, "Moving objects in SfM")
    moving_bodies: bool = True
    moving_body_clusters: int = 16
    moving_body_p: float = 1e-9
    moving_body_min_speed_mps: float = 0.1
    max_moving_bodies: int = 2
    # a solution out of these bounds after every attempt: false = SfM fails (exit 2, naming the
    # view and the figure); true = it passes with a warning, flagged in calibration.json, the
    # stage record, every packed sample's meta.json and the run's report
    accept_uncertain: bool = False
    # mapping attempts from other initial pairs after an uncertain solution (within `attempts`)
    uncertain_retries: int = 1

    def __post_init__(self) -> None:
        check_range(
            "sfm",
            self,
            positive=(
                "max_num_features",
                "sift_peak_threshold",
                "max_mean_reproj_error",
                "max_image_reproj_error",
                "max_focal_deviation",
                "max_rig_extent_m",
                "max_median_point_depth_m",
                "max_attempt_seconds",
                "max_seconds",
                "loss_scale_px",
                "filter_max_reproj_error_px",
                "num_threads",
                "mapper_threads",
                "ba_tolerance",
                "uncertainty_inflation",
            ),
            at_least={
                "attempts": 1,
                "min_registered": 0,
                "retriangulate": 0,
                "init_num_trials": 1,
                "min_image_observations": 0,
                "min_rig_view_observations": 0,
                "ba_max_iterations": 1,
                "init_min_num_inliers": 1,
                "sift_upsample_below_px": 0,
                "split_max_iterations": 1,
                "uncertain_retries": 0,
                "min_track_length": 2,
                "refine_patch_radius_px": 2,
                "moving_body_clusters": 2,
                "max_moving_bodies": 0,
            },
            non_negative=(
                "max_principal_point_deviation_deg",
                "min_baseline_m",
                "init_min_tri_angle",
                "prior_focal_sigma",
                "prior_principal_point_sigma_px",
                "prior_distortion_sigma",
                "max_centre_sigma_mm",
                "max_rotation_sigma_deg",
                "uncertainty_scale_sigma",
                "max_scale_spread",
                "max_rig_offset_mm",
                "max_rig_offset_deg",
                "max_split_centre_mm",
                "max_split_rotation_deg",
                "max_attempt_centre_mm",
                "max_attempt_rotation_deg",
                "max_residual_ratio",
                "max_residual_ratio_tele",
                "max_sync_spread_ms",
                "max_row_drift_px",
                "max_readout_shift_px",
                "row_drift_p",
                "refine_max_shift_px",
                "row_drift_floor_px",
                "moving_body_p",
                "moving_body_min_speed_mps",
            ),
            at_most={
                "row_drift_p": 1,
                "refine_min_zncc": 1,
                "refine_patch_radius_px": 50,
                "refine_max_shift_px": 10,
                "max_num_features": 200_000,
                "num_threads": 256,
                "mapper_threads": 256,
                "attempts": 32,
                "max_seconds": 86_400,
                "max_attempt_seconds": 86_400,
                "ba_max_iterations": 10_000,
                "retriangulate": 20,
                "init_num_trials": 10_000,
                "max_image_size": 16_384,
                "split_max_iterations": 1_000,
                "uncertain_retries": 32,
                "uncertainty_inflation": 1_000,
                "moving_body_clusters": 64,
                "max_moving_bodies": 16,
                "moving_body_p": 1,
            },
        )
        if self.max_image_size == 0 or self.max_image_size < -1:
            raise config_error(
                "sfm",
                "max_image_size",
                self.max_image_size,
                "must be -1 (full resolution) or positive",
            )


@dataclass(frozen=True, kw_only=True)
class SfmResult(StageResult):
    calibration: Path
    model_dir: Path


def run(
    config: SfmConfig,
    work: str | Path,
    *,
    capture: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
    calibration: str | Path | None = None,
) -> SfmResult:
    """Solve (or import: ``calibration``, a calibration file or a COLMAP model folder) the
    calibration of ``capture`` into ``WORK/sfm``."""
    if capture is None:
        raise InputError("sfm needs the capture folder", work)
    cap = load_capture(capture)
    work = Path(work)
    lay = WorkLayout(work)
    inputs = capture_inputs(cap)
    if calibration is None and config.calibration_file:
        calibration = cap.root / config.calibration_file
        if not calibration.exists():
            raise InputError(
                f"sfm.calibration_file = {config.calibration_file!r}: no such file or COLMAP "
                "model folder in the capture",
                calibration,
            )
    colmap_stats: dict = {}
    if calibration is not None and Path(calibration).is_dir():  # a COLMAP sparse model
        calibration = Path(calibration)
        views_c, colmap_stats = model.calibration_from_model(calibration, cap)
        # validate before any work
        calib_views = check_calibration_views(views_c, cap, calibration, config.min_baseline_m)
        for f in model.model_files(calibration):
            inputs[f"calibration/{f.name}"] = f
        log.info(
            "sfm: calibration from the COLMAP model %s, scaled by %.6g to the rig prior",
            calibration,
            colmap_stats["scale"],
        )
    elif calibration is not None:
        # validate before any work
        calib_views = load_calibration(
            calibration,
            cap,
            check_capture_id=not config.calibration_any_capture,
            min_baseline_m=config.min_baseline_m,
        )
        inputs["calibration"] = Path(calibration)
    if rec := reuse(SPEC, work, config, inputs, force):
        return SfmResult(
            work=work,
            calibration=lay.calibration,
            model_dir=lay.sfm_model,
            stats=rec["stats"],
            reused=True,
        )

    if calibration is None:  # SfM writes its evidence to WORK/logs/: a folder rigdata claims
        claim_work_dir(work)
        claim_output_dir(lay.logs, "logs", "WORK/logs/ (SfM's evidence of a failure)")
    with StageWriter(SPEC, work, config, inputs, cap.capture_id) as w:
        if calibration is not None:
            stats = {
                "source": "given calibration" if not colmap_stats else "given COLMAP model",
                "registered_views": len(cap.views),
                "views": len(cap.views),
                "metric": True,
                "scale_source": "given calibration"
                if not colmap_stats
                else f"prior wide<->tele cam_from_rig (x {colmap_stats['scale']:.6g})",
            } | ({"colmap_model": colmap_stats} if colmap_stats else {})
            convert.write_model_from_calibration(cap, calib_views, w.out(lay.sfm_model))
            views = calib_views
            source = "user"
        else:
            for vid in cap.blank:
                w.skip(vid, "blank image (near-constant): left out of SfM")
            usable = cap.usable()
            if len(usable.views) < 2:
                raise StageError(
                    f"SfM failed: fewer than 2 views have content (blank: {', '.join(cap.blank)})",
                    cap.root,
                )
            views, stats = _solve(usable, config, w.out(lay.sfm_model), lay)
            source = "sfm"
        write_json(w.out(lay.calibration), calibration_doc(cap, views, source, stats))
        write_png(w.out(lay.preview(STAGE)), sfm_preview(cap, views, w.out(lay.sfm_model)))
        rec = w.commit(stats | {"capture_dir": str(cap.root.resolve())})
    log.info(
        "sfm: %d/%d views registered, mean reprojection error %s px, %s tracks",
        stats.get("registered_views"),
        stats.get("views"),
        _fmt(stats.get("mean_reprojection_error_px")),
        stats.get("num_tracks", "n/a"),
    )
    return SfmResult(
        work=work, calibration=lay.calibration, model_dir=lay.sfm_model, stats=rec["stats"]
    )


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _check(
    rec,
    cap: Capture,
    cfg: SfmConfig,
    names: dict[str, str],
    use_rig: bool = False,
    motion: np.ndarray | None = None,
) -> tuple[list[str], dict]:
    """Problems of a reconstruction (empty = acceptable) and its stats. With ``use_rig`` (the rig
    imposed), a view posed through its phone's wide needs only ``min_rig_view_observations``.
    With ``motion`` (the rig's motion during the rolling-shutter readouts, as the adjustment
    found it) the reprojection errors are those of the rolling-shutter cameras."""
    by_name = {rec.image(i).name: i for i in rec.reg_image_ids()}
    reg = [names[n] for n in by_name]
    unreg = [v.id for v in cap.views if v.id not in reg]
    problems = []
    need = cfg.min_registered or len(cap.views)
    if len(reg) < need:
        problems.append(
            f"registered {len(reg)} of {len(cap.views)} views (need {need}); not registered: {', '.join(unreg)}"
        )
    timing = rig.row_timing(cap) if motion is not None else None
    if timing is not None:
        readouts = {i: timing[names[n]][0] for n, i in by_name.items()}
        errs = mapping.image_errors(rec, motion, readouts)
        n_all = sum(n for _, n in errs.values())
        mean_err = sum(e * n for e, n in errs.values() if n) / n_all if n_all else float("nan")
    else:
        errs = mapping.image_errors(rec)
        mean_err = float(rec.compute_mean_reprojection_error())
    if not np.isfinite(mean_err) or mean_err > cfg.max_mean_reproj_error:
        problems.append(f"mean reprojection error {mean_err:.2f} px > {cfg.max_mean_reproj_error}")
    for n, iid in by_name.items():
        problems += _view_problems(rec, cap, cfg, names[n], iid, errs[iid], use_rig and reg)
    problems += _pose_problems(rec, cfg, names, list(by_name.values()))
    stats = {
        "registered_views": len(reg),
        "views": len(cap.views),
        "unregistered": unreg,
        "mean_reprojection_error_px": mean_err,
        "num_tracks": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "per_view_reprojection_error_px": {names[n]: errs[i][0] for n, i in by_name.items()},
    }
    return problems, stats


def _view_problems(rec, cap: Capture, cfg: SfmConfig, vid: str, iid: int, err, reg) -> list[str]:
    """One registered view's problems: too few observations (``reg``: the registered views when
    the rig is imposed, so that a view posed through its phone needs fewer), a reprojection
    error too large, a non-finite pose, intrinsics that left their prior (degenerate)."""
    e, nobs = err
    v = cap.view(vid)
    out = []
    through_rig = bool(reg) and rig.posed_through_rig(cap, v, reg)
    need_obs = cfg.min_rig_view_observations if through_rig else cfg.min_image_observations
    if nobs < need_obs:
        out.append(f"view {vid}: only {nobs} observations (need {need_obs})")
    elif e > cfg.max_image_reproj_error:
        out.append(f"view {vid}: reprojection error {e:.2f} px > {cfg.max_image_reproj_error}")
    cam = rec.camera(rec.image(iid).camera_id)
    pose = convert.pose(rec.image(iid).cam_from_world())
    finite = bool(np.all(np.isfinite(cam.params)))
    if not (np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t)) and finite):
        out.append(f"view {vid}: non-finite pose or intrinsics")
    if v.prior is not None and finite:
        out += _prior_problems(vid, convert.camera_from_colmap(cam).pinhole, v.prior.pinhole, cfg)
    return out


def _prior_problems(vid: str, est, pr, cfg: SfmConfig) -> list[str]:
    """A focal length or principal point that moved from its prior beyond the settings' bounds:
    a degenerate solution (focal against rotation, principal point against rotation)."""
    out = []
    dev = (est.fx + est.fy) / (pr.fx + pr.fy) - 1
    if abs(dev) > cfg.max_focal_deviation:
        out.append(
            f"view {vid}: focal length {100 * dev:+.1f}% from its prior (degenerate solution)"
        )
    dpp = float(np.hypot(est.cx - pr.cx, est.cy - pr.cy))
    ang = float(np.degrees(np.arctan2(dpp, 0.5 * (pr.fx + pr.fy))))
    if cfg.max_principal_point_deviation_deg > 0 and ang > cfg.max_principal_point_deviation_deg:
        out.append(
            f"view {vid}: principal point moved {dpp:.1f} px ({ang:.2f} deg) from its prior "
            "(rotation/principal-point ambiguity: degenerate solution)"
        )
    return out


def _pose_problems(rec, cfg: SfmConfig, names: dict[str, str], iids: list[int]) -> list[str]:
    """Degenerate poses of the whole reconstruction: centres that coincide or lie absurdly far
    apart, baselines too short, a sparse model at an absurd depth."""
    out = []
    centres = np.array([convert.pose(rec.image(i).cam_from_world()).center for i in iids])
    if len(centres) >= 2:
        spread = float(np.max(np.linalg.norm(centres - centres.mean(0), axis=1)))
        if not np.isfinite(spread) or spread < 1e-6:
            out.append("degenerate poses: all camera centres coincide")
        elif spread > cfg.max_rig_extent_m:
            out.append(
                f"degenerate poses: camera centres {spread:.1f} m apart (> {cfg.max_rig_extent_m} m)"
            )
        elif why := check_baselines(convert.views_from_rec(rec, names), cfg.min_baseline_m):
            out.append(f"degenerate poses: {why}")
    if rec.num_points3D():
        ref = convert.pose(rec.image(iids[0]).cam_from_world())
        depth = float(np.median(ref.apply(np.array([p.xyz for p in rec.points3D.values()]))[:, 2]))
        if not np.isfinite(depth) or depth > cfg.max_median_point_depth_m:
            out.append(f"degenerate scale: median sparse point depth {depth:.0f} m")
    return out


def uncertainty_flags(stats: dict, cfg: SfmConfig, cap: Capture) -> list[str]:
    """The figures of a solution (``stats``: its uncertainty and cross-checks) beyond
    ``cfg``'s bounds, each naming the view (or phone) and the figure; empty = within bounds."""
    out = []

    def over(what: str, x, key: str, unit: str) -> None:
        bound = getattr(cfg, key)
        if bound > 0 and x is not None and x > bound:
            out.append(f"{what}: {x:.3g}{unit} > {bound:g} (sfm.{key})")

    unc = stats.get("uncertainty") or {}
    if "note" in unc and (cfg.max_centre_sigma_mm or cfg.max_rotation_sigma_deg):
        out.append(f"no covariance ({unc['note']})")
    for v, u in unc.get("views", {}).items():
        over(f"view {v} centre sigma", u["centre_mm"], "max_centre_sigma_mm", " mm")
        over(f"view {v} rotation sigma", u["rotation_deg"], "max_rotation_sigma_deg", " deg")
    for ph, r in stats.get("initial_scale_ratios", {}).items():
        over(f"phone {ph} metric-scale ratio off the median", abs(r - 1), "max_scale_spread", "")
    for ph, o in stats.get("rig_offsets", {}).items():
        tele = cap.phone_view(ph, "tele")
        name = f"view {tele.id if tele else ph} wide<->tele"
        over(f"{name} offset off its prior", o["offset_mm"], "max_rig_offset_mm", " mm")
        over(f"{name} rotation off its prior", o["rotation_deg"], "max_rig_offset_deg", " deg")
    for v, d in stats.get("split", {}).get("views", {}).items():
        over(
            f"view {v} centre, two halves of the tracks",
            d["centre_mm"],
            "max_split_centre_mm",
            " mm apart",
        )
        over(
            f"view {v} rotation, two halves of the tracks",
            d["rotation_deg"],
            "max_split_rotation_deg",
            " deg apart",
        )
    for v, r in stats.get("residuals", {}).get("views", {}).items():
        # a tele has its own bound where both are set (max_residual_ratio = 0: the check off)
        tele = (
            cap.view(v).camera == "tele"
            and cfg.max_residual_ratio_tele > 0
            and cfg.max_residual_ratio > 0
        )
        over(
            f"view {v} median residual over the pooled of its kind",
            r["ratio"],
            "max_residual_ratio_tele" if tele else "max_residual_ratio",
            "x",
        )
    return out


def timing_flags(stats: dict, cfg: SfmConfig) -> list[str]:
    """What the capture's timing did beyond ``cfg``'s bounds (``stats``: ``sync`` from the
    capture's recorded times, ``rolling`` from the solution's residuals), each naming the views
    and the figure; empty = none."""
    out = []
    sync = stats.get("sync")
    if cfg.max_sync_spread_ms > 0 and sync and sync["spread_ms"] > cfg.max_sync_spread_ms:
        (lo, t_lo), (hi, t_hi) = sync["earliest"], sync["latest"]
        out.append(
            f"the views' exposures start {sync['spread_ms']:.3g} ms apart ({lo} at {t_lo:+.3g} ms, "
            f"{hi} at {t_hi:+.3g} ms) > {cfg.max_sync_spread_ms:g} (sfm.max_sync_spread_ms): "
            "whatever moves is in a different place in each phone's images"
        )
    motion = stats.get("rig_motion") or {}
    if (
        cfg.max_readout_shift_px > 0
        and motion.get("worst_view")
        and motion["max_shift_px"] > cfg.max_readout_shift_px
        and motion.get("p", 1.0) < cfg.row_drift_p
    ):
        out.append(
            f"the rig turned at {motion['angular_deg_s']:.3g} deg/s "
            f"(+-{motion.get('angular_sigma_deg_s', float('nan')):.2g}, chi2 {motion['chi2']:.0f} "
            f"on 3 dof, p {motion['p']:.1e} < {cfg.row_drift_p:g}, sfm.row_drift_p) and moved at "
            f"{motion['linear_mm_s']:.3g} mm/s during the rolling-shutter readouts: view "
            f"{motion['worst_view']} by {motion['max_shift_px']:.3g} px from its top row to its "
            f"bottom > {cfg.max_readout_shift_px:g} (sfm.max_readout_shift_px); the poses model "
            "it (sfm.rolling_shutter), the depth maps do not"
        )
    mov = stats.get("moving_bodies") or {}
    for b in mov.get("bodies", []):
        what = (
            f"kept ({b['kept']})"
            if b.get("kept")
            else "left out of the adjustment, which was repeated without them"
        )
        pair = b.get("against")
        also = (
            f", and {pair['points']} points moved against them (chi2 {pair['chi2']:.0f}; the "
            "rest of the scene cannot tell which group moved)"
            if pair
            else ""
        )
        out.append(
            f"a moving object: {b['points']} points in {len(b['moving_clusters'])} clusters "
            f"moved at {b['speed_mps']:.2g} m/s between the views' instants (chi2 "
            f"{b['chi2']:.0f} > {mov['last']['chi2_bound']:g}, sfm.moving_body_p){also}: "
            f"{what}; the depth maps there are the confidence's to refuse"
        )
    roll = stats.get("rolling") or {}
    worst = roll.get("worst_view")
    if (
        cfg.max_row_drift_px > 0
        and worst
        and roll["worst_drift_px"] > cfg.max_row_drift_px
        and roll["p"] < cfg.row_drift_p
    ):
        out.append(
            f"the residuals drift from the top rows to the bottoms (chi2 {roll['chi2']:.0f} on "
            f"{roll['dof']} dof, p {roll['p']:.1e} < {cfg.row_drift_p:g}, sfm.row_drift_p); view "
            f"{worst} by {roll['worst_drift_px']:.3g} px > {cfg.max_row_drift_px:g} "
            "(sfm.max_row_drift_px): the rig moved during the rolling-shutter readout"
        )
    return out


@dataclass
class _Session:
    """What every mapping attempt of one capture shares: the database of features and matches,
    the view names, the reference camera, the initial pairs, COLMAP's log, the scratch folder."""

    cap: Capture
    cfg: SfmConfig
    clog: database.ColmapLog
    tmp: Path
    use_rig: bool
    db_path: Path = None
    img_dir: Path = None
    names: dict = None
    ref_cam: int | None = None
    centre: object = None
    inits: list = None
    refiner: object = None

    def track_refiner(self):
        """The session's :class:`TrackRefiner` (images read once, alignments cached across
        attempts and passes), or None with ``sfm.refine_tracks`` off."""
        if not self.cfg.refine_tracks:
            return None
        if self.refiner is None:
            cap = self.cap
            self.refiner = track_refine.TrackRefiner(
                lambda vid: track_refine.gray_float(read_image(cap.view(vid).image)),
                radius=self.cfg.refine_patch_radius_px,
                min_zncc=self.cfg.refine_min_zncc,
                max_shift_px=self.cfg.refine_max_shift_px,
            )
        return self.refiner

    def prepare(self) -> None:
        """Features and matches of every view (COLMAP's database) and the initial pairs."""
        cap, cfg = self.cap, self.cfg
        self.clog.note(
            f"capture {cap.capture_id}: {len(cap.views)} views, rig prior "
            f"{'used' if self.use_rig else 'not used'}"
        )
        self.db_path, self.img_dir, self.names = database.prepare_database(
            cap, cfg, self.tmp, self.clog
        )
        self.centre = cap.phone_view(cap.center_phone, "wide")
        self.ref_cam = (
            database.camera_id_of(self.db_path, self.names, self.centre.id)
            if self.centre is not None and self.centre.prior is not None
            else None
        )
        pairs = database.init_pairs(self.db_path, cap, self.names)
        # every attempt starts from a given pair of wide views of different phones, best matched
        # first: without rigs in COLMAP its own choice can be a phone's wide and tele, 1-2 cm apart
        # (one more than sfm.attempts: a tie-break may follow the last, `_solve`)
        n = cfg.attempts + 1
        self.inits = pairs[:n] + [None] * max(0, n - len(pairs))


def _solve(
    cap: Capture, cfg: SfmConfig, model_dir: Path, work: WorkLayout
) -> tuple[dict[str, tuple[PinholeCamera, Pose]], dict]:
    """Map, impose the rig, check; retry within ``cfg.max_seconds``; write the model to
    ``model_dir``. On failure COLMAP's log and every attempt's summary stay in ``WORK/logs/``
    and :class:`StageError` is raised."""
    t0 = time.perf_counter()
    deadline = t0 + cfg.max_seconds
    work.sfm_attempts.unlink(missing_ok=True)  # rigdata's own file, from an earlier failure
    tmp = model_dir.with_name("colmap")  # scratch, inside the stage's temporary folder
    tmp.mkdir()
    ss = _Session(
        cap,
        cfg,
        database.ColmapLog(work.sfm_log, verbose=True),
        tmp,
        cfg.use_rig and rig.has_rig_prior(cap),
    )
    ss.prepare()
    attempts: list[dict] = []
    best, best_n, uncertain, tiebreak = None, 0, 0, False
    solutions: list[tuple[int, dict]] = []  # (attempt, its views) of every attempt without problems
    k = -1
    while (k := k + 1) < cfg.attempts + tiebreak:  # a tie-break may go one beyond sfm.attempts
        left = deadline - time.perf_counter()
        if left < 5:
            attempts.append(
                {
                    "attempt": k + 1,
                    "result": f"not started: sfm.max_seconds = {cfg.max_seconds:g} s reached",
                    "time_limited": True,
                }
            )
            break
        entry = {
            "attempt": k + 1,
            "seed": cfg.seed + k,
            "init_pair": None if ss.inits[k] is None else list(map(int, ss.inits[k])),
        }
        if tiebreak:
            entry["tiebreak"] = True  # run to settle two attempts that disagree
        attempts.append(entry)
        got = _attempt(ss, k, left, entry)
        if got is None:
            continue
        rec, problems, stats, flags = got
        if not problems:
            solutions.append((k + 1, convert.views_from_rec(rec, ss.names)))

        def rank(g):
            return len(g[1]), len(g[3]), g[2]["mean_reprojection_error_px"]

        if best is None or rank(got) < rank(best):
            best, best_n = got, k + 1
        if tiebreak:
            break
        if not problems and not flags:
            # a solution that passes its own checks but disagrees with an earlier attempt's
            # (that one flagged): one more attempt, from another initial pair, decides by
            # majority (`_attempt_flags`) which of the two is the outlier
            if not _attempt_disagreement(ss, k + 1, solutions):
                break
            tiebreak = True
            continue
        # an uncertain solution (no hard problem) is retried at most this often: the bounds
        # flag a large share of low-resolution captures, and every retry costs a mapping
        uncertain += not problems
        if uncertain > cfg.uncertain_retries:
            break
    if best is None or best[1]:
        raise _failure(ss, work, attempts, t0, "no mapping attempt passed the checks")
    rec, _, stats, flags = best
    flags = flags + _attempt_flags(ss, best_n, stats, solutions)
    if flags and not cfg.accept_uncertain:
        raise _failure(
            ss,
            work,
            attempts,
            t0,
            "every solution is uncertain (a wrong minimum is likely); its figures out of bounds: "
            + "; ".join(flags)
            + " (sfm.accept_uncertain = true keeps it, flagged)",
        )
    if flags:
        log.warning(
            "sfm: the solution is uncertain, kept (sfm.accept_uncertain): %s", "; ".join(flags)
        )
    stats["sync"] = crosscheck.capture_sync(ss.cap.metadata)
    timing = timing_flags(stats, cfg)
    for f in timing:
        log.warning("sfm: timing: %s", f)
    stats.update(
        uncertain=bool(flags),
        flags=flags,
        timing_flags=timing,
        metric=ss.use_rig,
        scale_source="prior wide<->tele cam_from_rig (held constant in the final bundle adjustment)"
        if ss.use_rig
        else "none: no prior cam_from_rig, scale is arbitrary",
        reference_camera=ss.centre.id if ss.ref_cam is not None else None,
        attempts=[_attempt_line(a) for a in attempts],
        num_attempts=len(attempts),
        # attempts whose outcome the time limits decided (mapping stopped at its limit, or not
        # started as sfm.max_seconds was reached): on another machine or load it may differ
        time_limited_attempts=[a["attempt"] for a in attempts if a.get("time_limited")],
        seconds=round(time.perf_counter() - t0, 1),
        timings=ss.clog.timings
        | {f"attempt_{a['attempt']}": a.get("phases", {}) for a in attempts},
    )
    if not ss.use_rig:
        log.warning(
            "sfm: no prior cam_from_rig in the manifest (or sfm.use_rig = false): poses are NOT metric"
        )
    model_dir.mkdir()
    rec.write(str(model_dir))
    shutil.rmtree(tmp)
    work.sfm_log.unlink(missing_ok=True)  # success: the evidence of earlier failures is stale
    return convert.views_from_rec(rec, ss.names), stats


def _attempt_beyond(cfg: SfmConfig, n: int, agree: dict) -> list[str]:
    """The views of one :func:`crosscheck.attempt_agreement` (against attempt ``n``) beyond the
    bounds ``sfm.max_attempt_centre_mm`` / ``max_attempt_rotation_deg``, as flags."""
    out = []
    for v, d in agree["views"].items():
        for key, unit, bound in (
            ("centre_mm", " mm apart", "max_attempt_centre_mm"),
            ("rotation_deg", " deg apart", "max_attempt_rotation_deg"),
        ):
            b = getattr(cfg, bound)
            if b > 0 and d[key] > b:
                out.append(
                    f"view {v} {key.split('_')[0]}, two mapping attempts (attempt {n}): "
                    f"{d[key]:.3g}{unit} > {b:g} (sfm.{bound})"
                )
    return out


def _attempt_disagreement(ss: _Session, kept_n: int, solutions: list[tuple[int, dict]]) -> bool:
    """Whether attempt ``kept_n``'s solution would be flagged by :func:`_attempt_flags`: it
    disagrees beyond the bounds with another attempt's, and no majority agrees with it."""
    return bool(_attempt_flags(ss, kept_n, {}, solutions))


def _attempt_flags(
    ss: _Session, kept_n: int, stats: dict, solutions: list[tuple[int, dict]]
) -> list[str]:
    """The kept solution (attempt ``kept_n``) against every other attempt's (``solutions``:
    attempt number and views; more than one only where an uncertain attempt was retried): the
    disagreement into ``stats["attempt_agreement"]`` and the views beyond the bounds as flags,
    unless a majority of the attempts agrees with the kept one (the kept and at least one other
    within the bounds, against fewer that are not: the outlier is then the disagreeing attempt,
    a wrong minimum from its initial pair; recorded as ``outvoted``)."""
    cfg = ss.cfg
    kept = dict(solutions).get(kept_n)
    if kept is None or len(solutions) < 2 or ss.centre is None:
        return []
    out, rows, agreeing = [], [], 1
    for n, views in solutions:
        if n == kept_n:
            continue
        agree = crosscheck.attempt_agreement(kept, views, ss.centre.id)
        beyond = _attempt_beyond(cfg, n, agree)
        rows.append({"attempt": n, "within_bounds": not beyond} | agree)
        agreeing += not beyond
        out += beyond
    disagreeing = len(rows) + 1 - agreeing
    outvoted = bool(out) and agreeing > disagreeing
    stats["attempt_agreement"] = rows
    stats["attempt_vote"] = {"agreeing": agreeing, "disagreeing": disagreeing, "outvoted": outvoted}
    return [] if outvoted else out


def _attempt_line(a: dict) -> str:
    """One attempt's summary line for the stage record and the failure message."""
    return f"attempt {a['attempt']}{' (tie-break)' if a.get('tiebreak') else ''}: {a['result']}"


def _failure(ss: _Session, work: WorkLayout, attempts: list[dict], t0: float, reason: str):
    """The :class:`StageError` of a failed SfM, its evidence written to ``WORK/logs/``."""
    summary = {
        "capture_id": ss.cap.capture_id,
        "reason": reason,
        "seconds": round(time.perf_counter() - t0, 1),
        "attempts": attempts,
        "config": {k: str(v) for k, v in vars(ss.cfg).items()},
    }
    write_json(work.sfm_attempts, summary)
    ss.clog.note(f"SfM failed: {reason}")
    lines = [_attempt_line(a) for a in attempts]
    return StageError(
        f"SfM failed: {reason}:\n  "
        + "\n  ".join(lines or ["no mapping attempt ran"])
        + f"\n  (evidence: {work.sfm_log}, {work.sfm_attempts})",
        ss.cap.root,
    )


def _attempt(ss: _Session, k: int, left: float, entry: dict):
    """Mapping attempt ``k`` (within ``left`` seconds), the rig imposed, checked: ``(rec,
    problems, stats)``, or None when it gave no model; ``entry`` gets its result and timings."""
    cfg, clog = ss.cfg, ss.clog
    t1 = time.perf_counter()
    phase: dict[str, float] = {}

    def failed(result: str) -> None:
        entry.update(result=result, seconds=round(time.perf_counter() - t1, 1))
        clog.note(f"attempt {k + 1}: {entry['result']}")

    limit = min(cfg.max_attempt_seconds, left)
    try:
        rec = mapping.map_once(ss.db_path, cfg, cfg.seed + k, ss.inits[k], ss.ref_cam, limit, clog)
    except (IndexError, RuntimeError, ValueError) as e:  # pycolmap raises these on failure
        return failed(f"mapping failed ({e})")
    finally:
        phase["mapping_s"] = round(time.perf_counter() - t1, 2)
        # COLMAP's mapper stops adding views at its runtime limit: the attempt's outcome then
        # depends on the machine's speed and load, not only on the capture (a busy machine can
        # solve a capture differently from an idle one). Said in the attempt and the log
        if phase["mapping_s"] >= max(1, int(limit)) - 0.5:
            entry["time_limited"] = True
            log.warning(
                "sfm attempt %d: mapping stopped at its time limit (%.0f s; sfm.max_attempt_seconds, "
                "sfm.max_seconds): on a less busy machine it may solve differently",
                k + 1,
                limit,
            )
            clog.note(f"attempt {k + 1}: mapping stopped at its time limit ({limit:.0f} s)")
    if rec is None:
        return failed("no model (no initial pair found)")
    try:
        rec, extra = _impose_rig(ss, rec, k, t1, phase)
    except np.linalg.LinAlgError as e:
        return failed(f"could not impose the rig: degenerate, singular normal equations ({e})")
    except ValueError as e:
        return failed(f"could not impose the rig ({e})")
    motion = extra.pop("_motion", None)
    problems, stats = _check(rec, ss.cap, cfg, ss.names, ss.use_rig, motion)
    stats |= extra
    flags = uncertainty_flags(stats, cfg, ss.cap)
    phase["total_s"] = round(time.perf_counter() - t1, 2)
    result = "; ".join(problems + [f"uncertain: {f}" for f in flags])
    entry |= {
        "result": result or "ok",
        "seconds": round(time.perf_counter() - t1, 1),
        "phases": phase,
        "registered": stats["registered_views"],
        "tracks": stats["num_tracks"],
        "mean_reprojection_error_px": round(stats["mean_reprojection_error_px"], 4),
    }
    log.info("sfm attempt %d: %s", k + 1, entry["result"])
    clog.note(f"attempt {k + 1}: {entry['result']}")
    return rec, problems, stats, flags


def _impose_rig(ss: _Session, rec, k: int, t1: float, phase: dict) -> tuple:
    """The rig imposed on attempt ``k``'s rig-free model: metric scale, views registered through
    their phone, the prior adjustment and rounds of retriangulation (or COLMAP's own
    adjustment). Returns the model and its stats; ``phase`` gets the timings."""
    cap, cfg, names, use_rig = ss.cap, ss.cfg, ss.names, ss.use_rig
    extra: dict = {}
    if use_rig and rec.num_reg_images() >= 2:
        extra |= rig.scale_to_metric(rec, cap, names)
        extra["rig_offsets"] = crosscheck.rig_offsets(cap, convert.views_from_rec(rec, names))
        if cfg.retriangulate and (added := rig.register_through_rig(rec, cap, names, ss.db_path)):
            extra["registered_through_rig"] = added
            ss.clog.note(f"attempt {k + 1}: registered through the rig prior: {', '.join(added)}")
    if cfg.final_adjustment == FinalAdjustment.PRIORS and rec.num_reg_images() >= 2:
        # with re-triangulation to follow, the first adjustment only needs to bring the rig close:
        # one pass of a few iterations (the full passes run after every re-triangulation)
        first = (
            {"passes": 1, "max_iterations": 15, "loss": Loss.SOFT_L1} if cfg.retriangulate else {}
        )
        extra |= rig.refine_with_priors(
            rec, cap, cfg, names, use_rig, refiner=ss.track_refiner(), **first
        )
        phase["adjustment_s"] = round(time.perf_counter() - t1 - phase["mapping_s"], 2)
        n0 = rec.num_points3D()
        t2, rounds = time.perf_counter(), []
        for _ in range(cfg.retriangulate):  # while better poses explain more of the matches
            before = rec.num_points3D()
            rec = mapping.retriangulate(rec, ss.db_path, ss.img_dir, ss.tmp, cfg, ss.clog)
            extra |= rig.refine_with_priors(
                rec, cap, cfg, names, use_rig, refiner=ss.track_refiner()
            )
            rounds.append(int(rec.num_points3D()))
            if rec.num_points3D() < 1.05 * before:
                break
        phase["retriangulation_s"] = round(time.perf_counter() - t2, 2)
        extra |= {
            "tracks_before_retriangulation": int(n0),
            "tracks_after_each_retriangulation": rounds,
        }
        if cfg.moving_bodies and cfg.max_moving_bodies:
            t4 = time.perf_counter()
            extra |= _leave_out_moving(ss, rec, extra)
            phase["moving_bodies_s"] = round(time.perf_counter() - t4, 2)
        extra.pop("_point_ids", None)
        prob, res, vids, cfr, adjust = extra.pop("_adjustment")
        # each view's median residual over the pooled median of its kind (wide, tele): the
        # refined keypoints are aligned to a wide reference, so a tele's residuals are larger
        # than a wide's on good solutions (README, "Keypoints refined by patch alignment")
        extra["residuals"] = crosscheck.residual_profile(
            res.residuals_px, prob.obs_cam, vids, kinds=[cap.view(v).camera for v in vids]
        )
        uprob, ures = extra.pop("_unfiltered")
        extra["rolling"] = crosscheck.row_drift(
            ures.residuals_uv,
            uprob.obs_uv,
            uprob.obs_cam,
            vids,
            {v.id: v.height for v in cap.views},
            widths={v.id: v.width for v in cap.views},
            floor_px=cfg.row_drift_floor_px,
        )
        if cfg.split_check:
            t3 = time.perf_counter()
            extra["split"] = crosscheck.split_agreement(
                prob, res, cfr, vids, lambda p: adjust(p, cfg.split_max_iterations), cfg.seed + k
            )
            phase["split_s"] = round(time.perf_counter() - t3, 2)
    elif cfg.final_adjustment == FinalAdjustment.COLMAP:
        mapping.colmap_adjust(rec, cfg, ss.ref_cam, ss.clog)
        if use_rig:
            extra |= rig.scale_to_metric(rec, cap, names)
    return rec, extra


def _leave_out_moving(ss: _Session, rec, extra: dict) -> dict:
    """Moving objects among the final adjustment's points (``extra``'s ``_adjustment`` and
    ``_point_ids``; :func:`rigdata.sfm.moving.moving_bodies`): each body found is left out of
    the model and the adjustment repeated, then the search runs again, up to
    ``sfm.max_moving_bodies`` bodies. Only where the capture records the views' instants and
    they differ by more than 0.1 ms (one instant: nothing moved between the views). Returns the
    stats to merge: ``moving_bodies`` (what was tested and found) and, where points were left
    out, the last repeated adjustment's."""
    cap, cfg = ss.cap, ss.cfg
    inst = moving.view_instants(cap)
    if inst is None or max(inst.values()) - min(inst.values()) < 1e-4:
        return {}
    spread = 1e3 * (max(inst.values()) - min(inst.values()))
    stats = {"instants_ms": round(spread, 3), "bodies": [], "points_left_out": 0, "rounds": 0}
    cur, again = extra, {}
    for _ in range(cfg.max_moving_bodies):
        prob, res, vids, _, adjust = cur["_adjustment"]
        pids = cur["_point_ids"]
        found = moving.moving_bodies(
            prob,
            res,
            np.array([inst[v] for v in vids])[prob.obs_cam],
            adjust,
            k=cfg.moving_body_clusters,
            p=cfg.moving_body_p,
            min_speed_mps=cfg.moving_body_min_speed_mps,
            inflation=cfg.uncertainty_inflation,
            seed=cfg.seed,
        )
        stats["rounds"] += 1
        drop = {int(pids[j]) for j in found.pop("points")}
        stats["last"] = {k: found[k] for k in found if k not in ("moving", "body")}
        if not drop:
            break
        body = found["body"] | {"moving_clusters": found["moving"]}
        if found.get("second", {}).get("left_out"):
            body["against"] = found["second"]  # two groups moved against each other
        # every view keeps enough observations without the body's points, or none is left out
        if not rig.holds_views(rec, drop, cfg.min_rig_view_observations):
            stats["bodies"].append(body | {"kept": "a view would keep too few observations"})
            break
        for pid in drop:
            if rec.exists_point3D(pid):
                rec.delete_point3D(pid)
        stats["bodies"].append(body)
        stats["points_left_out"] += len(drop)
        ss.clog.note(
            f"moving object: {len(drop)} points in {len(found['moving'])} clusters moved at "
            f"{body['speed_mps']:.2g} m/s (chi2 {body['chi2']:.0f}): left out, the adjustment "
            "repeated"
        )
        again = rig.refine_with_priors(
            rec, cap, cfg, ss.names, ss.use_rig, refiner=ss.track_refiner()
        )
        cur = again
    return again | {"moving_bodies": stats}


SPEC = Stage(STAGE, SfmConfig, run, ALGORITHM)
