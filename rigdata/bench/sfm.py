"""``rigdata bench sfm``: SfM success rate, attempts, time and accuracy on simulated captures."""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from rigdata.io.layout import TruthLayout
from rigdata.options import pipeline_opt, preset_opt, set_opt

log = logging.getLogger(__name__)


def bench_sfm(
    captures: list[Path],
    pipeline: Path | None = None,
    overrides: tuple[str, ...] = (),
    echo=print,
    plot: Path | None = None,
) -> dict:
    """SfM success, attempts, time and accuracy on simulated ``captures`` (each with ``truth/``),
    one after another, each into a fresh work folder. Accuracy is the audit's (relative to the
    centre wide camera, maximum over the views); targets: 0.1 deg, 2 mm, 0.5 %. Issue 29's
    figures: how many solutions more than 5 mm or 0.1 deg off were flagged (kept here with
    ``sfm.accept_uncertain``; refused by default) and how many within were; the share of the
    passed solutions' cameras whose true error is within 2 sigma; ``plot``: that picture."""
    import shutil
    from dataclasses import replace

    from rigdata import audit, config
    from rigdata.errors import RigdataError
    from rigdata.io.jsonio import read_json
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import sfm as sfm_stage

    # an uncertain solution is kept (flagged) so that its true error can be measured: under the
    # default (sfm.accept_uncertain = false) it is a refused capture
    cfg = replace(config.build(pipeline, overrides)["sfm"], accept_uncertain=True)
    rows = []
    echo(
        f"{'capture':28s} {'ok':>3s} {'att':>3s} {'first':>5s} {'seconds':>7s} {'rot deg':>8s} {'centre mm':>9s} "
        f"{'focal %':>7s} {'tracks':>6s} {'flag':>4s}  reason (or the first flag)"
    )
    for cap in captures:
        tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-sfm-"))
        t0 = time.perf_counter()
        row: dict = {"capture": cap.name}
        try:
            res = sfm_stage.run(cfg, tmp / "w", capture=cap)
            row["seconds"] = round(time.perf_counter() - t0, 1)
            st = res.stats
            errs = audit.sfm_errors(
                read_json(res.calibration),
                read_json(TruthLayout.of_capture(cap).calibration),
                audit_ref(cap),
            )
            s = errs["summary"]
            row |= {
                "ok": True,
                "attempts": st.get("num_attempts"),
                "first_attempt": st.get("num_attempts") == 1,
                "tracks": st.get("num_tracks"),
                "time_limited_attempts": st.get("time_limited_attempts", []),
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
            row |= _uncertainty_row(st, errs)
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
            f"{f('centre_mm', '9.3f'):>9s} {f('focal_pct', '7.3f'):>7s} {f('tracks', '6d'):>6s} "
            f"{'yes' if row.get('uncertain') else '-':>4s}  {row['reason'] or (row.get('flags') or [''])[0]}"
        )
    ok = [r for r in rows if r["ok"]]
    secs = sorted(r["seconds"] for r in rows)
    flagging = _flagging(ok)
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
        **flagging,
        "pipeline": str(pipeline) if pipeline else None,
        "overrides": list(overrides),
        "rows": rows,
    }
    echo(
        f"solved {res['solved']}/{res['captures']}, first attempt {res['first_attempt']}, within the paper targets "
        f"{res['within_targets']}, median {res['median_seconds']} s, max {res['max_seconds']} s"
    )
    f = flagging
    echo(
        f"off by more than {OFF_MM:g} mm or {OFF_DEG:g} deg: {f['off_target']}, of them flagged "
        f"{f['off_target_flagged']}; within: {f['in_target']}, of them flagged {f['in_target_flagged']}; "
        f"cameras within 2 sigma (passed solutions): centre {_pct(f['within_2sigma_centre'])}, "
        f"rotation {_pct(f['within_2sigma_rotation'])}, both {_pct(f['within_2sigma'])}"
    )
    if plot is not None:
        sigma_plot(ok, plot)
        echo(f"written: {plot}")
    return res


#: issue 29's bounds of a solution "within target": every camera within 5 mm and 0.1 deg
OFF_MM, OFF_DEG = 5.0, 0.1


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _uncertainty_row(st: dict, errs: dict) -> dict:
    """A solved capture's flags and, per camera (the reference phone's left out: the gauge), the
    true error beside the reported standard deviation."""
    unc = (st.get("uncertainty") or {}).get("views", {})
    ref = errs["reference"]
    ref_phone = next((v.split("_")[0] for v in [ref]), "")
    cams = []
    for v, e in errs["views"].items():
        if not e.get("registered") or v not in unc or v.split("_")[0] == ref_phone:
            continue
        cams.append(
            {
                "view": v,
                "centre_mm": e["centre_mm"],
                "rotation_deg": e["rotation_deg"],
                "sigma_centre_mm": unc[v]["centre_mm"],
                "sigma_rotation_deg": unc[v]["rotation_deg"],
            }
        )
    s = errs["summary"]
    return {
        "uncertain": bool(st.get("uncertain")),
        "flags": list(st.get("flags", [])),
        "figures": check_figures(st),
        "off_target": s["max_centre_mm"] > OFF_MM or s["max_rotation_deg"] > OFF_DEG,
        "cameras": cams,
    }


def check_figures(st: dict) -> dict:
    """The largest figure of each of a solution's cross-checks (``st``: the SfM stage's stats),
    whether or not it is beyond its bound, so that the bounds can be calibrated on a bench run
    without solving again: keys name the ``sfm.max_*`` bound each is compared with."""

    def top(figs, key: str):  # figs: the per-view figure dicts
        vals = [float(x[key]) for x in figs if x.get(key) is not None]
        return round(max(vals), 4) if vals else None

    unc = (st.get("uncertainty") or {}).get("views", {})
    split = (st.get("split") or {}).get("views", {})
    res = (st.get("residuals") or {}).get("views", {})
    att = [v for a in st.get("attempt_agreement", []) for v in a.get("views", {}).values()]
    ratios = [abs(float(r) - 1) for r in st.get("initial_scale_ratios", {}).values()]
    return {
        "max_centre_sigma_mm": top(unc.values(), "centre_mm"),
        "max_rotation_sigma_deg": top(unc.values(), "rotation_deg"),
        "max_scale_spread": round(max(ratios), 4) if ratios else None,
        "max_split_centre_mm": top(split.values(), "centre_mm"),
        # the halves' disagreement in units of the view's reported centre sigma
        "split_centre_sigmas": round(
            max(
                (
                    d["centre_mm"] / unc[v]["centre_mm"]
                    for v, d in split.items()
                    if unc.get(v, {}).get("centre_mm")
                ),
                default=0.0,
            ),
            3,
        ),
        "max_split_rotation_deg": top(split.values(), "rotation_deg"),
        "max_residual_ratio": top(res.values(), "ratio"),
        # the views whose median residual is above their kind's by 1.2x or more: [ratio, the
        # excess in px (median - the kind's median), observations]
        "residual_views": {
            v: [
                round(r["ratio"], 3),
                round(r["median_px"] * (1 - 1 / r["ratio"]), 4),
                r["observations"],
            ]
            for v, r in res.items()
            if r.get("ratio", 0) >= 1.2 and r.get("median_px") is not None
        },
        "max_attempt_centre_mm": top(att, "centre_mm"),
        "max_attempt_rotation_deg": top(att, "rotation_deg"),
    }


def _flagging(ok: list[dict]) -> dict:
    """How the flags separate the solutions off target from those within, and how often the
    true error of a passed solution's camera is within twice its reported standard deviation."""
    off = [r for r in ok if r["off_target"]]
    inn = [r for r in ok if not r["off_target"]]
    cams = [c for r in ok if not r["uncertain"] for c in r["cameras"]]

    def frac(pred):
        return sum(map(pred, cams)) / len(cams) if cams else None

    return {
        "off_target": len(off),
        "off_target_flagged": sum(r["uncertain"] for r in off),
        "in_target": len(inn),
        "in_target_flagged": sum(r["uncertain"] for r in inn),
        "passed_cameras": len(cams),
        "within_2sigma_centre": frac(lambda c: c["centre_mm"] <= 2 * c["sigma_centre_mm"]),
        "within_2sigma_rotation": frac(lambda c: c["rotation_deg"] <= 2 * c["sigma_rotation_deg"]),
        "within_2sigma": frac(
            lambda c: (
                c["centre_mm"] <= 2 * c["sigma_centre_mm"]
                and c["rotation_deg"] <= 2 * c["sigma_rotation_deg"]
            )
        ),
    }


def sigma_plot(rows: list[dict], path: Path) -> None:
    """A picture of the calibration: per camera the true error (y) against the reported sigma
    (x), log-log, centre (left, mm) and rotation (right, deg); the lines y = x and y = 2x;
    cameras of flagged solutions in red, of passed ones in blue."""
    import cv2

    W, H, m = 900, 440, 50
    img = np.full((H, W, 3), 255, np.uint8)
    panels = [
        ("centre_mm", "sigma_centre_mm", "centre [mm]", OFF_MM),
        ("rotation_deg", "sigma_rotation_deg", "rotation [deg]", OFF_DEG),
    ]
    pw = (W - 3 * m) // 2
    for k, (ek, sk, label, target) in enumerate(panels):
        x0 = m + k * (pw + m)
        pts = [(c[sk], c[ek], r["uncertain"]) for r in rows for c in r["cameras"]]
        vals = [v for p in pts for v in p[:2] if v > 0]
        if not vals:
            continue
        lo, hi = np.log10(min(vals)) - 0.1, np.log10(max(vals)) + 0.1

        def xy(sx, ey, x0=x0, lo=lo, hi=hi):
            fx = (np.log10(max(sx, 10**lo)) - lo) / (hi - lo)
            fy = (np.log10(max(ey, 10**lo)) - lo) / (hi - lo)
            return int(x0 + fx * pw), int(H - m - fy * (H - 2 * m))

        cv2.rectangle(img, (x0, m), (x0 + pw, H - m), (0, 0, 0), 1)
        font = cv2.FONT_HERSHEY_SIMPLEX
        for e in range(int(np.floor(lo)), int(np.ceil(hi)) + 1):  # decade ticks, both axes
            if lo <= e <= hi:
                tx, ty = xy(10.0**e, 10.0**lo)[0], xy(10.0**lo, 10.0**e)[1]
                cv2.line(img, (tx, H - m), (tx, H - m + 5), (0, 0, 0), 1)
                cv2.line(img, (x0 - 5, ty), (x0, ty), (0, 0, 0), 1)
                lab = f"{10.0**e:g}"
                cv2.putText(img, lab, (tx - 10, H - m + 17), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
                cv2.putText(img, lab, (x0 - 40, ty + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        if lo < np.log10(target) < hi:  # the target: an error above it is "off"
            ty = xy(10.0**lo, target)[1]
            for xx in range(x0, x0 + pw, 8):
                cv2.line(img, (xx, ty), (min(xx + 4, x0 + pw), ty), (0, 140, 0), 1)
            cv2.putText(
                img, f"target {target:g}", (x0 + 4, ty - 4), font, 0.35, (0, 140, 0), 1, cv2.LINE_AA
            )
        for gain, col in ((1, (160, 160, 160)), (2, (0, 0, 0))):
            cv2.line(img, xy(10**lo, gain * 10**lo), xy(10**hi / gain, 10**hi), col, 1, cv2.LINE_AA)
        for sx, ey, flagged in pts:
            cv2.circle(
                img, xy(sx, ey), 3, (40, 40, 200) if flagged else (200, 90, 30), -1, cv2.LINE_AA
            )
        cv2.putText(
            img,
            f"{label}: true error (y) vs reported sigma (x), log",
            (x0, m - 12),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.42,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        img,
        "black: error = 2 sigma, grey: = sigma, green: the target; blue: passed, red: flagged",
        (m, H - 15),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    from rigdata.io.images import write_png

    write_png(path, img[..., ::-1].copy())  # drawn in OpenCV's BGR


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
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Write a picture of the true errors against the reported sigmas (PNG).",
)
@pipeline_opt
@set_opt
def sfm_cmd(captures, preset, seed, count, plot, pipeline, overrides):
    """SfM success rate, attempts, time and accuracy on simulated captures (CAPTURES: capture
    folders or folders of them, each with truth/; default: simulate --count of --preset)."""
    from rigdata.errors import InputError
    from rigdata.runner import find_captures
    from rigdata.sim import simulate as sim

    if plot is not None and (plot.exists() or plot.is_symlink()):  # never overwrite a file
        raise InputError("exists: --plot writes a new file only; choose another name", plot)
    if plot is not None and not plot.parent.is_dir():
        raise InputError("no such folder for --plot", plot.parent)
    tmp = None
    try:
        if captures:
            caps = find_captures(list(captures))
        else:  # simulated here, in a folder of this benchmark's own, removed after
            tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-caps-"))
            caps = sim.run(tmp, count=count, seed=seed, preset=preset, progress=False)
        res = bench_sfm(
            caps, pipeline, tuple(overrides), echo=lambda m: click.echo(m, err=True), plot=plot
        )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    click.echo(json.dumps(res))
