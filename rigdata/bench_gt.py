"""``rigdata bench gt``: how good the ground truth is, on a fixed list of simulated captures.

Each capture is rendered (``rigdata simulate``, kept under ``OUT/captures/`` so that the next
pipeline is measured on the very same captures), built with ``rigdata run`` (validate, sfm or
the truth calibration, mvs, confidence, rectify, occlusion; no packing) and audited against
the simulator's truth (:mod:`rigdata.stages.audit`). Per capture, then the mean:

* all views: coverage (C >= 0.5 among the pixels with truth), the fraction of those within
  one plane of the truth, absrel;
* the centre pair, both rectified views: coverage (C >= 0.5 among the pixels with truth),
  MAE, bad-1, bad-2 on C >= 0.5 and C-weighted, the vertical error RMS;
* occlusion masks: precision and recall at C_occ >= 0.25 (mean of the two views);
* sparsification of the right view: the coverage at which its most confident pixels are
  99 %, 98 %, 95 % within 1 px (:func:`rigdata.stages.audit.sparsification`);
* wall time per stage (from the stage records);
* a picture per capture, ``OUT/<label>/errors/<capture>.png``: the right view's confident
  pixels, green within 2 px of the truth, red beyond.

The last line printed is JSON. The default seeds (9002..9009, capture 0 of each) were never
used for tuning (9000 and 9001 were, for the occlusion margin); pass ``--seeds`` to measure
others.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from pathlib import Path

import numpy as np

from rigdata.io.jsonio import read_json
from rigdata.io.layout import STAGES, RunLayout, TruthLayout, WorkLayout

__all__ = ["DEFAULT_SEEDS", "bench_gt", "capture_metrics", "format_rows"]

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
    from rigdata.stages import audit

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
    rect = rep.get("rectified")
    if rect:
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
    return lines


def simulate_once(
    root: Path, preset: str, seed: int, textures: str, distortion: str = "none"
) -> Path:
    """Capture 0 of ``seed`` under ``root`` (rendered once; reused afterwards)."""
    from rigdata.sim import simulate as sim

    lens = "" if distortion == "none" else f"-{distortion}"
    dest = root / f"{preset}-{textures}{lens}-s{seed}"
    found = [p for p in dest.glob("*") if (p / "capture.json").is_file()] if dest.is_dir() else []
    if found:
        return found[0]
    kw = {} if textures == "noise" else {"textures": textures}
    if distortion != "none":
        kw["distortion"] = distortion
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
) -> dict:
    """Build and audit capture 0 of every seed of ``seeds`` (see the module docstring) into
    ``out/<label>/``; the captures are kept in ``out/captures/``. Returns the figures."""
    from rigdata import config, runner

    if calibration not in ("sfm", "truth"):
        raise ValueError(f"calibration must be sfm or truth, not {calibration!r}")
    from rigdata.io.atomic import claim_output_dir, is_rigdata_output

    config.build(pipeline, overrides)  # configuration errors before any work
    out = Path(out)
    # a new or empty folder, or one this benchmark made: nothing of a user's is ever removed
    claim_output_dir(out, "bench-gt", "the benchmark folder (bench gt --out)")
    label = label or (
        f"{Path(pipeline).stem if pipeline else 'defaults'}-{calibration}-{textures}"
        + ("" if distortion == "none" else f"-{distortion}")
    )
    t0 = time.perf_counter()
    caps = [simulate_once(out / "captures", preset, s, textures, distortion) for s in seeds]
    log.info("bench gt: %d %s captures ready (%.0f s)", len(caps), preset, time.perf_counter() - t0)
    run_out = out / label
    if is_rigdata_output(run_out, "run"):
        shutil.rmtree(run_out)  # this benchmark's own earlier build: always a fresh one
    ov = tuple(overrides) + (
        ("sfm.calibration_file=truth/calibration.json",) if calibration == "truth" else ()
    )
    t1 = time.perf_counter()
    res = runner.run(
        pipeline, caps, run_out, workers=workers, overrides=ov, progress=False, pack=False
    )
    wall = time.perf_counter() - t1
    by_id = {o.capture_id: o for o in res.outcomes}
    rows = []
    for cap, seed in zip(caps, seeds):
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
    ok = [r for r in rows if not r.get("failed")]
    mean = _mean(ok)
    for line in format_rows(rows, mean):
        echo(line)
    echo(f"{len(ok)}/{len(rows)} captures built; {wall:.0f} s on {workers} worker(s) ({label})")
    return {
        "label": label,
        "preset": preset,
        "seeds": list(seeds),
        "pipeline": str(pipeline) if pipeline else None,
        "calibration": calibration,
        "textures": textures,
        "distortion": distortion,
        "overrides": list(overrides),
        "workers": workers,
        "built": len(ok),
        "captures": len(rows),
        "wall_seconds": round(wall, 1),
        "mean": mean,
        "rows": rows,
    }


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
        click.option(
            "--preset",
            default="paper",
            show_default=True,
            type=click.Choice(["paper", "small", "tiny"]),
        ),
        click.option(
            "--pipeline",
            type=click.Path(dir_okay=False, path_type=Path),
            default=None,
            help="Pipeline TOML (default: the code defaults).",
        ),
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
            "--set",
            "overrides",
            multiple=True,
            metavar="STAGE.KEY=VALUE",
            help="Override a pipeline value.",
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
