"""``rigdata bench sfm``: SfM success rate, attempts, time and accuracy on simulated captures."""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from rigdata.io.layout import TruthLayout
from rigdata.options import pipeline_opt, preset_opt, set_opt

log = logging.getLogger(__name__)


def bench_sfm(
    captures: list[Path], pipeline: Path | None = None, overrides: tuple[str, ...] = (), echo=print
) -> dict:
    """SfM success, attempts, time and accuracy on simulated ``captures`` (each with ``truth/``),
    one after another, each into a fresh work folder. Accuracy is the audit's (relative to the
    centre wide camera, maximum over the views); targets: 0.1 deg, 2 mm, 0.5 %."""
    import shutil

    from rigdata import audit, config
    from rigdata.errors import RigdataError
    from rigdata.io.jsonio import read_json
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import sfm as sfm_stage

    cfg = config.build(pipeline, overrides)["sfm"]
    rows = []
    echo(
        f"{'capture':28s} {'ok':>3s} {'att':>3s} {'first':>5s} {'seconds':>7s} {'rot deg':>8s} {'centre mm':>9s} "
        f"{'focal %':>7s} {'tracks':>6s}  reason"
    )
    for cap in captures:
        tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-sfm-"))
        t0 = time.perf_counter()
        row: dict = {"capture": cap.name}
        try:
            res = sfm_stage.run(cfg, tmp / "w", capture=cap)
            row["seconds"] = round(time.perf_counter() - t0, 1)
            st = res.stats
            s = audit.sfm_errors(
                read_json(res.calibration),
                read_json(TruthLayout.of_capture(cap).calibration),
                audit_ref(cap),
            )["summary"]
            row |= {
                "ok": True,
                "attempts": st.get("num_attempts"),
                "first_attempt": st.get("num_attempts") == 1,
                "tracks": st.get("num_tracks"),
                "rotation_deg": s["max_rotation_deg"],
                "centre_mm": s["max_centre_mm"],
                "focal_pct": s["max_abs_focal_pct"],
                "reason": "",
            }
            row["within_targets"] = (
                s["max_rotation_deg"] <= 0.1
                and s["max_centre_mm"] <= 2
                and s["max_abs_focal_pct"] <= 0.5
            )
        except RigdataError as e:
            row["seconds"] = round(time.perf_counter() - t0, 1)
            summary = WorkLayout(tmp / "w").sfm_attempts
            att = read_json(summary)["attempts"] if summary.is_file() else []
            row |= {
                "ok": False,
                "attempts": len(att),
                "first_attempt": False,
                "reason": str(e).splitlines()[0][:200],
                "attempt_results": [a.get("result", "")[:200] for a in att],
            }
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        rows.append(row)
        f = lambda k, fmt, row=row: format(row[k], fmt) if row.get(k) is not None else "-"
        echo(
            f"{row['capture']:28s} {'yes' if row['ok'] else 'NO':>3s} {row['attempts'] or 0:>3d} "
            f"{'yes' if row['first_attempt'] else 'no':>5s} {row['seconds']:>7.1f} {f('rotation_deg', '8.4f'):>8s} "
            f"{f('centre_mm', '9.3f'):>9s} {f('focal_pct', '7.3f'):>7s} {f('tracks', '6d'):>6s}  {row['reason']}"
        )
    ok = [r for r in rows if r["ok"]]
    secs = sorted(r["seconds"] for r in rows)
    res = {
        "captures": len(rows),
        "solved": len(ok),
        "first_attempt": sum(r["first_attempt"] for r in rows),
        "within_targets": sum(bool(r.get("within_targets")) for r in ok),
        "median_seconds": float(np.median(secs)) if secs else None,
        "max_seconds": max(secs) if secs else None,
        "max_rotation_deg": max((r["rotation_deg"] for r in ok), default=None),
        "max_centre_mm": max((r["centre_mm"] for r in ok), default=None),
        "max_focal_pct": max((r["focal_pct"] for r in ok), default=None),
        "pipeline": str(pipeline) if pipeline else None,
        "overrides": list(overrides),
        "rows": rows,
    }
    echo(
        f"solved {res['solved']}/{res['captures']}, first attempt {res['first_attempt']}, within the paper targets "
        f"{res['within_targets']}, median {res['median_seconds']} s, max {res['max_seconds']} s"
    )
    return res


def audit_ref(cap: Path) -> str:
    """The centre wide view of a capture (the audit's reference)."""
    from rigdata.io.capture import load_capture

    c = load_capture(cap, check_files=False)
    return c.phone_view(c.center_phone, "wide").id


@click.command("sfm")
@click.argument("captures", nargs=-1, type=click.Path(exists=True, file_okay=False, path_type=Path))
@preset_opt("paper", "Without CAPTURES: simulate this preset.")
@click.option(
    "--seed",
    default=7000,
    show_default=True,
    help="Without CAPTURES: base seed of the simulated captures.",
)
@click.option(
    "--count", default=8, show_default=True, help="Without CAPTURES: how many to simulate."
)
@pipeline_opt
@set_opt
def sfm_cmd(captures, preset, seed, count, pipeline, overrides):
    """SfM success rate, attempts, time and accuracy on simulated captures (CAPTURES: capture
    folders or folders of them, each with truth/; default: simulate --count of --preset)."""
    from rigdata.runner import find_captures
    from rigdata.sim import simulate as sim

    if captures:
        caps = find_captures(list(captures))
    else:
        caps = sim.run(
            Path(tempfile.mkdtemp(prefix="rigdata-bench-caps-")),
            count=count,
            seed=seed,
            preset=preset,
            progress=False,
        )
    res = bench_sfm(caps, pipeline, tuple(overrides), echo=lambda m: click.echo(m, err=True))
    click.echo(json.dumps(res))
