"""The dataset report of ``rigdata run``: ``OUT/report.json`` and a self-contained ``OUT/report.html``.

Per capture: status (and the reason of a failure), SfM figures, confidence coverage,
disparity range, occlusion fraction, whether and into which split it was packed, and a
thumbnail (rectified right image over its disparity) inlined as a data URI; then the
dataset's totals. Everything comes from the stage records, so it can be rebuilt any time.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import cv2
import numpy as np

from rigdata.io.jsonio import read_json, write_json
from rigdata.io.layout import RunLayout, WorkLayout

__all__ = ["capture_row", "write_report"]


def _rec(work: Path, stage: str) -> dict | None:
    p = WorkLayout(work).record(stage)
    try:
        return read_json(p) if p.is_file() else None
    except Exception:
        return None


def _thumb(work: Path, width: int = 160) -> str | None:
    from rigdata.io.images import read_exr, read_png
    from rigdata.viz.previews import colorize, fit_width

    try:
        lay = WorkLayout(work)
        img = read_png(lay.rectified("right"))
        d = read_exr(lay.rectified("disp_right"))
        c = read_exr(lay.rectified("conf_right"))
    except Exception:
        return None
    dmax = max(1.0, float(np.percentile(d[d > 0], 99))) if (d > 0).any() else 1.0
    dc = colorize(d, 0, dmax, c >= 0.5)
    tile = np.concatenate(
        [
            fit_width(img[..., :3] if img.ndim == 3 else np.repeat(img[..., None], 3, 2), width),
            fit_width(dc, width),
        ],
        axis=1,
    )
    ok, buf = cv2.imencode(".png", tile[..., ::-1])
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode() if ok else None


def capture_row(outcome: dict, index: dict | None) -> dict:
    work = Path(outcome["work"]) if outcome.get("work") else None
    row = {k: outcome[k] for k in ("capture_id", "status", "reason", "seconds")}
    packed = {}
    if index:
        for s in index["shards"]:
            if outcome["capture_id"].replace(".", "_") in s["keys"]:
                packed = {"shard": s["name"], "split": s["split"]}
    row["packed"] = bool(packed)
    row["split"] = packed.get("split")
    if work is None:
        return row
    if r := _rec(work, "sfm"):
        st = r["stats"]
        row["sfm"] = {
            "source": st.get("source", "sfm"),
            "registered": f"{st.get('registered_views')}/{st.get('views')}",
            "reprojection_px": st.get("mean_reprojection_error_px"),
            "tracks": st.get("num_tracks"),
            "uncertain": bool(st.get("uncertain", False)),
            "flags": list(st.get("flags", [])),
            "timing_flags": list(st.get("timing_flags", [])),
            "max_centre_sigma_mm": ((st.get("uncertainty") or {}).get("max") or {}).get(
                "centre_mm"
            ),
        }
    if r := _rec(work, "confidence"):
        row["coverage"] = r["stats"].get("mean_coverage_0.5")
    if r := _rec(work, "rectify"):
        row["disparity_px"] = r["stats"].get("disparity_px")
        row["confident_right"] = r["stats"].get("confident_fraction", {}).get("right")
    if r := _rec(work, "occlusion"):
        row["occluded"] = {s: r["stats"].get(f"occluded_fraction_{s}") for s in ("left", "right")}
    row["thumbnail"] = _thumb(work) if WorkLayout(work).record("rectify").is_file() else None
    return row


def _why(label: str, note: str, flags: list[str]) -> str:
    """A red note under a capture's SfM cell, ``label`` in bold, then ``note`` and the flags
    (escaped); '' without flags."""
    if not flags:
        return ""
    return f"<div class=why><b>{label}</b>{note}: " + html.escape("; ".join(flags)) + "</div>"


def _fmt(x, spec=".3f", none="–"):
    return none if x is None else format(x, spec)


def write_report(res) -> Path:
    """Write ``report.json`` and ``report.html`` into ``res.out``; returns the HTML path."""
    out = Path(res.out)
    index = None
    if res.pack is not None and Path(res.pack.index).is_file():
        index = read_json(res.pack.index)
    from dataclasses import asdict

    rows = [capture_row(asdict(o), index) for o in res.outcomes]
    cov = [r["coverage"] for r in rows if r.get("coverage") is not None]
    totals = {
        "captures": len(rows),
        **res.counts(),
        "packed": sum(r["packed"] for r in rows),
        "sfm_uncertain": sum(bool((r.get("sfm") or {}).get("uncertain")) for r in rows),
        "sfm_timing": sum(bool((r.get("sfm") or {}).get("timing_flags")) for r in rows),
        "train": sum(r["split"] == "train" for r in rows),
        "val": sum(r["split"] == "val" for r in rows),
        "test": sum(r["split"] == "test" for r in rows),
        "mean_coverage": float(np.mean(cov)) if cov else None,
        "shards": len(index["shards"]) if index else 0,
        "shard_bytes": sum(s["bytes"] for s in index["shards"]) if index else 0,
        "seconds": res.seconds,
    }
    write_json(
        RunLayout(out).report_json,
        {
            "totals": totals,
            "captures": [{k: v for k, v in r.items() if k != "thumbnail"} for r in rows],
        },
    )
    colour = {"done": "#2e7d32", "skipped": "#1565c0", "failed": "#c62828"}
    trs = []
    for r in rows:
        sfm = r.get("sfm") or {}
        thumb = f'<img src="{r["thumbnail"]}" alt="thumbnail">' if r.get("thumbnail") else ""
        dr = r.get("disparity_px")
        occ = r.get("occluded") or {}
        trs.append(
            f"<tr><td>{thumb}</td><td><b>{html.escape(r['capture_id'])}</b><br>"
            f"<span class=st style='background:{colour[r['status']]}'>{r['status']}</span>"
            + (f"<div class=why>{html.escape(r['reason'])}</div>" if r["reason"] else "")
            + f"</td><td>{html.escape(str(sfm.get('source', '–')))}<br>{sfm.get('registered', '–')} views<br>"
            f"{_fmt(sfm.get('reprojection_px'))} px, {sfm.get('tracks') or '–'} tracks"
            + (
                f"<br>centre &sigma; &le; {_fmt(sfm['max_centre_sigma_mm'], '.2f')} mm"
                if sfm.get("max_centre_sigma_mm") is not None
                else ""
            )
            + (
                _why("uncertain", " (kept by sfm.accept_uncertain)", sfm["flags"])
                if sfm.get("uncertain")
                else ""
            )
            + _why("timing", "", sfm.get("timing_flags") or [])
            + "</td>"
            f"<td>{_fmt(r.get('coverage'), '.1%')}</td>"
            f"<td>{'–' if not dr else f'{dr[0]:.1f} – {dr[1]:.1f} px'}</td>"
            f"<td>L {_fmt(occ.get('left'), '.2%')}<br>R {_fmt(occ.get('right'), '.2%')}</td>"
            f"<td>{'yes, ' + r['split'] if r['packed'] else 'no'}</td><td>{r['seconds']:.1f} s</td></tr>"
        )
    t = totals
    unc_colour = colour["failed"] if t["sfm_uncertain"] else "inherit"
    timing_colour = colour["failed"] if t["sfm_timing"] else "inherit"
    doc = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>rigdata report: {html.escape(str(out))}</title>
<style>
body{{font-family:system-ui,sans-serif;margin:24px;color:#222}} h1{{font-size:22px;margin:0 0 4px}}
.cards{{display:flex;gap:12px;margin:16px 0}}
.card{{background:#f4f6f8;border-radius:8px;padding:10px 16px;min-width:110px}}
.card b{{display:block;font-size:22px}} table{{border-collapse:collapse;width:100%}}
td,th{{border-bottom:1px solid #ddd;padding:6px 10px;text-align:left;vertical-align:top;font-size:14px}}
th{{background:#fafafa}} img{{width:320px;display:block}}
.st{{color:#fff;border-radius:4px;padding:1px 6px;font-size:12px}}
.why{{color:#c62828;font-size:12px;max-width:380px;margin-top:4px}}
</style></head><body>
<h1>rigdata dataset report</h1><div>{html.escape(str(out.resolve()))} · {t["seconds"]:.0f} s</div>
<div class=cards>
<div class=card><b>{t["captures"]}</b>captures</div>
<div class=card style="color:{colour["done"]}"><b>{t["done"]}</b>built now</div>
<div class=card style="color:{colour["skipped"]}"><b>{t["skipped"]}</b>already done</div>
<div class=card style="color:{colour["failed"]}"><b>{t["failed"]}</b>failed</div>
<div class=card><b>{t["packed"]}</b>packed ({t["train"]} train / {t.get("val", 0)} val / {t["test"]} test)</div>
<div class=card style="color:{unc_colour}"><b>{t["sfm_uncertain"]}</b>SfM uncertain, kept</div>
<div class=card style="color:{timing_colour}"><b>{t["sfm_timing"]}</b>timing flagged</div>
<div class=card><b>{_fmt(t["mean_coverage"], ".1%")}</b>mean coverage (conf ≥ 0.5)</div>
<div class=card><b>{t["shards"]}</b>shards, {t["shard_bytes"] / 1e6:.1f} MB</div>
</div>
<table><tr><th>right view | disparity (conf ≥ 0.5)</th><th>capture</th><th>SfM</th><th>coverage</th>
<th>disparity</th><th>occluded</th><th>packed</th><th>time</th></tr>
{"".join(trs)}
</table></body></html>
"""
    RunLayout(out).report_html.write_text(doc)
    return RunLayout(out).report_html
