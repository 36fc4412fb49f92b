"""Small charts drawn with OpenCV (no plotting library is a dependency): a reliability diagram."""

from __future__ import annotations

import numpy as np

__all__ = ["reliability_chart"]


def reliability_chart(curves: dict[str, dict], title: str) -> np.ndarray:
    """A reliability diagram, RGB uint8 (H, W, 3): per curve (name -> the dict of
    :func:`rigdata.audit.reliability.reliability`) the share within tolerance (y) against the
    mean confidence of each bin (x), with the diagonal; the bars below give each bin's share of
    the pixels (of the first curve)."""
    import cv2

    W, H, m = 560, 560, 60
    img = np.full((H, W, 3), 255, np.uint8)
    pw, ph = W - 2 * m, H - 2 * m - 60
    font = cv2.FONT_HERSHEY_SIMPLEX

    def xy(x, y):
        return int(m + x * pw), int(m + (1 - y) * ph)

    cv2.rectangle(img, xy(0, 1), xy(1, 0), (0, 0, 0), 1)
    for t in np.linspace(0, 1, 6):
        cv2.putText(
            img,
            f"{t:.1f}",
            (xy(t, 0)[0] - 10, xy(t, 0)[1] + 16),
            font,
            0.38,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        cv2.putText(
            img, f"{t:.1f}", (m - 34, xy(0, t)[1] + 4), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA
        )
    cv2.line(img, xy(0, 0), xy(1, 1), (150, 150, 150), 1, cv2.LINE_AA)
    colours = [(30, 90, 200), (200, 60, 30), (40, 150, 40), (150, 40, 150)]
    for i, (name, cur) in enumerate(curves.items()):
        col = colours[i % len(colours)]
        pts = [
            xy(b["mean_conf"], b["within_tol"])
            for b in cur["bins"]
            if b["pixels"] and np.isfinite(b["within_tol"])
        ]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, col, -1, cv2.LINE_AA)
        gap = cur["max_gap"]
        cv2.putText(
            img,
            f"{name}: largest gap {100 * gap:.1f} points, ECE {100 * cur['ece']:.1f}",
            (m, 22 + 16 * i),
            font,
            0.42,
            col,
            1,
            cv2.LINE_AA,
        )
    first = next(iter(curves.values()), None)
    if first:  # the bins' share of the pixels, as bars under the chart
        y0, bh = H - m + 10 - 40, 40
        top = max(b["share_of_pixels"] for b in first["bins"]) or 1
        for b in first["bins"]:
            x0, x1 = xy(b["lo"], 0)[0] + 2, xy(b["hi"], 0)[0] - 2
            h = int(bh * b["share_of_pixels"] / top)
            cv2.rectangle(img, (x0, y0 + bh - h), (x1, y0 + bh), (180, 180, 180), -1)
        cv2.putText(
            img,
            "share of the pixels per bin (first curve)",
            (m, y0 + bh + 16),
            font,
            0.38,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(img, title, (m, H - 8), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img,
        "y: share within tolerance, x: confidence",
        (m, 54),
        font,
        0.38,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return img
