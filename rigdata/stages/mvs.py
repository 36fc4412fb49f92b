"""MVS stage: per-view plane sweep with bilaterally filtered SAD costs (paper supplement A.2).

For every registered view (the reference), all views are resized to
``width x height`` (paper: 1008x756) and turned into grayscale, each scaled so
its median is 128 (a global gain normalisation: cameras differ in exposure and
white balance). For each of ``num_planes`` fronto-parallel planes spaced
uniformly in inverse depth between ``near_m`` and ``far_m``, every other view is
warped onto the reference by the plane homography; the cost is the mean absolute
difference over the views that see the pixel (pixels that fall outside a view do
not count; a plane at a pixel that no view sees costs ``invalid_cost``, by default the
largest cost, so that it never wins where another plane is seen). Each cost slice is
filtered by a joint bilateral filter guided by the grayscale reference
(``sigma_spatial`` px, ``sigma_range`` levels): ``filter = fast`` is the
bilateral grid, ``exact`` is ``cv2.ximgproc.jointBilateralFilter`` (the
reference, 30-70 min a capture), ``none`` skips filtering. Depth = the argmin
plane; with ``subplane = true`` a parabola through the best cost and its two
neighbours gives a fractional plane (not in the paper; off in
``pipelines/du2net.toml``). Slices are streamed: no cost volume is held.

A view with an ``unknown_mask`` in the capture (glass, mirrors, screens a person or a
segmentation model marked) gets no depth on the mask's pixels: the multi-view consistency
cannot catch what every view sees alike (the glass's background, a mirror's reflection;
docs/measurements.md, "Glass leaves no trace in the cost curve"), so the capture can say so.

Outputs in ``WORK/mvs/``: ``depth_<view>.exr`` (z-depth, metres, 0 = unknown),
``cost_<view>.exr`` (the filtered best cost), ``cameras.json`` (intrinsics at
the MVS resolution), ``preview.png``, ``stage.json``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from rigdata.checks import Backend, check_device, check_range, check_torch_device, config_error
from rigdata.errors import InputError, StageError
from rigdata.geometry.camera import Camera, PinholeCamera, Pose
from rigdata.geometry.two_view_confidence import local_std
from rigdata.io.calibration import load_calibration
from rigdata.io.capture import Capture, View, capture_inputs, load_capture
from rigdata.io.images import read_image, read_png, write_exr, write_png
from rigdata.io.jsonio import write_json
from rigdata.io.layout import WorkLayout
from rigdata.mvs.options import CostFilter, MatchCost
from rigdata.mvs.sgm import volume_bytes
from rigdata.mvs.sweep import scaled_window, sweep_view, sweep_views, sweep_work
from rigdata.stages.common import Stage, StageResult, StageWriter, reuse

__all__ = [
    "MvsConfig",
    "MvsResult",
    "run",
    "prepare_gray",
    "mvs_cameras",
]

log = logging.getLogger(__name__)
STAGE = "mvs"
#: the version of this stage's algorithm: bump it on any change of what it computes
ALGORITHM = (
    "5"  # 5: distinct_ and texture_<view>.exr for single-source views (4: source footprints)
)
#: the longest side of the MVS resolution, pixels (the paper's: 1008)
MAX_SIDE = 4096
#: the memory one MVS may take, GB (10^9 bytes); $RIGDATA_MEMORY_GB changes it
MEMORY_BUDGET_GB = 4.0
#: the rig's views, for checking a configuration before the capture is known
NOMINAL_VIEWS = 10


def memory_budget_gb() -> float:
    import os

    try:
        return float(os.environ.get("RIGDATA_MEMORY_GB", MEMORY_BUDGET_GB))
    except ValueError:
        return MEMORY_BUDGET_GB


def estimate_memory_bytes(cfg: MvsConfig, n_views: int, width: int, height: int) -> int:
    """An upper estimate of the MVS's peak memory, bytes, for ``n_views`` views swept at
    ``width`` x ``height`` (W x H, pixels).

    Counted: every view's prepared image pyramid (grey, ZNCC sums: 24 bytes a pixel); per view
    swept at once (``view_threads``, at most 2 on this machine's budget) the per-slice buffers
    (warped source, costs, running best and second best, plane index, counts: 64 bytes a pixel)
    and the bilateral grid of one slice, ``(W / s) (H / s) (256 / r)`` cells of 8 bytes with
    ``s = sigma_spatial / grid_oversample``, ``r = sigma_range / grid_oversample`` (the dense
    grid of the reference path; the row grid needs less); the exact filter's full-resolution
    weights (``(6 sigma_spatial)^2`` a pixel, 4 bytes) when ``filter = exact``; the cost volume
    and its sums (6 bytes a pixel and plane) with ``sgm_paths``. The estimate is
    refused above :func:`memory_budget_gb` before any work."""
    px = width * height
    threads = max(1, min(cfg.view_threads or 2, 64))
    s = cfg.sigma_spatial / cfg.grid_oversample
    r = cfg.sigma_range / cfg.grid_oversample
    grid = (width / s + 3) * (height / s + 3) * (256 / r + 3) * 8
    exact = px * (6 * cfg.sigma_spatial) ** 2 * 4 if cfg.filter == CostFilter.EXACT else 0
    window = px * cfg.zncc_window * 4 if cfg.cost == MatchCost.ZNCC else 0
    sgm = volume_bytes(width, height, cfg.num_planes) if cfg.sgm_paths else 0
    return int(n_views * px * 24 + threads * (px * 64 + grid + exact + window + sgm))


def views_at_once(cfg: MvsConfig, cams: dict[str, PinholeCamera]) -> MvsConfig:
    """``cfg`` with ``view_threads`` bounded so that the views swept at once hold their
    semi-global aggregation's volumes (``sgm_paths``; 1.2 GB a `paper` view) within
    :func:`memory_budget_gb` (three quarters of it; at least one view): on a machine with many
    cores, as many views as numba has threads would otherwise each hold one. Unchanged
    without the aggregation."""
    if not cfg.sgm_paths or not cams:
        return cfg
    import numba

    big = max(cams.values(), key=lambda c: c.width * c.height)
    per = volume_bytes(big.width, big.height, cfg.num_planes)
    cap = max(1, int(0.75 * memory_budget_gb() * 1e9 // per))
    threads = cfg.view_threads or numba.get_num_threads()
    return dataclasses.replace(cfg, view_threads=cap) if threads > cap else cfg


def check_memory(cfg: MvsConfig, n_views: int, width: int, height: int) -> None:
    """Refuse (:class:`InputError` naming the keys) an MVS whose :func:`estimate_memory_bytes`
    exceeds the budget."""
    est = estimate_memory_bytes(cfg, n_views, width, height)
    budget = memory_budget_gb()
    sgm = f", sgm_paths {cfg.sgm_paths}" if cfg.sgm_paths else ""
    if est > budget * 1e9:
        raise config_error(
            "mvs",
            "width",
            cfg.width,
            f"with {n_views} views at {width}x{height} (W x H), sigma_spatial {cfg.sigma_spatial:g}, "
            f"sigma_range {cfg.sigma_range:g}, grid_oversample {cfg.grid_oversample} and filter "
            f"{cfg.filter}{sgm}, the MVS is estimated to need {est / 1e9:.1f} GB, over the budget of "
            f"{budget:g} GB ($RIGDATA_MEMORY_GB): lower the resolution or the oversampling, or "
            "raise the sigmas"
            + (
                "; the semi-global aggregation holds 6 bytes a pixel and plane for each view swept "
                "at once: lower mvs.num_planes or mvs.view_threads, or set mvs.sgm_paths = 0"
                if cfg.sgm_paths
                else ""
            ),
        )


@dataclass(frozen=True, kw_only=True)
class MvsConfig:
    """MVS settings (``[mvs]``). Sizes are width x height; 0 keeps the native size."""

    width: int = 1008
    height: int = 756
    num_planes: int = 256
    near_m: float = 0.2
    far_m: float = 100.0
    filter: CostFilter = CostFilter.FAST
    sigma_spatial: float = 3.0
    sigma_range: float = 12.5
    grid_oversample: int = 1
    subplane: bool = True  # rigdata default; the paper (du2net.toml): false, the argmin plane
    # the cost of a plane at a pixel that no source view (or fewer than min_views) sees. The
    # largest cost (256) = such a plane never wins where any plane is seen (rigdata's default,
    # issue 27); 64 (du2net.toml) let a near plane, which warps every source out of frame, beat
    # the true plane wherever its cost was above 64 (a defocused or low-contrast background
    # in the wide views): measured, 41 % -> 77 % of a wide view's pixels within one plane
    invalid_cost: float = 256.0
    max_neighbors: int = 0  # 0 = every other registered view
    # a plane's cost at a pixel that fewer source views see is invalid_cost (1 = the paper:
    # any view counts); near planes warp most views out of frame, and a mean over one or
    # two views is a noisy, spuriously low cost. rigdata's default 2 (issue 27: with
    # invalid_cost 256, +3 points of all-view coverage on the tuning captures)
    min_views: int = 2
    # the fraction of the source views whose costs are averaged at a pixel, lowest first: 1 =
    # the mean over every view that sees it (the paper); 0.5 = the best half, so that views in
    # which the point is occluded do not raise the true plane's cost (Kang, Szeliski & Chai,
    # "Handling occlusions in dense multi-view stereo", CVPR 2001)
    best_views_fraction: float = 1.0
    # the per-view matching cost: "sad" (the paper) or "zncc" over a zncc_window x zncc_window
    # window (rigdata.mvs.zncc: exposure, white balance and defocus do not count as
    # mismatch); zncc_eps is its variance floor (grey levels^2). rigdata's default is zncc
    cost: MatchCost = MatchCost.ZNCC
    zncc_window: int = 5
    zncc_eps: float = 4.0
    # shiftable windows (Bobick & Intille, IJCV 1999; Kang, Szeliski & Chai, CVPR 2001): a
    # pixel's cost at a plane is the lowest over every ZNCC window that contains it (a min
    # filter of the zncc_window's size over the plane's cost, before the bilateral filter),
    # so that next to a depth edge the window that lies wholly on the pixel's own surface
    # decides, not the one centred on it that straddles the edge ("foreground fattening").
    # Needs cost = "zncc". false = the centred window (the paper's; rigdata's default)
    shiftable_window: bool = False
    # also write distinct_<view>.exr: 1 - m1 / m2 of the two smallest local minima of each
    # pixel's filtered cost curve (the peak ratio of Hu & Mordohai, PAMI 2012): 0 = another
    # plane fits as well (textureless, repeated), 1 = one clear minimum; and texture_<view>.exr,
    # the reference's grey-level std over the ZNCC window (both inputs of the two-view
    # confidence, confidence.two_view_model; a view with a single source gets both anyway)
    distinctiveness: bool = False
    # semi-global aggregation of the filtered cost volume along sgm_paths image directions (4 or
    # 8; 0 = off, the streaming argmin, the paper's): Hirschmueller 2008 over the sweep's planes
    # (rigdata.mvs.sgm). sgm_p1 charges a step of one plane, sgm_p2 a larger jump (cost units:
    # 128 (1 - ZNCC)), divided by the image's step between neighbours beyond sgm_grad levels.
    # Holds the view's cost volume (6 bytes a pixel and plane; the torch backend copies its
    # slices to the host and aggregates on the CPU). Off in rigdata.toml (the centre pair is
    # less exact with it); pipelines/rigdata-sgm.toml: 8 paths, P1 16, P2 128 (issue 27, stop
    # 50: measured against 8/64, 32/256 and 64/512 on the tuning captures)
    sgm_paths: int = 0
    sgm_p1: float = 16.0
    sgm_p2: float = 128.0
    sgm_grad: float = 8.0
    # the steps that lower P2: the reference's colours (true; the largest step over R, G, B) or
    # its grey (false)
    sgm_color: bool = True
    # how the sweep is computed: "numba" (the optimised CPU kernels), "reference" (the
    # unoptimised path, kept to measure against: `rigdata bench gt --time`), or "torch" on
    # ``device`` ("cpu" or "cuda"), batched over planes and chunked to ``torch_memory_gb``
    backend: Backend = Backend.NUMBA
    device: str = "cpu"
    torch_memory_gb: float = 4.0
    # reference views swept at once by the numba backend, each on one thread: 0 = as many as
    # numba has threads (rigdata run: cores / workers); 1 = one view at a time, its kernels
    # parallel over the threads instead
    view_threads: int = 0

    def __post_init__(self) -> None:
        check_range(
            "mvs",
            self,
            positive=(
                "near_m",
                "far_m",
                "sigma_spatial",
                "sigma_range",
                "invalid_cost",
                "zncc_eps",
                "torch_memory_gb",
                "sgm_grad",
            ),
            at_least={
                "sgm_p1": 0,
                "sgm_p2": 0,
                "num_planes": 2,
                "grid_oversample": 1,
                "min_views": 1,
                "max_neighbors": 0,
                "best_views_fraction": 0.01,
                "view_threads": 0,
                "zncc_window": 3,
                "width": 0,
                "height": 0,
                # below half a pixel / half a grey level the bilateral grid has more cells than
                # the image has pixels: no filtering is left, and its size explodes
                "sigma_spatial": 0.5,
                "sigma_range": 0.5,
            },
            # bounds that keep one view's sweep within the machine (see estimate_memory_bytes)
            at_most={
                "width": MAX_SIDE,
                "height": MAX_SIDE,
                "num_planes": 1024,
                "best_views_fraction": 1,
                "grid_oversample": 4,
                "zncc_window": 31,
                "sigma_spatial": 64,
                "sigma_range": 256,
                "max_neighbors": 64,
                "min_views": 64,
                "view_threads": 64,
                "invalid_cost": 1e6,
                "zncc_eps": 1e4,
                "torch_memory_gb": 1024,
                "near_m": 1e4,
                "far_m": 1e6,
                "sgm_p1": 1024,
                "sgm_p2": 1024,
                "sgm_grad": 256,
            },
        )
        if not self.far_m > self.near_m:
            raise config_error(
                "mvs", "near_m", self.near_m, f"must be below mvs.far_m = {self.far_m!r}"
            )
        check_device("mvs", self.device, self.backend)
        if self.backend == Backend.TORCH:
            for key, bad, why in (
                ("best_views_fraction", self.best_views_fraction < 1, "must be 1"),
                ("distinctiveness", self.distinctiveness, "must be false"),
                ("filter", self.filter == CostFilter.EXACT, 'must be "fast" or "none"'),
            ):
                if bad:
                    raise config_error(
                        "mvs", key, getattr(self, key), f'{why} with mvs.backend = "torch"'
                    )
        if self.sgm_paths not in (0, 4, 8):
            raise config_error("mvs", "sgm_paths", self.sgm_paths, "must be 0 (off), 4 or 8")
        if self.sgm_paths and self.sgm_p2 < self.sgm_p1:
            raise config_error(
                "mvs", "sgm_p2", self.sgm_p2, f"must be at least mvs.sgm_p1 = {self.sgm_p1:g}"
            )
        if self.zncc_window % 2 == 0:
            raise config_error("mvs", "zncc_window", self.zncc_window, "must be odd")
        if self.shiftable_window and self.cost != MatchCost.ZNCC:
            raise config_error(
                "mvs", "shiftable_window", True, 'needs mvs.cost = "zncc" (a windowed cost)'
            )
        if (self.width == 0) != (self.height == 0):
            raise config_error(
                "mvs",
                "width",
                self.width,
                f"and mvs.height = {self.height}: both 0 (native) or both set",
            )
        if self.width:  # native sizes are checked when the capture is known (run)
            check_memory(self, NOMINAL_VIEWS, self.width, self.height)


@dataclass(frozen=True, kw_only=True)
class MvsResult(StageResult):
    depth: dict[str, Path]


def prepare_gray(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB image -> resized grayscale uint8 in 1..255 (0 is kept for 'outside'), median 128."""
    if rgb.dtype == np.uint16:
        rgb = (rgb / 257).astype(np.uint8)
    img = (
        cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        if (rgb.shape[1], rgb.shape[0]) != size
        else rgb
    )
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g *= 128.0 / max(1.0, float(np.median(g)))
    return np.clip(np.rint(g), 1, 255).astype(np.uint8)


def mvs_cameras(
    cap: Capture, calib: dict[str, tuple[Camera, Pose]], cfg: MvsConfig
) -> dict[str, PinholeCamera]:
    """Intrinsics at the MVS resolution for each calibrated view: the *undistorted* (pinhole)
    camera of each; a view with lens distortion is undistorted onto it (:func:`undistort_map`)."""
    out = {}
    for v in cap.views:
        if v.id not in calib:
            continue
        cam = calib[v.id][0]
        w = cfg.width or cam.width
        h = cfg.height or cam.height
        out[v.id] = cam.pinhole.scaled(w / cam.width, h / cam.height)
    return out


def undistort_map(cam: Camera, mvs_cam: PinholeCamera) -> np.ndarray | None:
    """For every pixel of the undistorted MVS camera, its pixel (x, y) in the image resized to
    the MVS size (H, W, 2) float32, for one ``cv2.remap``; None for a pinhole camera."""
    if not cam.is_distorted:
        return None
    lens = cam.scaled(mvs_cam.width / cam.width, mvs_cam.height / cam.height)
    return lens.distort_pixels(mvs_cam.pixel_grid()).astype(np.float32)


def undistort_gray(gray: np.ndarray, xy: np.ndarray | None) -> np.ndarray:
    """``prepare_gray``'s image (H, W) uint8 remapped onto the undistorted camera (bilinear);
    0 (outside) where the lens maps outside the image."""
    if xy is None:
        return gray
    return cv2.remap(
        gray,
        xy[..., 0],
        xy[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


def _color_small(rgb: np.ndarray, mvs_cam: PinholeCamera) -> np.ndarray:
    """An image as read (``read_image``) resized to the MVS grid, (H, W, 3) uint8 colours: the
    semi-global aggregation's edges before :func:`_color_guide`."""
    if rgb.dtype == np.uint16:
        rgb = (rgb / 257).astype(np.uint8)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[:, :, None], 3, axis=2)
    size = (mvs_cam.width, mvs_cam.height)
    return cv2.resize(rgb[:, :, :3], size, interpolation=cv2.INTER_AREA)


def _color_guide(small: np.ndarray, cam: Camera, mvs_cam: PinholeCamera) -> np.ndarray:
    """:func:`_color_small`'s colours (H, W, 3) float32 levels 0..255, undistorted as
    :func:`undistort_gray` does the grey: the semi-global aggregation's edges."""
    img = small.astype(np.float32)
    xy = undistort_map(cam, mvs_cam)
    if xy is not None:
        img = cv2.remap(
            img, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
    return img


def unknown_on_grid(view: View, cam: Camera, mvs_cam: PinholeCamera) -> np.ndarray | None:
    """A view's unknown mask (``capture.json``'s ``unknown_mask``: non-zero = no ground truth)
    on its MVS grid (H, W) bool, or None without one. Conservative: a grid pixel is unknown
    where any part of it is (an area resize, then the lens remap, each kept where > 0)."""
    if view.unknown_mask is None:
        return None
    m = (read_png(view.unknown_mask, expect=(view.width, view.height)) > 0).astype(np.float32)
    if m.ndim != 2:
        raise InputError("an unknown mask must be single-channel", view.unknown_mask)
    size = (mvs_cam.width, mvs_cam.height)
    if (m.shape[1], m.shape[0]) != size:
        m = cv2.resize(m, size, interpolation=cv2.INTER_AREA)
    xy = undistort_map(cam, mvs_cam)
    if xy is not None:
        m = cv2.remap(
            m,
            xy[..., 0],
            xy[..., 1],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
    return m > 0


def _preview(depths: dict[str, np.ndarray], capture_id: str) -> np.ndarray:
    from rigdata.viz.previews import colorize_depth, fit_width, label, tile_grid, titled

    tiles = [
        label(fit_width(colorize_depth(d), 320), f"{v} depth") for v, d in sorted(depths.items())
    ]
    return titled(
        tile_grid(tiles, cols=5, width=320),
        f"{capture_id}: MVS depth (inverse depth, 0.2 m red .. 100 m blue; black = unknown)",
    )


def run(
    config: MvsConfig,
    work: str | Path,
    *,
    capture: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> MvsResult:
    """Depth for every registered view into ``WORK/mvs`` (needs ``WORK/sfm``)."""
    if capture is None:
        raise InputError("mvs needs the capture folder", work)
    cap = load_capture(capture)
    work = Path(work)
    lay = WorkLayout(work)
    calib_path = lay.calibration
    if not calib_path.is_file():
        raise InputError("no SfM result: run `rigdata sfm` (or build-gt) first", calib_path)
    calib = load_calibration(calib_path)
    inputs = capture_inputs(cap) | lay.keyed(calib_path)
    if rec := reuse(SPEC, work, config, inputs, force):
        depth = {v: lay.depth(v) for v in rec["stats"]["views"]}
        return MvsResult(work=work, depth=depth, stats=rec["stats"], reused=True)
    if config.backend == Backend.TORCH:
        check_torch_device(config.device)
    cams = mvs_cameras(cap, calib, config)
    if cams:  # the real views and sizes (native sizes included), before any work
        big = max(cams.values(), key=lambda c: c.width * c.height)
        check_memory(config, len(cams), big.width, big.height)
    with StageWriter(SPEC, work, config, inputs, cap.capture_id) as w:
        views = _usable_views(cap, calib, w)
        out, stats = _sweep_all(config, cap, views, cams, calib, w, lay, progress)
        rec = w.commit(stats)
    return MvsResult(work=work, depth={v: lay.depth(v) for v in out}, stats=rec["stats"])


def _usable_views(cap: Capture, calib: dict, w: StageWriter) -> list:
    """The views swept: registered by SfM and not blank (the others are recorded as skipped)."""
    for v in cap.views:
        if v.id in cap.blank:
            w.skip(v.id, "blank image (near-constant): no depth, and not used as a source view")
        elif v.id not in calib:
            w.skip(v.id, "not registered by SfM: no depth")
    views = [v for v in cap.views if v.id in calib and v.id not in cap.blank]
    if len(views) < 2:
        raise InputError(
            f"MVS needs at least 2 registered views, have {len(views)}",
            WorkLayout(w.work).calibration,
        )
    return views


def _sweep_all(config: MvsConfig, cap: Capture, views, cams, calib, w, lay, progress: bool):
    """Every view's sweep (on threads, longest first), its maps written into the stage's
    temporary folder: ``({view: depth (H, W) float32 m}, the stage's stats)``."""
    calib_path = lay.calibration
    t_start = time.perf_counter()
    gray, color = {}, {}
    for v in views:  # each image read once: its grey, and its colours for the aggregation
        rgb = read_image(v.image)
        gray[v.id] = undistort_gray(
            prepare_gray(rgb, (cams[v.id].width, cams[v.id].height)),
            undistort_map(calib[v.id][0], cams[v.id]),
        )
        if config.sgm_paths and config.sgm_color:
            color[v.id] = _color_small(rgb, cams[v.id])
    out, per_view = {}, {}
    t_prep = time.perf_counter() - t_start
    profile = dict.fromkeys(("warp", "cost", "aggregate", "filter", "argmin", "sgm"), 0.0)

    def sources(v):
        srcs = [(gray[s.id], cams[s.id], calib[s.id][1]) for s in views if s.id != v.id]
        if config.max_neighbors:
            c0 = calib[v.id][1].center
            srcs.sort(key=lambda s: np.linalg.norm(s[2].center - c0))
            srcs = srcs[: config.max_neighbors]
        return srcs

    def sweep(v):
        srcs = sources(v)
        extras: dict = {"started": time.perf_counter() - t_start}
        settings = scaled_window(config, cams[v.id].width / v.width)
        # a view with a single source (a two-view capture) gets the distinctiveness and texture
        # maps whatever mvs.distinctiveness says: the two-view confidence's inputs (issue 27)
        maps = config.distinctiveness or (len(srcs) == 1 and config.backend != Backend.TORCH)
        if maps and not settings.distinctiveness:
            settings = dataclasses.replace(settings, distinctiveness=True)
        guide = _color_guide(color[v.id], calib[v.id][0], cams[v.id]) if v.id in color else None
        depth, best, _ = sweep_view(
            gray[v.id], cams[v.id], calib[v.id][1], srcs, settings, extras=extras, sgm_guide=guide
        )
        # what the capture says to leave unknown (glass, mirrors): no depth there, so no
        # confidence, no disparity, and no support for another view's depth either
        unknown = unknown_on_grid(v, calib[v.id][0], cams[v.id])
        if unknown is not None:
            depth[unknown] = 0.0
            extras["unknown_fraction"] = float(unknown.mean())
        if maps:  # the two-view confidence's local texture
            extras["texture"] = local_std(gray[v.id], config.zncc_window)
        extras["finished"] = time.perf_counter() - t_start
        return depth, best, extras

    bar = tqdm(total=len(views), desc=f"mvs {cap.capture_id}", unit="view", disable=not progress)
    work_est = (
        [sweep_work(cams[v.id], calib[v.id][1], sources(v), config) for v in views]
        if config.backend == Backend.NUMBA
        else None
    )
    for v, (depth, best, extras) in sweep_views(
        views, sweep, views_at_once(config, cams), work_est
    ):
        bar.update()
        # a sanity check of the result: never written, never packed
        if not np.all(np.isfinite(depth)):
            raise StageError(
                f"mvs: view {v.id}: the plane sweep gave non-finite depth "
                f"({int((~np.isfinite(depth)).sum())} pixels); check the [mvs] settings",
                calib_path,
            )
        for phase, sec in extras.get("timings", {}).items():
            profile[phase] += sec
        _write_view(w, lay, v.id, depth, best, extras)
        out[v.id] = depth
        per_view[v.id] = {
            # the sweep's start and end, seconds since the stage began
            "sweep_s": [round(extras["started"], 2), round(extras["finished"], 2)],
            "known_fraction": float((depth > 0).mean()),
            "median_best_cost": float(np.median(best[depth > 0])) if (depth > 0).any() else None,
        }
        if "unknown_fraction" in extras:  # the share of the view its unknown mask covers
            per_view[v.id]["unknown_mask_fraction"] = round(extras["unknown_fraction"], 5)
    write_json(
        w.out(lay.mvs_cameras),
        {
            # a distorted view's entry names the lens model its image was undistorted from
            v: c.to_json()
            | ({"undistorted_from": calib[v][0].to_json()} if calib[v][0].is_distorted else {})
            for v, c in cams.items()
        },
    )
    bar.close()
    write_png(w.out(lay.preview(STAGE)), _preview(out, cap.capture_id))
    stats = {
        "views": [v.id for v in views],
        "per_view": per_view,
        "size": [config.width or None, config.height or None],
        # seconds per phase of the sweep over every view and plane (warp: the homography
        # warps; cost: SAD or ZNCC per source view; aggregate: the mean or best-fraction
        # over the views; filter: the bilateral filter; argmin: the running minimum and
        # the distinctiveness), and reading + undistorting the images; with views swept
        # at once (the numba backend on several threads) the phases sum over the threads
        "profile_s": {"read": round(t_prep, 2)} | {k: round(v, 2) for k, v in profile.items()},
    }
    return out, stats


def _write_view(w: StageWriter, lay: WorkLayout, vid: str, depth, best, extras: dict) -> None:
    write_exr(w.out(lay.depth(vid)), depth)
    write_exr(w.out(lay.cost(vid)), best)
    if "distinct" in extras:
        write_exr(w.out(lay.distinct(vid)), extras["distinct"])
    if "texture" in extras:
        write_exr(w.out(lay.texture(vid)), extras["texture"])


SPEC = Stage(STAGE, MvsConfig, run, ALGORITHM)
