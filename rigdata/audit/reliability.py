"""Reliability of a confidence map: does C mean what it says?

Of the pixels whose confidence falls in each bin of C, the share whose estimate is within
``tol`` pixels of the truth (a reliability diagram, as for probabilistic forecasts: DeGroot &
Fienberg 1983; Guo et al. 2017 for classifiers). A calibrated C lies on the diagonal: of the
pixels with C near 0.8, 80 % are right. The deviation reported is the largest
``|share - mean C|`` over the bins that hold at least ``min_share`` of the pixels, and the
expected calibration error (the pixel-weighted mean of the same).
"""

from __future__ import annotations

import numpy as np

__all__ = ["reliability"]


def reliability(
    conf: np.ndarray,
    err: np.ndarray,
    valid: np.ndarray,
    tol: float = 1.0,
    bins: int = 10,
    min_share: float = 0.005,
) -> dict:
    """The reliability diagram of ``conf`` (H, W) in 0..1 against ``err`` (H, W) absolute
    errors in px, over the pixels ``valid`` (H, W) bool (truth and an estimate).

    Returns ``{"bins": [{lo, hi, pixels, share_of_pixels, mean_conf, within_tol}], "max_gap",
    "ece", "tol_px"}``; ``max_gap`` and ``ece`` are in the units of C (0..1), over the bins with
    at least ``min_share`` of the pixels; NaN when there are none."""
    c = np.clip(conf[valid].astype(np.float64), 0, 1)
    ok = err[valid] <= tol
    n = max(1, c.size)
    edges = np.linspace(0, 1, bins + 1)
    idx = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, bins - 1)
    rows, gaps, weights = [], [], []
    for b in range(bins):
        m = idx == b
        k = int(m.sum())
        row = {
            "lo": float(edges[b]),
            "hi": float(edges[b + 1]),
            "pixels": k,
            "share_of_pixels": k / n,
            "mean_conf": float(c[m].mean()) if k else float("nan"),
            "within_tol": float(ok[m].mean()) if k else float("nan"),
        }
        rows.append(row)
        if k / n >= min_share:
            gaps.append(abs(row["within_tol"] - row["mean_conf"]))
            weights.append(k)
    return {
        "tol_px": tol,
        "bins": rows,
        "max_gap": float(max(gaps)) if gaps else float("nan"),
        "ece": float(np.average(gaps, weights=weights)) if gaps else float("nan"),
    }
