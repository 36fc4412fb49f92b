"""bench gt's table: the occlusion figures of each view beside their mean."""

from __future__ import annotations

from rigdata.bench.gt import _mean, format_rows


def _row(capture: str, pr: float, pl: float) -> dict:
    r = {"capture": capture, "occlusion_precision": (pr + pl) / 2}
    for side, p in (("right", pr), ("left", pl)):
        r[f"occlusion_precision_{side}"] = p
        r[f"occlusion_recall_{side}"] = 0.4
        for t in (0.25, 0.5):
            r[f"occlusion_precision_{side}_at_{t:g}"] = p
            r[f"occlusion_recall_{side}_at_{t:g}"] = 0.4
    for t in (0.25, 0.5):
        r[f"occlusion_precision_at_{t:g}"] = (pr + pl) / 2
        r[f"occlusion_recall_at_{t:g}"] = 0.4
    return r


def test_each_views_occlusion_curve_is_printed_with_the_mean_of_the_views():
    rows = [_row("a", 0.96, 0.60), _row("b", 0.94, float("nan"))]  # b: no left occlusion marked
    mean = _mean(rows)
    assert abs(mean["occlusion_precision_right"] - 0.95) < 1e-9
    assert mean["occlusion_precision_left"] == 0.60  # a view that marked nothing is left out
    lines = format_rows(rows, mean)
    assert "occr P" in lines[0]
    right = [ln for ln in lines if ln.startswith("occlusion (right view)")]
    assert right and "t 0.25: 0.950 / 0.400" in right[0]
    assert any(ln.startswith("occlusion (mean of the views)") for ln in lines)
    assert any(ln.startswith("occlusion (left view)") and "0.600" in ln for ln in lines)
