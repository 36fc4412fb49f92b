"""Occlusion sets and occlusion confidence of a rectified pair (paper supplement B.2), pure numpy.

The paper writes its equations with *signed* disparities: ``x' = x + D_r(x, y)``
maps a right pixel into the left image and ``D_l = -D_r`` for a consistent pair.
rigdata stores both disparities positive (DESIGN.md): ``x_left = x_right + d_r``
and ``x_right = x_left - d_l``, i.e. ``D_r = d_r`` and ``D_l = -d_l``. Substituting,
the right view's set becomes

    Occ_r = {(x, y) : x' = x + d_r(x, y),
             0 <= x' < W,                                   (in the left view's field)
             |d_r(x, y) - d_l(x', y)| > Delta,              (left/right check fails)
             |d_l(x', y) - d_r(x' - d_l(x', y), y)| <= Delta,  (the occluder is consistent)
             d_l(x', y) > d_r(x, y)}                         (the occluder is in front)

and, mirrored, the left view's set (pixels of the left view hidden in the right one)

    Occ_l = {(x, y) : x' = x - d_l(x, y),
             0 <= x' < W,
             |d_l(x, y) - d_r(x', y)| > Delta,
             |d_r(x', y) - d_l(x' + d_r(x', y), y)| <= Delta,
             d_r(x', y) > d_l(x, y)}.

``C_occ(x, y) = C_self(x, y) * C_other(x', y)`` on the set, 0 elsewhere. Fractional
``x'`` are rounded to the nearest pixel. A disparity of 0 means unknown: such a
pixel is never in a set (its confidence is 0 anyway), nor can it be an occluder.

``margin`` (rigdata's addition, 0 = the paper): the last two conditions must also hold
at ``x' + s``, ``x' + 2s`` ... ``x' + margin s`` (``s`` = +1 for the right view, -1 for the
left), i.e. the occluder must stay in front for ``margin`` pixels beyond ``x'`` away from
the occluded side. Why: a plane sweep fattens a foreground object by a pixel or two
into its background (the cost window straddles the edge), and the other view's fattened
border then "occludes" visible pixels at the far end of each occluded strip: on held-out
simulated captures those were most of the false occlusions (README, occlusion ablation).
The price is ``margin`` pixels of recall at that end of every strip.

``rows`` and ``near`` (rigdata's additions, issue 27; 0 = the paper) widen that margin to the
strip's other sides, so that a pixel is only marked occluded where it stays occluded if any
depth edge involved is misplaced by a few pixels (the localisation error of a windowed
matcher at a discontinuity, about half its window: Scharstein & Szeliski 2002, IJCV 47,
"foreground fattening"; the same reason Middlebury's evaluation treats a band around depth
discontinuities apart):

- ``rows``: the occluder must also be consistent and in front on the ``rows`` rows above and
  below (at ``x'`` and at each margin column). A foreground fattened upwards or downwards in
  the other view otherwise "occludes" the visible background along its top and bottom edges.
- ``near``: the ``near`` pixels of this view next to the pixel on the occluding side
  (``x - s`` ... ``x - near s``) must be in the set too, i.e. the pixel lies at least ``near``
  pixels inside its strip. Where this view's own foreground edge was placed too far into the
  foreground (its window took the background's texture), the foreground pixels next to the
  strip carry the background's disparity and pass every test above.

Each costs recall at the strip's ends only; a strip narrower than ``margin + near + 1`` px
disappears. Measured in docs/measurements.md ("Occlusion masks with a margin on every side").
"""

from __future__ import annotations

import numpy as np

__all__ = ["occlusion_set", "occlusion_confidence"]


def occlusion_set(
    d_self: np.ndarray,
    d_other: np.ndarray,
    side: str,
    delta: float = 1.0,
    margin: int = 0,
    rows: int = 0,
    near: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of view ``side`` ('right' | 'left') that the other view cannot see (B.2).

    ``d_self``, ``d_other`` (H, W) positive disparities, px (0 = unknown); ``margin``
    pixels the occluder must extend beyond ``x'``, ``rows`` rows it must extend above and
    below, ``near`` pixels the pixel must lie inside its strip (module docstring; all 0 =
    the paper). Returns the mask (H, W) bool and ``x'`` (H, W) int, the column of each
    pixel in the other view (-1 where it falls outside).
    """
    if side not in ("right", "left"):
        raise ValueError("side must be 'right' or 'left'")
    if min(margin, rows, near) < 0:
        raise ValueError("margin, rows and near must be >= 0")
    H, W = d_self.shape
    sgn = 1.0 if side == "right" else -1.0  # right -> left: x + d;  left -> right: x - d
    rr = np.arange(H)[:, None]
    x = np.arange(W)[None, :]
    xp = np.rint(x + sgn * d_self).astype(np.int64)
    in_view = (xp >= 0) & (xp < W) & (d_self > 0)
    xpc = np.clip(xp, 0, W - 1)
    d_o = d_other[rr, xpc]  # the other view's disparity at x'
    fails = np.abs(d_self - d_o) > delta
    mask = in_view & fails
    for k in range(int(margin) + 1):
        xk = xp + int(sgn) * k
        inside = (xk >= 0) & (xk < W)
        for dy in range(-int(rows), int(rows) + 1):
            mask &= inside & _occluder(d_self, d_other, xk, sgn, delta, dy)
    if near:
        mask = _inside_strip(mask, int(sgn), int(near))
    return mask, np.where(in_view, xp, -1)


def _occluder(d_self, d_other, xp, sgn, delta, dy: int = 0) -> np.ndarray:
    """(H, W) bool: the other view's pixel at column ``xp``, ``dy`` rows below this pixel's
    row (clipped to the image), is consistent (where it maps back into this view, on its own
    row, the disparity agrees within ``delta``) and in front of this view's pixel."""
    H, W = d_self.shape
    rr = np.clip(np.arange(H)[:, None] + int(dy), 0, H - 1)
    d_o = d_other[rr, np.clip(xp, 0, W - 1)]
    back = np.rint(np.clip(xp, 0, W - 1) - sgn * d_o).astype(np.int64)
    back_ok = (back >= 0) & (back < W)
    d_back = d_self[rr, np.clip(back, 0, W - 1)]
    return back_ok & (d_o > 0) & (np.abs(d_o - d_back) <= delta) & (d_o > d_self)


def _inside_strip(mask: np.ndarray, sgn: int, near: int) -> np.ndarray:
    """``mask`` (H, W) bool where the ``near`` pixels at ``x - sgn``, ``x - 2 sgn`` ... (the
    occluding side) are in ``mask`` too (outside the image counts as not)."""
    out = mask.copy()
    for j in range(1, near + 1):
        shifted = np.zeros_like(mask)
        if sgn > 0:
            shifted[:, j:] = mask[:, :-j]
        else:
            shifted[:, :-j] = mask[:, j:]
        out &= shifted
    return out


def occlusion_confidence(
    d_self: np.ndarray,
    d_other: np.ndarray,
    c_self: np.ndarray,
    c_other: np.ndarray,
    side: str,
    delta: float = 1.0,
    margin: int = 0,
    rows: int = 0,
    near: int = 0,
) -> np.ndarray:
    """C_occ (H, W) float32 in 0..1 of view ``side``: ``C_self(x, y) * C_other(x', y)`` on Occ, else 0."""
    mask, xp = occlusion_set(d_self, d_other, side, delta, margin, rows, near)
    rr = np.arange(d_self.shape[0])[:, None]
    c_o = c_other[rr, np.clip(xp, 0, d_self.shape[1] - 1)]
    return np.where(mask, c_self * c_o, 0.0).astype(np.float32)
