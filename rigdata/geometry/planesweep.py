"""Plane-sweep stereo geometry (pure numpy): planes, homographies, depth from plane index.

Fronto-parallel planes ``z = d`` in the reference camera. For a source camera
with ``src_from_ref = (R, t)``, a reference pixel ``p`` on plane ``d`` maps to
``K_s (R K_r^-1 p~ d + t)`` ~ ``K_s (R + t n^T / d) K_r^-1 p~`` with ``n = (0, 0, 1)``.
"""

from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose

__all__ = [
    "inverse_depth_planes",
    "plane_homography",
    "plane_homographies",
    "index_to_depth",
    "source_footprint",
]


def inverse_depth_planes(num: int, near_m: float, far_m: float) -> np.ndarray:
    """``num`` depths (metres), uniform in inverse depth from ``near_m`` to ``far_m``
    (index 0 = nearest)."""
    inv = np.linspace(1.0 / near_m, 1.0 / far_m, num)
    return 1.0 / inv


def plane_homography(
    K_ref: PinholeCamera,
    K_src: PinholeCamera,
    src_from_ref: Pose,
    depth: float,
    normalize: bool = True,
) -> np.ndarray:
    """3x3 homography taking reference pixels (pixel-centre coords) to source pixels for
    the plane ``z = depth`` (metres) in the reference frame. ``normalize``: scaled so that
    ``H[2, 2] = 1``; without it, the third coordinate of ``H p`` is the point's depth in the
    source camera over ``depth`` (positive = in front of it; :func:`source_footprint`)."""
    n = np.array([0.0, 0.0, 1.0])
    H = K_src.K @ (src_from_ref.R + np.outer(src_from_ref.t, n) / depth) @ np.linalg.inv(K_ref.K)
    return H / H[2, 2] if normalize else H


def plane_homographies(
    K_ref: PinholeCamera,
    K_src: PinholeCamera,
    src_from_ref: Pose,
    depths: np.ndarray,
    normalize: bool = True,
) -> np.ndarray:
    """:func:`plane_homography` of every depth in ``depths`` (P,) metres at once: (P, 3, 3).
    ``H(d) = A + B / d`` with ``A = K_s R K_r^-1`` and ``B = K_s t n^T K_r^-1``, so a sweep's
    homographies are one broadcast instead of P small matrix products (2 s of Python a
    `paper` capture)."""
    Kr_inv = np.linalg.inv(K_ref.K)
    A = K_src.K @ src_from_ref.R @ Kr_inv
    B = K_src.K @ np.outer(src_from_ref.t, [0.0, 0.0, 1.0]) @ Kr_inv
    d = np.asarray(depths, np.float64)
    H = A[None] + B[None] / d[:, None, None]
    return H / H[:, 2:3, 2:3] if normalize else H


def index_to_depth(index: np.ndarray, near_m: float, far_m: float, num: int) -> np.ndarray:
    """Fractional plane index (any shape) -> depth in metres (inverse-depth interpolation)."""
    inv = 1.0 / near_m + (1.0 / far_m - 1.0 / near_m) * index / (num - 1)
    return 1.0 / inv


def _clip_polygon(poly: list[tuple[float, float]], a: float, b: float, c: float):
    """Sutherland-Hodgman: the part of convex polygon ``poly`` where ``a x + b y + c >= 0``."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def source_footprint(
    Hm: np.ndarray, ref_size: tuple[int, int], src_size: tuple[int, int], margin: int
) -> tuple[int, int, int, int] | None:
    """The reference pixels whose plane-homography image falls in the source view.

    ``Hm`` (3, 3) takes reference pixels to source pixels; ``ref_size`` and ``src_size`` are
    (width, height). The reference pixels ``p`` with ``Hm p`` in front of the source camera and
    within one pixel of the source image (bilinear sampling there still reads a source pixel)
    form the reference rectangle clipped by five half-planes, linear in ``p``: a convex polygon.
    ``Hm`` must not be normalised (``plane_homography(..., normalize=False)``): its sign
    tells in front from behind. Returns its bounding box grown by ``margin`` px and clipped to the reference image, as
    ``(x0, y0, x1, y1)`` with exclusive ends, or None where no reference pixel sees the source.
    Every reference pixel outside the box warps outside the source view."""
    W, H = ref_size
    Ws, Hs = src_size
    h0, h1, h2 = np.asarray(Hm, np.float64)
    poly = [(0.0, 0.0), (W - 1.0, 0.0), (W - 1.0, H - 1.0), (0.0, H - 1.0)]
    eps = 1e-9 * float(np.abs(h2).max())
    for a, b, c in (
        (h2[0], h2[1], h2[2] - eps),  # in front: q2 > 0
        (h0 + h2)[:3],  # q0 / q2 >= -1
        (Ws * h2 - h0)[:3],  # q0 / q2 <= Ws
        (h1 + h2)[:3],  # q1 / q2 >= -1
        (Hs * h2 - h1)[:3],  # q1 / q2 <= Hs
    ):
        poly = _clip_polygon(poly, float(a), float(b), float(c))
        if not poly:
            return None
    xs = [p[0] for p in poly]
    ys = [p[1] for p in poly]
    x0 = max(0, int(np.floor(min(xs))) - margin)
    y0 = max(0, int(np.floor(min(ys))) - margin)
    x1 = min(W, int(np.ceil(max(xs))) + margin + 1)
    y1 = min(H, int(np.ceil(max(ys))) + margin + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1
