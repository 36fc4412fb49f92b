"""Building blocks for preview PNGs (uint8 RGB arrays)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["colorize_depth", "colorize", "label", "tile_grid", "titled", "to_rgb8", "fit_width"]


def to_rgb8(img: np.ndarray) -> np.ndarray:
    """Any image (H, W) / (H, W, 3), uint8/uint16/float -> uint8 RGB (H, W, 3).

    16-bit images are treated as linear and gamma-encoded for display.
    """
    if img.dtype == np.uint16:
        x = img.astype(np.float32) / max(1.0, float(np.percentile(img, 99.5)))
        img = (np.clip(x, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return img


def colorize(
    values: np.ndarray, vmin: float, vmax: float, valid: np.ndarray | None = None
) -> np.ndarray:
    """Scalar map (H, W) -> turbo colours (H, W, 3) uint8; invalid pixels black."""
    x = np.clip((values - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    rgb = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    if valid is not None:
        rgb[~valid] = 0
    return rgb


def colorize_depth(depth: np.ndarray, near: float = 0.3, far: float = 100.0) -> np.ndarray:
    """z-depth (H, W) m -> colours by inverse depth (near = red, far = blue); 0 = black."""
    valid = depth > 0
    inv = np.where(valid, 1.0 / np.maximum(depth, 1e-6), 0)
    return colorize(inv, 1.0 / far, 1.0 / near, valid)


def fit_width(img: np.ndarray, width: int) -> np.ndarray:
    h = max(1, round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def label(img: np.ndarray, text: str, scale: float | None = None) -> np.ndarray:
    """Draw ``text`` top-left on a copy of ``img`` (white on a dark band)."""
    out = to_rgb8(img).copy()
    scale = scale or float(np.clip(img.shape[1] / 700, 0.35, 0.8))
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (tw + 6, th + 8), (0, 0, 0), -1)
    cv2.putText(
        out, text, (3, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
    )
    return out


def tile_grid(tiles: list[np.ndarray], cols: int, width: int) -> np.ndarray:
    """Arrange RGB tiles on a grid of ``cols`` columns, each resized to ``width``."""
    tiles = [fit_width(to_rgb8(t), width) for t in tiles]
    h = max(t.shape[0] for t in tiles)
    pad = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    while len(pad) % cols:
        pad.append(np.zeros_like(pad[0]))
    rows = [np.concatenate(pad[i : i + cols], axis=1) for i in range(0, len(pad), cols)]
    return np.concatenate(rows, axis=0)


def titled(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` with a black title band above it."""
    band = np.zeros((26, img.shape[1], 3), np.uint8)
    return np.concatenate([label(band, text, 0.6), to_rgb8(img)], axis=0)
