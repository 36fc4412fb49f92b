"""``rigdata bench gt``: how good the ground truth is, on a fixed list of simulated captures.

Each capture is rendered (``rigdata simulate``, kept under ``OUT/captures/`` so that the next
pipeline is measured on the very same captures), built with ``rigdata run`` (validate, sfm or
the truth calibration, mvs, confidence, rectify, occlusion; no packing) and audited against
the simulator's truth (:mod:`rigdata.audit`). Per capture, then the mean:

* all views: coverage (C >= 0.5 among the pixels with truth), the fraction of those within
  one plane of the truth, absrel;
* the centre pair, both rectified views: coverage (C >= 0.5 among the pixels with truth),
  MAE, bad-1, bad-2 on C >= 0.5 and C-weighted, the vertical error RMS;
* occlusion masks: precision and recall at C_occ >= 0.25 (mean of the two views, and of each
  view alone: ``occlusion_precision_right`` ..., the right view's C^occ_r being the mask the
  paper evaluates on and rigdata's trainer reads), and a line with both at C_occ >= 0.1, 0.25,
  0.5, 0.75, 0.9 (``occlusion_precision_at_<t>``, mean of the views; ``..._right_at_<t>``);
* sparsification of the right view: the coverage at which its most confident pixels are
  99 %, 98 %, 95 % within 1 px (:func:`rigdata.audit.sparsification`);
* wall time per stage (from the stage records);
* a picture per capture, ``OUT/<label>/errors/<capture>.png``: the right view's confident
  pixels, green within 2 px of the truth, red beyond.

The last line printed is JSON. The default seeds (9002..9009, capture 0 of each) were never
used for tuning (9000 and 9001 were, for the occlusion margin); pass ``--seeds`` to measure
others.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from pathlib import Path

import click
import numpy as np

from rigdata.io.atomic import is_rigdata_output
from rigdata.io.jsonio import read_json
from rigdata.io.layout import STAGES, RunLayout, TruthLayout, WorkLayout
from rigdata.io.ownership import check_name, remove_owned_dir
from rigdata.options import pipeline_opt, preset_opt, set_opt

__all__ = ["DEFAULT_SEEDS", "agreement", "bench_gt", "capture_metrics", "format_rows"]

log = logging.getLogger(__name__)

DEFAULT_SEEDS: tuple[int, ...] = tuple(range(9002, 9010))

# (column, key, format) of the printed table; keys of capture_metrics()
COLUMNS = [
    ("all cov", "all_coverage", ".3f"),
    ("in-plane", "all_within_plane", ".3f"),
    ("absrel", "all_absrel", ".4f"),
    ("R cov", "right_coverage", ".3f"),
    ("R MAE", "right_mae_px", ".3f"),
    ("R bad1", "right_bad1", ".3f"),
    ("R bad2", "right_bad2", ".3f"),
    ("R bad2 w", "right_bad2_weighted", ".3f"),
    ("L cov", "left_coverage", ".3f"),
    ("L MAE", "left_mae_px", ".3f"),
    ("L bad2", "left_bad2", ".3f"),
    ("vert", "vertical_rms_px", ".3f"),
    ("occ P", "occlusion_precision", ".3f"),
    ("occ R", "occlusion_recall", ".3f"),
    ("occr P", "occlusion_precision_right", ".3f"),
    ("occr R", "occlusion_recall_right", ".3f"),
    ("sp99", "right_coverage_at_99", ".3f"),
    ("sp98", "right_coverage_at_98", ".3f"),
    ("sp95", "right_coverage_at_95", ".3f"),
    ("s", "seconds_total", ".0f"),
]


def error_preview(work: Path, maps: dict) -> np.ndarray:
    """The rectified right view with its ground truth judged: green = C >= 0.5 and within 2 px,
    red = C >= 0.5 and more than 2 px off, dark = unknown (C < 0.5). RGB uint8."""
    from rigdata.io.images import read_png
    from rigdata.viz.previews import label

    img = read_png(WorkLayout(work).rectified("right"))
    img = img[..., :3] if img.ndim == 3 else np.repeat(img[..., None], 3, 2)
    m = maps["right"]
    conf_ok = m["known"] & (m["conf"] >= 0.5)
    bad = conf_ok & (np.abs(m["err"]) > 2)
    out = (img.astype(np.float32) * 0.35).astype(np.uint8)
    good = conf_ok & ~bad
    out[good] = (0.5 * img[good] + np.array([0, 110, 0])).clip(0, 255).astype(np.uint8)
    out[bad] = (255, 30, 30)
    return label(
        out,
        f"C>=0.5: green <= 2 px, red > 2 px off ({int(bad.sum())} px)",
    )


def capture_metrics(work: Path, truth_dir: Path, preview: Path | None = None) -> dict:
    """The benchmark's figures of one finished work folder (see the module docstring); with
    ``preview``, the right view's error picture (:func:`error_preview`) is written there."""
    from rigdata import audit

    rep = audit.run(work, truth_dir).sections
    if preview is not None and "rectified" in rep:
        from rigdata.io.images import write_png

        maps: dict = {}
        audit.rectified_errors(work, truth_dir, maps)
        preview.parent.mkdir(parents=True, exist_ok=True)
        write_png(preview, error_preview(work, maps))
    m: dict = {}
    mv = rep["mvs"]["summary"]
    m |= {
        "all_coverage": mv["coverage_of_truth"],
        "all_within_plane": mv["within_plane"],
        "all_absrel": mv["absrel"],
    }
    for key, mk in mv.items():  # the pixels a realism effect touched (truth/masks/)
        if key.startswith("mask_") and isinstance(mk, dict):
            m[f"{key}_all_coverage"] = mk["coverage_of_truth"]
            m[f"{key}_all_within_plane"] = mk["within_plane"]
            m[f"{key}_all_pixels"] = mk["pixels"]
    rect = rep.get("rectified")
    if rect:
        for kind, mk in rect["views"]["right"].get("masks", {}).items():
            m[f"mask_{kind}_right_coverage"] = mk["coverage"]
            m[f"mask_{kind}_right_bad2"] = mk["confident"]["bad2"]
            m[f"mask_{kind}_right_pixels"] = mk["pixels"]
        for side in ("right", "left"):
            r = rect["views"][side]
            m |= {
                f"{side}_coverage": r["coverage"],
                f"{side}_mae_px": r["confident"]["mae_px"],
                f"{side}_bad1": r["confident"]["bad1"],
                f"{side}_bad2": r["confident"]["bad2"],
                f"{side}_mae_weighted_px": r["conf_weighted"]["mae_px"],
                f"{side}_bad1_weighted": r["conf_weighted"]["bad1"],
                f"{side}_bad2_weighted": r["conf_weighted"]["bad2"],
            }
            for k, v in r["sparsification"].items():
                m[f"{side}_{k}"] = v
        m["vertical_rms_px"] = rect["summary"]["vertical_rms_px"]
        occ = rect.get("occlusion")
        if occ:
            m["occlusion_precision"] = float(
                np.nanmean([o["precision_c025"] for o in occ.values()])
            )
            m["occlusion_recall"] = float(np.nanmean([o["recall_c025"] for o in occ.values()]))
            for side, o in occ.items():
                m[f"occlusion_precision_{side}"] = o["precision_c025"]
                m[f"occlusion_recall_{side}"] = o["recall_c025"]
                for th, prec, rec in o.get("curve", []):
                    m[f"occlusion_precision_{side}_at_{th:g}"] = prec
                    m[f"occlusion_recall_{side}_at_{th:g}"] = rec
            curves = [o["curve"] for o in occ.values() if "curve" in o]
            for i, row in enumerate(curves[0] if curves else []):
                th = row[0]
                for j, what in ((1, "precision"), (2, "recall")):
                    vals = [c[i][j] for c in curves]
                    m[f"occlusion_{what}_at_{th:g}"] = (
                        float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
                    )
    lay = WorkLayout(work)
    secs = {}
    for st in STAGES:
        if lay.record(st).is_file():
            secs[st] = float(read_json(lay.record(st))["timings"]["seconds"])
    m["seconds"] = secs
    m["seconds_total"] = float(sum(secs.values()))
    return m


def _mean(rows: list[dict]) -> dict:
    out: dict = {}
    keys = {k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and k != "seed"}
    for k in sorted(keys):
        vals = [r[k] for r in rows if isinstance(r.get(k), (int, float)) and math.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    stages = {s for r in rows for s in r.get("seconds", {})}
    out["seconds"] = {
        s: float(np.mean([r["seconds"][s] for r in rows if s in r.get("seconds", {})]))
        for s in sorted(stages)
    }
    return out


def format_rows(rows: list[dict], mean: dict) -> list[str]:
    """The benchmark's table: one line per capture and the mean."""
    head = f"{'capture':26s} " + " ".join(f"{c:>8s}" for c, _, _ in COLUMNS)
    lines = [head]

    def cell(r: dict, key: str, fmt: str) -> str:
        v = r.get(key)
        return (
            f"{'-':>8s}"
            if v is None or (isinstance(v, float) and not math.isfinite(v))
            else f"{v:>8{fmt}}"
        )

    for r in rows:
        if r.get("failed"):
            lines.append(f"{r['capture']:26s} FAILED: {r['failed'][:150]}")
        else:
            lines.append(f"{r['capture']:26s} " + " ".join(cell(r, k, f) for _, k, f in COLUMNS))
    lines.append(f"{'mean':26s} " + " ".join(cell(mean, k, f) for _, k, f in COLUMNS))
    for kind in sorted({k.split("_")[1] for k in mean if k.startswith("mask_")}):

        def g(k: str, kind: str = kind) -> float:
            return mean.get(f"mask_{kind}_{k}", float("nan"))

        lines.append(
            f"on the {kind} pixels (truth/masks), mean of the captures: all views coverage "
            f"{g('all_coverage'):.3f}, within one plane {g('all_within_plane'):.3f} "
            f"({g('all_pixels'):.0f} px a capture); right view coverage {g('right_coverage'):.3f}, "
            f"bad-2 {100 * g('right_bad2'):.2f} % ({g('right_pixels'):.0f} px)"
        )
    for which, prefix in (
        ("mean of the views", "occlusion_precision_at_"),
        ("right view", "occlusion_precision_right_at_"),
        ("left view", "occlusion_precision_left_at_"),
    ):
        curve = sorted((float(k.rsplit("_", 1)[1]), k) for k in mean if k.startswith(prefix))
        if curve:
            lines.append(
                f"occlusion ({which}), mean of the captures, precision / recall at C_occ >= t: "
                + ", ".join(
                    f"t {t:g}: {mean[k]:.3f} / {mean[k.replace('precision', 'recall')]:.3f}"
                    for t, k in curve
                )
            )
    return lines


def simulate_once(
    root: Path,
    preset: str,
    seed: int,
    textures: str,
    distortion: str = "none",
    realism: str = "none",
    trigger_ms: float = 3.0,
    texture_masks: bool = False,
    shake_deg_s: float = 3.0,
    unknown_masks: tuple[str, ...] = (),
) -> Path:
    """Capture 0 of ``seed`` under ``root`` (rendered once; reused afterwards)."""
    from rigdata.sim import isp
    from rigdata.sim import simulate as sim

    lens = "" if distortion == "none" else f"-{distortion}"
    effects = isp.parse_realism(realism)
    lens += "" if not effects else "-real-" + "+".join(effects)
    if "motion" in effects and trigger_ms != 3.0:
        lens += f"-trigger{trigger_ms:g}ms"
    if "rolling" in effects and shake_deg_s != 3.0:
        lens += f"-shake{shake_deg_s:g}degs"
    lens += "-texmasks" if texture_masks else ""
    lens += ("-unknown-" + "+".join(unknown_masks)) if unknown_masks else ""
    dest = root / f"{preset}-{textures}{lens}-s{seed}"
    found = [p for p in dest.glob("*") if (p / "capture.json").is_file()] if dest.is_dir() else []
    if found:
        return found[0]
    kw = {} if textures == "noise" else {"textures": textures}
    if distortion != "none":
        kw["distortion"] = distortion
    if effects:
        kw["realism"] = ",".join(effects)
        kw["trigger_ms"] = trigger_ms
        kw["shake_deg_s"] = shake_deg_s
    if texture_masks:
        kw["texture_masks"] = True
    if unknown_masks:
        kw["unknown_masks"] = tuple(unknown_masks)
    return sim.run(dest, count=1, seed=seed, preset=preset, progress=False, **kw)[0]


def bench_gt(
    out: Path,
    seeds: tuple[int, ...] = DEFAULT_SEEDS,
    preset: str = "paper",
    pipeline: Path | None = None,
    calibration: str = "sfm",
    workers: int = 1,
    textures: str = "noise",
    overrides: tuple[str, ...] = (),
    label: str | None = None,
    echo=print,
    distortion: str = "none",
    time_against: str | None = None,
    realism: str = "none",
    trigger_ms: float = 3.0,
    texture_masks: bool = False,
    shake_deg_s: float = 3.0,
    unknown_masks: tuple[str, ...] = (),
) -> dict:
    """Build and audit capture 0 of every seed of ``seeds`` (see the module docstring) into
    ``out/<label>/``; the captures are kept in ``out/captures/``. Returns the figures.

    ``time_against`` (an ``mvs.backend``, e.g. "reference"): also build them with that
    backend into ``out/<label>-<backend>/`` and report the time ratio and the agreement
    (:func:`_time_against`)."""
    from rigdata import config

    if calibration not in ("sfm", "truth"):
        raise ValueError(f"calibration must be sfm or truth, not {calibration!r}")
    from rigdata.io.atomic import claim_output_dir
    from rigdata.sim import isp

    try:
        effects = isp.parse_realism(realism)  # an unknown effect before any work
    except ValueError as e:
        from rigdata.errors import InputError

        raise InputError(str(e)) from None
    from rigdata.sim.simulate import check_unknown_masks

    check_unknown_masks(unknown_masks, effects)
    config.build(pipeline, overrides)  # configuration errors before any work
    if time_against:  # and those of the second build (an unknown backend, say)
        config.build(pipeline, tuple(overrides) + backend_overrides(time_against))
    out = Path(out)
    # a new or empty folder, or one this benchmark made: nothing of a user's is ever removed
    claim_output_dir(out, "bench-gt", "the benchmark folder (bench gt --out)")
    label = label or (
        f"{Path(pipeline).stem if pipeline else 'defaults'}-{calibration}-{textures}"
        + ("" if distortion == "none" else f"-{distortion}")
        + ("" if not effects else "-real")
        + ("-unknown" if unknown_masks else "")
    )
    # the label names a folder inside out: one plain name, never a path out of it
    check_name(label, "the bench label (--label)")
    if time_against:
        check_name(f"{label}-{time_against}", "the bench label (--label)")
    t0 = time.perf_counter()
    caps = [
        simulate_once(
            out / "captures",
            preset,
            s,
            textures,
            distortion,
            realism,
            trigger_ms,
            texture_masks,
            shake_deg_s,
            unknown_masks,
        )
        for s in seeds
    ]
    log.info("bench gt: %d %s captures ready (%.0f s)", len(caps), preset, time.perf_counter() - t0)
    run_out = out / label
    ov = tuple(overrides) + (
        ("sfm.calibration_file=truth/calibration.json",) if calibration == "truth" else ()
    )
    rows, wall = _build(caps, seeds, run_out, pipeline, ov, workers)
    ok = [r for r in rows if not r.get("failed")]
    mean = _mean(ok)
    for line in format_rows(rows, mean):
        echo(line)
    echo(f"{len(ok)}/{len(rows)} captures built; {wall:.0f} s on {workers} worker(s) ({label})")
    result = {
        "label": label,
        "preset": preset,
        "seeds": list(seeds),
        "pipeline": str(pipeline) if pipeline else None,
        "calibration": calibration,
        "textures": textures,
        "distortion": distortion,
        "realism": list(effects),
        "trigger_ms": trigger_ms if "motion" in effects else None,
        "shake_deg_s": shake_deg_s if "rolling" in effects else None,
        "unknown_masks": list(unknown_masks),
        "overrides": list(overrides),
        "workers": workers,
        "built": len(ok),
        "captures": len(rows),
        "wall_seconds": round(wall, 1),
        "mean": mean,
        "rows": rows,
    }
    if time_against:
        result["time"] = _time_against(
            caps, seeds, run_out, pipeline, ov, workers, time_against, rows, echo
        )
    return result


def _build(
    caps, seeds, run_out: Path, pipeline, ov, workers, sfm_from: Path | None = None
) -> tuple[list[dict], float]:
    """``rigdata run`` of ``caps`` into ``run_out`` and each capture's figures; the wall time.
    ``sfm_from``: another build (a run folder) whose ``sfm`` stage each capture reuses."""
    from rigdata import runner
    from rigdata.io.atomic import claim_output_dir

    if is_rigdata_output(run_out, "run"):
        # this benchmark's own earlier build: always a fresh one (a user's file in it stays:
        # the removal is refused, naming it)
        remove_owned_dir(run_out, "the benchmark's earlier build folder")
    if sfm_from is not None:
        claim_output_dir(run_out, "run", "the benchmark's build folder")
        for cap in caps:
            src = WorkLayout(RunLayout(sfm_from).work(cap.name).root).stage("sfm")
            if src.is_dir():
                dst = WorkLayout(RunLayout(run_out).work(cap.name).root).stage("sfm")
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copytree(src, dst)
    t1 = time.perf_counter()
    res = runner.run(
        pipeline, caps, run_out, workers=workers, overrides=ov, progress=False, pack=False
    )
    wall = time.perf_counter() - t1
    by_id = {o.capture_id: o for o in res.outcomes}
    rows = []
    for cap, seed in zip(caps, seeds, strict=True):
        o = by_id.get(cap.name)
        row: dict = {"capture": cap.name, "seed": seed}
        if o is None or o.status == "failed":
            row["failed"] = o.reason if o else "not run"
        else:
            row |= capture_metrics(
                RunLayout(run_out).work(cap.name).root,
                TruthLayout.of_capture(cap).root,
                preview=run_out / "errors" / f"{cap.name}.png",
            )
        rows.append(row)
    return rows, wall


def agreement(work: Path, ref_work: Path, num_planes: int, near_m: float, far_m: float) -> dict:
    """How far two builds of one capture agree, over every view both have (all pixels):

    * ``plane``: the fraction whose MVS depth is within one plane of the other's (both
      unknown counts as agreeing, one unknown as not);
    * ``conf_class``: the fraction on the same side of confidence 0.5;
    * ``both``: the fraction with both (the target: >= 0.995);
    * ``max_plane_diff``: the largest plane difference among pixels both know."""
    from rigdata.io.images import read_exr

    a, b = WorkLayout(work), WorkLayout(ref_work)
    views = read_json(a.record("mvs"))["stats"]["views"]
    plane = conf = both = 0.0
    n = 0
    worst = 0.0
    inv_n, inv_f = 1.0 / near_m, 1.0 / far_m

    def index(z):
        with np.errstate(divide="ignore"):
            return np.where(z > 0, (1.0 / z - inv_n) / (inv_f - inv_n) * (num_planes - 1), -1)

    for v in views:
        if not (b.depth(v).is_file() and a.conf(v).is_file() and b.conf(v).is_file()):
            continue
        za, zb = read_exr(a.depth(v)), read_exr(b.depth(v))
        ia, ib = index(za), index(zb)
        known = (za > 0) & (zb > 0)
        same_plane = np.where(known, np.abs(ia - ib) <= 1.0 + 1e-6, (za > 0) == (zb > 0))
        same_conf = (read_exr(a.conf(v)) >= 0.5) == (read_exr(b.conf(v)) >= 0.5)
        plane += same_plane.sum()
        conf += same_conf.sum()
        both += (same_plane & same_conf).sum()
        n += same_plane.size
        if known.any():
            worst = max(worst, float(np.abs(ia - ib)[known].max()))
    if n == 0:
        return {"views": 0}
    return {
        "views": len(views),
        "plane": plane / n,
        "conf_class": conf / n,
        "both": both / n,
        "max_plane_diff": worst,
    }


def backend_overrides(backend: str) -> tuple[str, ...]:
    """The settings of ``bench gt --time BACKEND``'s second build: ``mvs.backend`` and
    ``confidence.backend`` both ``backend`` ("reference": the whole unoptimised path); the CPU
    backends on ``device = "cpu"`` (so that a first build on a GPU can be timed against them);
    torch on the first build's devices. An unknown name is left to the configuration to
    refuse."""
    if backend in ("reference", "numba"):
        return (
            f"mvs.backend={backend}",
            "mvs.device=cpu",
            f"confidence.backend={backend}",
            "confidence.device=cpu",
        )
    if backend == "torch":
        return ("mvs.backend=torch", "confidence.backend=torch")
    return (f"mvs.backend={backend}",)


def _time_against(caps, seeds, run_out, pipeline, ov, workers, backend, rows, echo) -> dict:
    """Build the same captures again with :func:`backend_overrides` (``mvs.backend`` and
    ``confidence.backend`` = ``backend``; "reference" is the whole unoptimised path; one after the other,
    same workers, on this build's SfM), then print and return the time ratio (per stage and whole build-gt) and
    the agreement of every capture (:func:`agreement`)."""
    from rigdata import config

    ref_out = run_out.with_name(run_out.name + f"-{backend}")
    extra = backend_overrides(backend)
    # the reference reuses this build's SfM: the same code in both, and pycolmap is not
    # deterministic (threads): its run-to-run differences (up to 1.5 mm in a camera centre on
    # `paper` captures) would otherwise dominate the agreement. SfM's time is counted once,
    # from this build, in both totals.
    ref_rows, ref_wall = _build(
        caps, seeds, ref_out, pipeline, ov + extra, workers, sfm_from=run_out
    )
    mvs_cfg = config.build(pipeline, ov)["mvs"]
    per = []
    for r, q in zip(rows, ref_rows, strict=True):
        if r.get("failed") or q.get("failed"):
            per.append({"capture": r["capture"], "failed": True})
            continue
        ag = agreement(
            RunLayout(run_out).work(r["capture"]).root,
            RunLayout(ref_out).work(r["capture"]).root,
            mvs_cfg.num_planes,
            mvs_cfg.near_m,
            mvs_cfg.far_m,
        )
        ref_total = sum(v for st, v in q["seconds"].items() if st != "sfm") + r["seconds"].get(
            "sfm", 0.0
        )
        per.append(
            {
                "capture": r["capture"],
                "seconds": r["seconds_total"],
                "seconds_reference": ref_total,
                "speedup": ref_total / max(r["seconds_total"], 1e-9),
                "stage_speedup": {
                    st: q["seconds"][st] / max(r["seconds"].get(st, 0.0), 1e-9)
                    for st in q["seconds"]
                    if st in r["seconds"] and st != "sfm"
                },
                "agreement": ag,
                "reference_figures": {k: q.get(k) for _, k, _ in COLUMNS},
            }
        )
    ok = [p for p in per if not p.get("failed")]
    echo(
        f"{'capture':26s} {'s':>7s} {'s ref':>7s} {'ratio':>6s} {'mvs x':>6s} {'plane':>7s} {'conf':>7s} {'both':>7s}"
    )
    for p in ok:
        a = p["agreement"]
        echo(
            f"{p['capture']:26s} {p['seconds']:7.1f} {p['seconds_reference']:7.1f} "
            f"{p['seconds'] / p['seconds_reference']:6.3f} {p['stage_speedup'].get('mvs', float('nan')):6.2f} "
            f"{a.get('plane', float('nan')):7.4f} {a.get('conf_class', float('nan')):7.4f} "
            f"{a.get('both', float('nan')):7.4f}"
        )
    out = {
        "reference_backend": backend,
        "reference_label": ref_out.name,
        "reference_wall_seconds": round(ref_wall, 1),
        "captures": per,
    }
    if ok:
        secs = [p["seconds"] for p in ok]
        ref = [p["seconds_reference"] for p in ok]
        out |= {
            "median_seconds": float(np.median(secs)),
            "median_seconds_reference": float(np.median(ref)),
            "ratio_new_over_reference": float(np.median(secs) / np.median(ref)),
            "agreement_min": min(p["agreement"]["both"] for p in ok),
            "agreement_mean": float(np.mean([p["agreement"]["both"] for p in ok])),
        }
        echo(
            f"median build-gt {out['median_seconds']:.1f} s against {out['median_seconds_reference']:.1f} s "
            f"({backend}): ratio {out['ratio_new_over_reference']:.3f}; agreement (plane +-1 and "
            f"confidence class) min {out['agreement_min']:.4f}, mean {out['agreement_mean']:.4f}"
        )
    return out


def main_options(fn):
    """The click options of ``rigdata bench gt``."""
    import click

    opts = [
        click.option(
            "--out",
            "out",
            type=click.Path(file_okay=False, path_type=Path),
            required=True,
            help="Benchmark folder: captures/ (kept, reused) and one build folder per pipeline.",
        ),
        click.option(
            "--seeds",
            default=",".join(map(str, DEFAULT_SEEDS)),
            show_default=True,
            help="Comma-separated simulator seeds (capture 0 of each); the default ones were never tuned on.",
        ),
        preset_opt("paper"),
        pipeline_opt,
        click.option(
            "--calibration",
            default="sfm",
            show_default=True,
            type=click.Choice(["sfm", "truth"]),
            help="SfM, or each capture's truth calibration (measures MVS and confidence alone).",
        ),
        click.option(
            "--workers",
            default=1,
            show_default=True,
            type=click.IntRange(1),
            help="Captures built at once.",
        ),
        click.option(
            "--textures",
            default="noise",
            show_default=True,
            type=click.Choice(["noise", "natural", "both"]),
            help="Scene textures: procedural noise tiles, photographs (opencv-doc), or both kinds.",
        ),
        click.option(
            "--distortion",
            default="none",
            show_default=True,
            type=click.Choice(["none", "phone"]),
            help="Lens distortion of the simulated cameras (rigdata simulate --distortion).",
        ),
        click.option(
            "--realism",
            default="none",
            show_default=True,
            metavar="EFFECTS",
            help="What real phones do to the images (rigdata simulate --realism): the same seeds "
            "rendered with those effects; compare with a run without, on the same --out.",
        ),
        click.option(
            "--texture-masks",
            is_flag=True,
            help="Simulate with truth masks of the repeated, stripe and textureless surfaces "
            "(rigdata simulate --texture-masks) and report every figure on them too.",
        ),
        click.option(
            "--unknown-masks",
            default="",
            metavar="KINDS",
            help="With --realism: the truth masks of these kinds (e.g. transparent,mirror) given "
            "to the pipeline as the views' unknown masks, as a user who marked them by hand "
            "would (rigdata simulate --unknown-masks); the figures on those masks then measure "
            "the mask, not the confidence.",
        ),
        click.option(
            "--trigger-ms",
            default=3.0,
            show_default=True,
            type=click.FloatRange(0, 100),
            help="With --realism motion: the phones' trigger offsets, uniform in +-this.",
        ),
        click.option(
            "--shake-deg-s",
            default=3.0,
            show_default=True,
            type=click.FloatRange(0, 90),
            help="With --realism rolling: the rig's largest angular speed (rigdata simulate "
            "--shake-deg-s).",
        ),
        set_opt,
        click.option(
            "--time",
            "time_against",
            is_flag=False,
            flag_value="reference",
            default=None,
            metavar="BACKEND",
            help="Also build the captures with mvs.backend and confidence.backend = BACKEND "
            "(reference, numba or torch; --time alone: reference, the unoptimised path; "
            "reference and numba run on the CPU, so a GPU build can be timed against them) and "
            "print the time ratio and the agreement: the fraction of pixels within one plane "
            "and on the same side of confidence 0.5.",
        ),
        click.option(
            "--label",
            default=None,
            help="Name of this build's folder in OUT (default: pipeline-calibration-textures).",
        ),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


@click.command("gt")
@main_options
def gt_cmd(
    out,
    seeds,
    preset,
    pipeline,
    calibration,
    workers,
    textures,
    distortion,
    realism,
    trigger_ms,
    shake_deg_s,
    texture_masks,
    unknown_masks,
    overrides,
    time_against,
    label,
):
    """Ground-truth quality on simulated captures: coverage, disparity errors, occlusion
    precision/recall, sparsification, time per stage; per capture and the mean (last line JSON).
    See rigdata/bench/gt.py for the figures' definitions."""
    try:
        seed_list = tuple(int(x) for x in seeds.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(
            f"not a comma-separated list of integers: {seeds!r}", param_hint="--seeds"
        ) from None
    kinds = ("noise", "natural") if textures == "both" else (textures,)
    results = [
        bench_gt(
            out,
            seed_list,
            preset,
            pipeline,
            calibration,
            workers,
            kind,
            tuple(overrides),
            label=f"{label}-{kind}" if label and len(kinds) > 1 else label,
            echo=lambda m: click.echo(m, err=True),
            distortion=distortion,
            time_against=time_against,
            realism=realism,
            trigger_ms=trigger_ms,
            texture_masks=texture_masks,
            shake_deg_s=shake_deg_s,
            unknown_masks=tuple(k.strip() for k in unknown_masks.split(",") if k.strip()),
        )
        for kind in kinds
    ]
    click.echo(json.dumps(results[0] if len(results) == 1 else {"runs": results}))
