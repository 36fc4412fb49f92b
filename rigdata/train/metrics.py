"""Confidence-weighted disparity metrics (paper supplement B.4) and the weighted affine fit ("*" rows)."""

from __future__ import annotations

import numpy as np

__all__ = ["weighted_metrics", "weighted_affine_fit", "THRESHOLDS"]

THRESHOLDS = (1.25, 2.0, 3.0)


def weighted_metrics(pred: np.ndarray, gt: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """MAE, RMSE and bad-delta (delta in THRESHOLDS), each weighted by ``w`` (same shapes).

    MAE = sum |D - D_gt| C / sum C; RMSE = sqrt(sum (D - D_gt)^2 C / sum C);
    bad-d = sum 1(|D - D_gt| > d) C / sum C. NaN when sum C = 0.
    """
    w = np.asarray(w, np.float64)
    s = w.sum()
    e = np.abs(np.asarray(pred, np.float64) - np.asarray(gt, np.float64))
    if s <= 0:
        return {
            "mae": float("nan"),
            "rmse": float("nan"),
            **{f"bad_{d:g}": float("nan") for d in THRESHOLDS},
        }
    out = {"mae": float((e * w).sum() / s), "rmse": float(np.sqrt((e * e * w).sum() / s))}
    for d in THRESHOLDS:
        out[f"bad_{d:g}"] = float(((e > d) * w).sum() / s)
    return out


def weighted_affine_fit(pred: np.ndarray, gt: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """alpha, beta minimising || C * ((alpha + beta D) - D_gt) ||^2 (supplement B.3; weights C^2)."""
    c2 = np.asarray(w, np.float64).ravel() ** 2
    x = np.asarray(pred, np.float64).ravel()
    y = np.asarray(gt, np.float64).ravel()
    A = np.array([[c2.sum(), (c2 * x).sum()], [(c2 * x).sum(), (c2 * x * x).sum()]])
    b = np.array([(c2 * y).sum(), (c2 * x * y).sum()])
    if abs(np.linalg.det(A)) < 1e-12:
        return 0.0, 1.0
    a, bb = np.linalg.solve(A, b)
    return float(a), float(bb)
