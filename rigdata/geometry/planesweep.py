"""Plane-sweep stereo geometry (pure numpy): planes, homographies, depth from plane index.

Fronto-parallel planes ``z = d`` in the reference camera. For a source camera
with ``src_from_ref = (R, t)``, a reference pixel ``p`` on plane ``d`` maps to
``K_s (R K_r^-1 p~ d + t)`` ~ ``K_s (R + t n^T / d) K_r^-1 p~`` with ``n = (0, 0, 1)``.
"""

from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose

__all__ = ["inverse_depth_planes", "plane_homography", "index_to_depth"]


def inverse_depth_planes(num: int, near_m: float, far_m: float) -> np.ndarray:
    """``num`` depths (metres), uniform in inverse depth from ``near_m`` to ``far_m``
    (index 0 = nearest)."""
    inv = np.linspace(1.0 / near_m, 1.0 / far_m, num)
    return 1.0 / inv


def plane_homography(
    K_ref: PinholeCamera, K_src: PinholeCamera, src_from_ref: Pose, depth: float
) -> np.ndarray:
    """3x3 homography taking reference pixels (pixel-centre coords) to source pixels for
    the plane ``z = depth`` (metres) in the reference frame."""
    n = np.array([0.0, 0.0, 1.0])
    H = K_src.K @ (src_from_ref.R + np.outer(src_from_ref.t, n) / depth) @ np.linalg.inv(K_ref.K)
    return H / H[2, 2]


def index_to_depth(index: np.ndarray, near_m: float, far_m: float, num: int) -> np.ndarray:
    """Fractional plane index (any shape) -> depth in metres (inverse-depth interpolation)."""
    inv = 1.0 / near_m + (1.0 / far_m - 1.0 / near_m) * index / (num - 1)
    return 1.0 / inv
