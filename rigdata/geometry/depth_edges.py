"""Depth discontinuities of a depth map: the band around them that a window cost and the
bilateral aggregation fatten (Scharstein & Szeliski 2002), used by the confidence stage's edge
band and by the two-view confidence's distance-to-edge inputs. Pure numpy/OpenCV."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["depth_edge_band", "near_depth_edge", "plane_spacing"]


def plane_spacing(mvs_cfg: dict) -> float:
    """The MVS's plane spacing in inverse depth (1/m): ``mvs_cfg`` near_m, far_m, num_planes."""
    return (1 / mvs_cfg["near_m"] - 1 / mvs_cfg["far_m"]) / (mvs_cfg["num_planes"] - 1)


def near_depth_edge(
    depth: np.ndarray,
    mvs_cfg: dict,
    band_px: int,
    jump_planes: float,
    far_px: int | None = None,
) -> np.ndarray:
    """(H, W) bool: known pixels within ``band_px`` (square window) of a place where the view's
    inverse depth jumps by more than ``jump_planes`` plane spacings (the MVS's planes:
    ``mvs_cfg`` near_m, far_m, num_planes); unknown neighbours do not count.

    ``far_px`` (None = ``band_px``; at most ``band_px``): the width on the far side. A pixel
    is on the near side when its inverse depth is above the middle of the window's range
    (it belongs to the foreground, where fattening puts wrong pixels); on the far side
    only the pixels within ``far_px`` of the jump are in the band."""
    return depth_edge_band(depth, plane_spacing(mvs_cfg), band_px, jump_planes, far_px)


def depth_edge_band(
    depth: np.ndarray,
    spacing: float,
    band_px: int,
    jump_planes: float,
    far_px: int | None = None,
) -> np.ndarray:
    """:func:`near_depth_edge` with the plane spacing ``spacing`` (inverse depth, 1/m) given."""
    known = depth > 0
    inv = np.where(known, 1 / np.where(known, depth, 1), 0).astype(np.float32) / spacing

    def window_range(r: int):
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        hi = cv2.dilate(np.where(known, inv, -1e9).astype(np.float32), k)
        lo = cv2.erode(np.where(known, inv, 1e9).astype(np.float32), k)
        return hi, lo

    hi, lo = window_range(band_px)
    edge = known & ((hi - lo) > jump_planes)
    far_px = band_px if far_px is None else min(far_px, band_px)
    if far_px >= band_px:
        return edge
    near = inv >= 0.5 * (hi + lo)
    if far_px <= 0:
        return edge & near
    hi2, lo2 = window_range(far_px)
    return (edge & near) | (known & ((hi2 - lo2) > jump_planes))
