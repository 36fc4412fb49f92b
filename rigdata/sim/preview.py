"""Preview of a simulated capture: all ten views, the centre DP pair, truth depth."""

from __future__ import annotations

import cv2
import numpy as np

from rigdata.viz.previews import (
    colorize,
    colorize_depth,
    fit_width,
    label,
    tile_grid,
    titled,
    to_rgb8,
)

__all__ = ["capture_preview"]


def capture_preview(
    capture_id: str, images: dict, dps: dict, depths: dict, center_phone: str, width: int = 320
) -> np.ndarray:
    """Grid: row 1 wide views, row 2 tele views, row 3 centre DP a, b, |a-b|x8 and
    the centre wide/tele truth depth (inverse-depth colours). Returns RGB uint8."""

    def lab(img, text):
        return label(fit_width(to_rgb8(img), width), text)

    views = sorted(images)
    wide = [lab(images[v], v) for v in views if v.endswith("_wide")]
    tele = [lab(images[v], v) for v in views if v.endswith("_tele")]
    cw, ct = f"{center_phone}_wide", f"{center_phone}_tele"
    a, b = (d.astype(np.float32) for d in dps[cw])
    diff = np.abs(cv2.GaussianBlur(a - b, (0, 0), 1.5))
    row3 = [
        lab(dps[cw][0], f"{cw} dp a"),
        lab(dps[cw][1], f"{cw} dp b"),
        lab(colorize(diff, 0, max(1.0, float(np.percentile(diff, 99)))), "|a-b| (blurred)"),
        lab(colorize_depth(depths[cw]), f"{cw} truth depth"),
        lab(colorize_depth(depths[ct]), f"{ct} truth depth"),
    ]
    grid = tile_grid(wide + tele + row3, cols=5, width=width)
    return titled(grid, f"{capture_id}: views, dual pixels, truth depth (0.3 m red .. 100 m blue)")
