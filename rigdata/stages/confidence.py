"""Confidence stage: multi-view consistency of the MVS depth (paper supplement A.2).

Formula in :mod:`rigdata.geometry.consistency` (``confidence.backend = "numba"`` or
``"reference"``; ``"torch"``: :mod:`rigdata.geometry.torch_consistency`). Output ``WORK/confidence/conf_<view>.exr``
(0..1, at the MVS resolution), ``preview.png``, ``stage.json``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rigdata.checks import Backend, check_device, check_range, check_torch_device, config_error
from rigdata.errors import InputError
from rigdata.geometry.camera import PinholeCamera
from rigdata.geometry.consistency import (
    confident_speckles,
    free_space_violation,
    kth_pair_product,
    pair_consistency,
    pair_consistency_numpy,
    top2_product_diverse,
)
from rigdata.geometry.depth_edges import near_depth_edge, plane_spacing
from rigdata.io.calibration import load_calibration
from rigdata.io.images import read_exr, write_exr, write_png
from rigdata.io.jsonio import read_json
from rigdata.io.layout import WorkLayout
from rigdata.stages.common import Stage, StageResult, StageWriter, reuse

__all__ = [
    "ConfidenceConfig",
    "ConfidenceResult",
    "near_depth_edge",
    "run",
    "view_confidence",
]

log = logging.getLogger(__name__)
STAGE = "confidence"
#: the version of this stage's algorithm: bump it on any change of what it computes
# 7: confident speckles unknown (speckle_area); 6: more partners where SfM flagged the timing;
# 5: the two-view model's left-right error in px (4: two_view_model; 3: conf_preband_<view>.exr
# with an edge band)
ALGORITHM = "7"


@dataclass(frozen=True, kw_only=True)
class ConfidenceConfig:
    """``[confidence]``.

    ``sigma_px``: sigma of the consistency Gaussian, pixels. ``min_baseline_m``: views
    closer than this to the reference (e.g. the same phone's other camera, 1-2 cm away)
    are left out: their tiny baseline makes even a wrong depth look consistent. 0 keeps
    every view, as the paper does. ``min_baseline_angle_deg``: the two consistencies whose
    product is the confidence must come from views with baselines at least this far apart
    in direction (:func:`~rigdata.geometry.consistency.top2_product_diverse`); 0 = the
    paper's two largest, whatever their direction. ``min_distinctiveness``: a pixel whose
    cost curve has a second minimum nearly as low as the winner's is not trusted: the
    confidence is multiplied by ``min(1, d / min_distinctiveness)``, ``d = 1 - m1 / m2`` from
    the MVS's two smallest local minima (Hu & Mordohai, PAMI 2012, the peak ratio; needs
    ``mvs.distinctiveness``). Views can agree on the same wrong plane on a textureless or
    repeated surface; its cost curve is flat or has several equal minima. 0 = off (the paper).
    """

    # rigdata's default 1.5 (issue 27: +1.5 points of all-view coverage on the tuning and the
    # held-out captures at the same share within one plane; C >= 0.5 from two equally
    # consistent partners then needs each within 1.25 px, COLMAP's fusion uses 1 px and 1 %
    # depth); the paper (du2net.toml): 1
    sigma_px: float = 1.5
    min_baseline_m: float = 0.05  # rigdata default (the same phone's other camera); paper: 0
    min_baseline_angle_deg: float = 0.0
    min_distinctiveness: float = 0.0
    # how many partner views must agree: the confidence is the product of the (k-1)-th and
    # k-th largest consistencies (rigdata.geometry.consistency.kth_pair_product; a count of
    # consistent views as COLMAP's fusion has one). 2 = the paper's two largest.
    # ``min_partners_timing`` is k for a capture whose timing SfM flagged (calibration.json
    # stats.timing_flags: the exposures spread beyond sfm.max_sync_spread_ms, or the rig moved
    # during the rolling-shutter readout): whatever moved sits in a different place in each
    # phone's image, and two partners agree on a wrong depth there more often than three
    # (issue 26: on tuning captures with +-10 ms trigger offsets, the confident pixels more
    # than one plane off halved). 0 = min_partners for every capture. min_baseline_angle_deg
    # applies to the two-partner rule only. pipelines/rigdata-sgm.toml: 3, and 4 where the
    # timing is flagged (issue 27, stop 50: with the semi-global aggregation, mvs.sgm_paths, a
    # surface wrong alike in two views is not rare, 0.987 -> 0.990 of the confident pixels
    # within one plane on the tuning captures)
    min_partners: int = 2
    min_partners_timing: int = 3
    # a pixel whose 3D point lies in space that at least this many partners saw through, each
    # confident (C >= free_space_min_conf) of a surface beyond it by more than
    # free_space_margin_planes of the MVS's plane spacings (in inverse depth), is unknown: a
    # free-space violation (Merrell et al. 2007, visibility-based fusion;
    # rigdata.geometry.consistency.free_space_violation). Evidence the consistency cannot
    # give: an object that moved between two phones' exposures, seen there by one and through
    # by the other. 0 = off
    free_space_violations: int = 0
    free_space_margin_planes: float = 2.0
    free_space_min_conf: float = 0.5
    # confident segments (4-connected pixels at C >= 0.5 whose neighbours' inverse depths differ
    # by at most speckle_max_jump_planes planes) smaller than speckle_area of the view's pixels
    # are unknown: the speckle filter of stereo post-processing (Hirschmueller 2008;
    # rigdata.geometry.consistency.confident_speckles), for views with two partners or more.
    # rigdata's default 1e-4 (76 px of a 1008 x 756 map; tuning captures: 3-7 % fewer confident
    # wrong pixels for 0.1-0.35 points of coverage, the centre right view's MAE -3 ... -11 %;
    # docs/measurements.md, "Confident speckles"); 0 = off (the paper, du2net*.toml)
    speckle_area: float = 1e-4
    speckle_max_jump_planes: float = 2.0
    # a band of edge_band_px pixels around each depth discontinuity of the view's own depth map
    # (inverse depth jumping by more than edge_jump_planes planes within the band) is unknown:
    # a window cost and the bilateral aggregation spread the nearer surface over the farther
    # one there ("foreground fattening", Scharstein & Szeliski 2002), and the views agree on it.
    # 0 = off (the paper); rigdata's default 5
    edge_band_px: int = 5
    edge_jump_planes: float = 4.0
    # the band's width on the far side of the jump (the background's pixels next to it), at
    # most edge_band_px: fattening gives *background* pixels the *foreground's* depth, so the
    # pixels it makes wrong are on the near side of the jump in the depth map; the far side's
    # are mostly right (measured: 89 % of the confident far-side band pixels within one plane,
    # README "Denser ground truth"). Equal to edge_band_px = the band on both sides (issue 9).
    edge_band_far_px: int = 5
    # edge_band_confirm: a pixel of the band keeps a confidence when the partners confirm it
    # from *outside their own bands*: its confidence there is the lower of the usual one and
    # the same rule computed with every partner's band pixels unknown, with
    # edge_band_confirm_partners partners required (at least min_partners). Fattening is a
    # halo at the foreground's depth that every view has beside the same silhouette, so the
    # partners' support for it comes from their own halos, which this leaves out (support
    # from independent, reliable pixels only, as fusion counts consistent views: Merrell et
    # al. 2007; Schoenberger et al. 2016). The pixels within edge_band_core_px of the jump
    # (a (2r+1)^2 window's inverse-depth range above edge_jump_planes) stay unknown: the jump
    # itself, where the window cost straddles both surfaces. rigdata's default: on, core 2 px,
    # 3 partners (issue 27, stop 49: +4.5 ... +5.2 points of all-view coverage and +4.8 ...
    # +6.2 of the centre right view's on four tuning captures at the same exactness;
    # docs/measurements.md, "Edge bands confirmed from outside"). False = the whole band
    # unknown (issue 9)
    edge_band_confirm: bool = True
    edge_band_core_px: int = 2
    edge_band_confirm_partners: int = 3
    # a view with a single partner (a two-view capture) gets, instead of the square of its one
    # consistency cut to 0 in the edge band, the probability that its disparity is within 1 px
    # predicted from its left-right error, peak ratio, local texture and distance to a depth
    # edge (rigdata.geometry.two_view_confidence; the MVS writes its inputs for a view with a
    # single source): "builtin" = the model fitted on simulated pairs (`rigdata bench
    # two-view`; rigdata's default, issue 27), or the path of a model JSON that command wrote;
    # "" = off (the square rule, the du2net pipelines)
    two_view_model: str = "builtin"
    # "numba": the fused consistency kernel; "reference": the numpy formulation it replaced
    # (the same values to float rounding; kept to measure against, `rigdata bench gt --time`);
    # "torch": the same formulas in torch on ``device`` ("cpu", "cuda" or "cuda:N"), e.g.
    # with the MVS's torch backend on a GPU (rigdata.geometry.torch_consistency)
    backend: Backend = Backend.NUMBA
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.backend not in tuple(Backend):  # a config built in code, not through build()
            raise config_error(
                "confidence", "backend", self.backend, 'must be "numba", "reference" or "torch"'
            )
        check_device("confidence", self.device, self.backend)
        check_range(
            "confidence",
            self,
            positive=("sigma_px",),
            non_negative=(
                "min_baseline_m",
                "min_distinctiveness",
                "edge_band_px",
                "edge_band_far_px",
                "edge_band_core_px",
                "edge_jump_planes",
                "free_space_violations",
                "free_space_margin_planes",
                "free_space_min_conf",
                "speckle_area",
                "speckle_max_jump_planes",
            ),
            at_least={
                "min_baseline_angle_deg": 0,
                "min_partners": 2,
                "min_partners_timing": 0,
                "edge_band_confirm_partners": 2,
            },
            at_most={
                "min_baseline_angle_deg": 90,
                "sigma_px": 100,
                "min_baseline_m": 100,
                "min_distinctiveness": 1,
                "edge_band_px": 64,  # a band wider than this leaves no depth at all
                "edge_band_far_px": 64,
                "edge_band_core_px": 64,
                "edge_jump_planes": 1024,
                "min_partners": 16,
                "min_partners_timing": 16,
                "edge_band_confirm_partners": 16,
                "free_space_violations": 16,
                "free_space_margin_planes": 1024,
                "speckle_area": 0.5,
                "speckle_max_jump_planes": 1024,
                "free_space_min_conf": 1,
            },
        )
        if 0 < self.min_partners_timing < 2:
            raise config_error(
                "confidence",
                "min_partners_timing",
                self.min_partners_timing,
                "must be 0 (as min_partners) or at least 2",
            )


@dataclass(frozen=True, kw_only=True)
class ConfidenceResult(StageResult):
    conf: dict[str, Path]


def run(
    config: ConfidenceConfig,
    work: str | Path,
    *,
    capture: str | Path | None = None,
    force: bool = False,
    progress: bool = True,
) -> ConfidenceResult:
    """Multi-view consistency confidence of every view with depth into ``WORK/confidence``
    (from ``WORK/mvs``; ``capture`` is not read)."""
    work = Path(work)
    lay = WorkLayout(work)
    mvs_rec = lay.record("mvs")
    if not mvs_rec.is_file():
        raise InputError("no MVS result: run build-gt first", mvs_rec)
    mvs_doc = read_json(mvs_rec)
    views = mvs_doc["stats"]["views"]
    mvs_cfg = mvs_doc["config"]
    inputs = lay.keyed(lay.calibration, lay.mvs_cameras, *(lay.depth(v) for v in views))
    if config.min_distinctiveness > 0:
        missing = [lay.distinct(v) for v in views if not lay.distinct(v).is_file()]
        if missing:
            raise InputError(
                "confidence.min_distinctiveness needs the MVS's distinctiveness maps: set "
                "mvs.distinctiveness = true and rebuild",
                missing[0],
            )
        inputs |= lay.keyed(*(lay.distinct(v) for v in views))
    model, maps = None, set()
    if config.two_view_model:
        model, model_inputs = _load_model(config.two_view_model)
        # the model's inputs: the MVS writes them for a view swept against a single source
        # (and for every view with mvs.distinctiveness); a one-partner view without them
        # keeps the square rule, with a warning
        maps = {
            v
            for v in views
            if all(p.is_file() for p in (lay.distinct(v), lay.texture(v), lay.cost(v)))
        }
        inputs |= lay.keyed(
            *(p for v in sorted(maps) for p in (lay.distinct(v), lay.texture(v), lay.cost(v)))
        )
        inputs |= model_inputs
    if rec := reuse(SPEC, work, config, inputs, force):
        conf = {v: lay.conf(v) for v in views}
        return ConfidenceResult(work=work, conf=conf, stats=rec["stats"], reused=True)
    if config.backend == "torch":
        check_torch_device(config.device, "confidence.device")
    calib = load_calibration(lay.calibration)
    k, timing = partners_required(config, lay.calibration)
    cams = {v: PinholeCamera.from_json(d) for v, d in read_json(lay.mvs_cameras).items()}
    depth = {v: read_exr(lay.depth(v)) for v in views}
    depth_t = None
    if config.backend == "torch":
        import torch

        dev = torch.device(config.device)
        depth_t = {v: torch.as_tensor(d, device=dev) for v, d in depth.items()}
    bands, outside, outside_t = None, None, None
    if config.edge_band_px > 0 and config.edge_band_confirm:
        # every view's band first: a view's band pixels are confirmed by its partners' depths
        # outside their own bands
        bands = {v: _band(config, v, depth, depth_t, mvs_cfg) for v in views}
        outside = {v: np.where(bands[v], 0, depth[v]).astype(np.float32) for v in views}
        if depth_t is not None:
            outside_t = {v: torch.as_tensor(d, device=dev) for v, d in outside.items()}
    with StageWriter(SPEC, work, config, inputs) as w:
        out, per_view, partners = {}, {}, {}
        for v in tqdm(views, desc="confidence", unit="view", disable=not progress):
            others, conf, rule = _consistency(config, v, views, calib, cams, depth, depth_t, k)
            confirmed = {}
            if model is not None and len(others) == 1 and v in maps:
                conf, rule = _two_view(config, model, lay, w, v, conf, depth[v], mvs_cfg)
            else:
                conf_x = None
                if bands is not None and len(others) >= 2:
                    _, conf_x, _ = _consistency(
                        config,
                        v,
                        views,
                        calib,
                        cams,
                        depth,
                        depth_t,
                        max(k, config.edge_band_confirm_partners),
                        outside,
                        outside_t,
                    )
                if model is not None and len(others) == 1:
                    log.warning(
                        "confidence: view %s has one partner but no distinctiveness and texture "
                        "maps (the MVS writes them for a view with a single source view, or "
                        'with mvs.distinctiveness; not with mvs.backend = "torch"): the square '
                        "rule, not confidence.two_view_model",
                        v,
                    )
                conf, confirmed = _gate(
                    config,
                    lay,
                    w,
                    v,
                    conf,
                    depth,
                    depth_t,
                    mvs_cfg,
                    bands[v] if bands is not None else None,
                    conf_x,
                )
            if len(others) < 2:
                log.warning(
                    "confidence: view %s has %d partner view(s) (the paper's rule needs 2%s): %s",
                    v,
                    len(others),
                    f" at least {config.min_baseline_m} m away" if config.min_baseline_m else "",
                    rule,
                )
            out[v] = conf
            partners[v] = others
            per_view[v] = {"partners": len(others), "rule": rule} | confirmed
        spacing = plane_spacing(mvs_cfg)
        if config.free_space_violations > 0:
            margin = config.free_space_margin_planes * spacing
            out = _free_space(config, views, partners, out, depth, cams, calib, per_view, margin)
        if config.speckle_area > 0:
            out = _speckles(config, views, partners, out, depth, spacing, per_view)
        for v in views:
            write_exr(w.out(lay.conf(v)), out[v])
            per_view[v] |= {
                "coverage_0.5": float((out[v] >= 0.5).mean()),
                "mean": float(out[v].mean()),
            }
        write_png(w.out(lay.preview(STAGE)), _preview(out, depth))
        rec = w.commit(
            {
                "per_view": per_view,
                "mean_coverage_0.5": float(np.mean([p["coverage_0.5"] for p in per_view.values()])),
                # the partners that must agree (confidence.min_partners, or min_partners_timing
                # where SfM flagged the capture's timing) and whether it was flagged
                "partners_required": k,
                "timing_flagged": timing,
            }
        )
    return ConfidenceResult(work=work, conf={v: lay.conf(v) for v in out}, stats=rec["stats"])


def _free_space(
    config: ConfidenceConfig, views, partners, conf, depth, cams, calib, per_view, margin: float
):
    """Every view's confidence set to 0 where at least ``free_space_violations`` of its
    partners saw through its point (:func:`rigdata.geometry.consistency.free_space_violation`),
    the partners' confidence before this pass being the evidence, ``margin`` in inverse depth
    (1/m); a one-partner view is left as it is. Records each view's ``free_space_removed``
    (the share of its pixels at C >= 0.5 that this removed)."""
    out = {}
    for v in views:
        if len(partners[v]) < 2:
            out[v] = conf[v]
            continue
        count = np.zeros(depth[v].shape, np.uint8)
        for o in partners[v]:
            count += free_space_violation(
                depth[v],
                cams[v],
                calib[v][1],
                depth[o],
                conf[o],
                cams[o],
                calib[o][1],
                margin,
                config.free_space_min_conf,
            )
        bad = count >= config.free_space_violations
        out[v] = np.where(bad, np.float32(0), conf[v]).astype(np.float32)
        per_view[v]["free_space_removed"] = float((bad & (conf[v] >= 0.5)).mean())
    return out


def _speckles(config: ConfidenceConfig, views, partners, conf, depth, spacing: float, per_view):
    """Every multi-partner view's confident speckles
    (:func:`rigdata.geometry.consistency.confident_speckles`, ``spacing`` the MVS's plane
    spacing, 1/m) set to 0; a one-partner view keeps the two-view model's calibrated C.
    Records each view's ``speckles_removed`` (the share of its pixels)."""
    out = dict(conf)
    for v in views:
        if len(partners[v]) < 2:
            continue
        speck = confident_speckles(
            depth[v], conf[v] >= 0.5, spacing, config.speckle_area, config.speckle_max_jump_planes
        )
        out[v] = np.where(speck, np.float32(0), conf[v]).astype(np.float32)
        per_view[v]["speckles_removed"] = float(speck.mean())
    return out


def partners_required(config: ConfidenceConfig, calibration: Path) -> tuple[int, bool]:
    """How many partners must agree for this capture, and whether SfM flagged its timing
    (``stats.timing_flags`` of ``calibration.json``, written by ``rigdata sfm``)."""
    doc = read_json(calibration)
    stats = doc.get("stats") if isinstance(doc, dict) else None
    timing = bool(isinstance(stats, dict) and stats.get("timing_flags"))
    if timing and config.min_partners_timing:
        return max(config.min_partners, config.min_partners_timing), True
    return config.min_partners, timing


def _consistency(
    config: ConfidenceConfig,
    v: str,
    views,
    calib,
    cams,
    depth,
    depth_t,
    k: int,
    partner_depth=None,
    partner_depth_t=None,
):
    """View ``v``'s partners (the views at least ``min_baseline_m`` away), its confidence from
    their consistencies (numba, numpy or torch: ``depth_t`` holds the depth tensors with
    torch) with ``k`` partners required, and the rule used. ``partner_depth`` /
    ``partner_depth_t`` (view -> depth; None = ``depth`` / ``depth_t``): the partners' depths
    to check against (the edge band's confirmation: their band pixels unknown)."""
    pd = depth if partner_depth is None else partner_depth
    pd_t = depth_t if partner_depth_t is None else partner_depth_t
    c0 = calib[v][1].center
    others = [
        o
        for o in views
        if o != v and np.linalg.norm(calib[o][1].center - c0) >= config.min_baseline_m
    ]
    baselines = [calib[o][1].center - c0 for o in others]
    if depth_t is not None:
        conf, rule = _view_confidence_torch(
            config, v, others, baselines, depth_t, cams, calib, k, pd_t
        )
    else:
        pair = pair_consistency if config.backend == "numba" else pair_consistency_numpy
        cs = [
            pair(depth[v], cams[v], calib[v][1], pd[o], cams[o], calib[o][1], config.sigma_px)
            for o in others
        ]
        conf, rule = view_confidence(
            cs, baselines, config.min_baseline_angle_deg, depth[v].shape, k
        )
    return others, conf, rule


def _band(config: ConfidenceConfig, v: str, depth, depth_t, mvs_cfg: dict, band_px=None):
    """(H, W) bool: view ``v``'s band around depth edges (``edge_band_px`` wide, the far side
    ``edge_band_far_px``; ``band_px`` given: that width on both sides), numpy or torch."""
    px = config.edge_band_px if band_px is None else band_px
    far = config.edge_band_far_px if band_px is None else None
    if depth_t is not None:
        from rigdata.geometry.torch_consistency import near_depth_edge_torch

        edge = near_depth_edge_torch(depth_t[v], mvs_cfg, px, config.edge_jump_planes, far)
        return edge.cpu().numpy()
    return near_depth_edge(depth[v], mvs_cfg, px, config.edge_jump_planes, far)


def _gate(
    config: ConfidenceConfig,
    lay,
    w,
    v: str,
    conf,
    depth,
    depth_t,
    mvs_cfg: dict,
    edge=None,
    conf_x=None,
):
    """The confidence gated by the distinctiveness (``min_distinctiveness``) and cut to 0 in the
    band around depth edges (``edge_band_px``; the confidence before the band is written as
    ``conf_preband_<view>.exr``); with ``conf_x`` (the confidence from the partners' depths
    outside their bands, ``edge_band_confirm``) the band outside its core keeps the lower of
    the two. ``edge``: the view's band if already computed. Returns (confidence, stats: the
    band's share of the view's pixels and the share of them confirmed at C >= 0.5)."""
    gate = None
    if config.min_distinctiveness > 0:
        d = read_exr(lay.distinct(v))
        gate = np.clip(d / config.min_distinctiveness, 0, 1)
        conf = (conf * gate).astype(np.float32)
    stats = {}
    if config.edge_band_px > 0:
        write_exr(w.out(lay.conf_preband(v)), conf)
        if edge is None:
            edge = _band(config, v, depth, depth_t, mvs_cfg)
        if conf_x is None:
            return (conf * ~edge).astype(np.float32), stats
        if gate is not None:
            conf_x = conf_x * gate
        core = (
            _band(config, v, depth, depth_t, mvs_cfg, config.edge_band_core_px)
            if config.edge_band_core_px > 0
            else np.zeros_like(edge)
        )
        kept = np.where(core, 0, np.minimum(conf, conf_x))
        n = int(edge.sum())
        stats = {
            "edge_band_fraction": n / edge.size,
            "edge_band_confirmed": float((kept[edge] >= 0.5).sum() / n) if n else 0.0,
        }
        conf = np.where(edge, kept, conf).astype(np.float32)
    return conf, stats


def _load_model(name: str) -> tuple[dict, dict[str, Path]]:
    """The two-view model ``confidence.two_view_model`` names ("builtin" or a JSON path) and
    the files to key the stage's reuse on (the JSON; none for the built-in one)."""
    from rigdata.geometry import two_view_confidence as tvc

    if name == "builtin":
        from importlib.resources import files

        return tvc.builtin_model(), {
            "two_view_model": Path(str(files("rigdata").joinpath("data/two_view_model.json")))
        }
    path = Path(name)
    doc = read_json(path, limit=1 << 20)
    need = ("features", "coef", "bins", "tables", "bias", "tol_px")
    bad = [k for k in need if not isinstance(doc, dict) or k not in doc]
    if bad or tuple(doc.get("features", ())) != tvc.FEATURES:
        raise InputError(
            "confidence.two_view_model: not a two-view model of this rigdata "
            f"({'missing ' + ', '.join(bad) if bad else 'other features'}); "
            "write one with `rigdata bench two-view`",
            path,
        )
    if problem := _model_problem(doc, len(tvc.FEATURES)):
        raise InputError(f"confidence.two_view_model: {problem}", path)
    return doc, {"two_view_model": path}


def _model_problem(doc: dict, n: int) -> str | None:
    """What is wrong with a two-view model's numbers (``n`` features), or None."""

    def finite(xs) -> bool:
        try:
            a = np.asarray(xs, np.float64)
        except (TypeError, ValueError):
            return False
        return a.ndim == 1 and bool(np.all(np.isfinite(a)))

    if not (isinstance(doc["coef"], list) and len(doc["coef"]) == n and finite(doc["coef"])):
        return f"coef must be {n} finite numbers"
    if not finite([doc["bias"]]) or isinstance(doc["bias"], bool):
        return "bias must be a finite number"
    if not (isinstance(doc["bins"], list) and isinstance(doc["tables"], list)):
        return "bins and tables must be lists"
    if len(doc["bins"]) != n or len(doc["tables"]) != n:
        return f"bins and tables must hold {n} lists each"
    for j, (e, t) in enumerate(zip(doc["bins"], doc["tables"])):
        if not (isinstance(e, list) and isinstance(t, list)) or len(e) > 1000:
            return f"feature {j}: bins and tables must be lists (at most 1000 edges)"
        if (e or t) and not (finite(e) and finite(t) and len(t) == len(e) + 1):
            return f"feature {j}: a table needs one finite term per bin ({len(e) + 1})"
        if e and np.any(np.diff(np.asarray(e, np.float64)) <= 0):
            return f"feature {j}: bin edges must increase"
    return None


RULE_TWO_VIEW = "one partner: the calibrated two-view model (confidence.two_view_model)"


def _two_view(config: ConfidenceConfig, model: dict, lay, w, v: str, conf, depth, mvs_cfg: dict):
    """A one-partner view's confidence from the two-view model (``conf`` is the square of its
    one consistency; written as ``conf_preband_<view>.exr`` with a band, as the square rule
    would have it). Returns (confidence (H, W) float32, the rule)."""
    from rigdata.geometry import two_view_confidence as tvc

    if config.edge_band_px > 0:
        write_exr(w.out(lay.conf_preband(v)), conf)
    spacing = plane_spacing(mvs_cfg)
    feats = tvc.features(
        np.sqrt(np.maximum(conf, 0)),
        config.sigma_px,
        read_exr(lay.distinct(v)),
        read_exr(lay.texture(v)),
        depth,
        spacing,
        max(1, config.edge_band_px),
        config.edge_jump_planes,
        read_exr(lay.cost(v)),
    )
    return tvc.predict(model, feats, depth > 0), RULE_TWO_VIEW


RULES = (
    "no partner: confidence 0 (unknown)",
    "one partner: the square of its consistency",
    "product of the two largest consistencies",
)


def _view_confidence_torch(
    config, v, others, baselines, depth_t, cams, calib, k: int = 2, partner_t=None
):
    """:func:`view_confidence` of view ``v`` from its partners ``others`` in torch on the
    device of ``depth_t`` (view -> (H, W) float32 depth tensor; ``partner_t``: the partners'
    depths, None = ``depth_t``); the confidence comes back as a numpy array, with the rule."""
    partner_t = depth_t if partner_t is None else partner_t
    import torch

    from rigdata.geometry.torch_consistency import (
        kth_pair_product_torch,
        pair_consistency_torch,
        top2_product_torch,
    )

    d = depth_t[v]
    cs = [
        pair_consistency_torch(
            d, cams[v], calib[v][1], partner_t[o], cams[o], calib[o][1], config.sigma_px
        )
        for o in others
    ]
    if len(cs) >= 2 and min(k, len(cs)) > 2:
        conf = kth_pair_product_torch(torch.stack(cs), k)
    elif len(cs) >= 2:
        conf = top2_product_torch(torch.stack(cs), baselines, config.min_baseline_angle_deg)
    elif len(cs) == 1:
        conf = cs[0] * cs[0]
    else:
        conf = torch.zeros_like(d)
    return conf.cpu().numpy().astype(np.float32), _rule(len(cs), k)


def _rule(n: int, k: int) -> str:
    """The rule's name for a view with ``n`` partners and ``k`` required."""
    kk = min(k, n)
    if n >= 2 and kk > 2:
        return f"product of the {kk - 1}th and {kk}th largest consistencies ({kk} partners agree)"
    return RULES[min(n, 2)]


def view_confidence(
    cs: list[np.ndarray],
    baselines: list[np.ndarray],
    min_angle_deg: float,
    shape: tuple[int, int],
    k: int = 2,
) -> tuple[np.ndarray, str]:
    """The confidence of one view from its consistencies ``cs`` with its partner views, and
    the rule used.

    * two partners or more: the product of the two largest consistencies (paper A.2), with
      ``min_angle_deg`` the second from a differently directed baseline; with ``k`` > 2
      partners required, the product of the (k-1)-th and k-th largest (all partners where
      there are fewer than ``k``; :func:`~rigdata.geometry.consistency.kth_pair_product`);
    * one partner (a two-view capture): the square of its consistency. That is the
      left-right check of two-view stereo, held to the same bar as two partners that agree
      equally well: C >= 0.5 needs a reprojection within 0.83 sigma, as two partners each
      within 0.83 sigma would give. A single check is weaker evidence than two: the rule is
      recorded per view (``stats.per_view.<view>.rule``) and a warning names the view;
    * no partner: 0 everywhere (unknown).
    """
    if len(cs) >= 2 and min(k, len(cs)) > 2:
        return kth_pair_product(cs, k), _rule(len(cs), k)
    if len(cs) >= 2:
        return top2_product_diverse(cs, baselines, min_angle_deg), RULES[2]
    if len(cs) == 1:
        return (cs[0] * cs[0]).astype(np.float32), RULES[1]
    return np.zeros(shape, np.float32), RULES[0]


def _preview(conf: dict, depth: dict) -> np.ndarray:
    from rigdata.viz.previews import colorize, colorize_depth, fit_width, label, tile_grid, titled

    tiles = []
    for v in sorted(conf):
        tiles.append(label(fit_width(colorize(conf[v], 0, 1), 320), f"{v} confidence"))
    for v in sorted(conf):
        d = np.where(conf[v] >= 0.5, depth[v], 0)
        tiles.append(label(fit_width(colorize_depth(d), 320), f"{v} depth, conf>=0.5"))
    return titled(
        tile_grid(tiles, cols=5, width=320), "confidence (blue 0 .. red 1) and the confident depth"
    )


SPEC = Stage(STAGE, ConfidenceConfig, run, ALGORITHM)
