"""Semi-global aggregation of a reference view's plane-sweep cost volume.

Semi-global matching (Hirschmüller, "Stereo processing by semiglobal matching and mutual
information", PAMI 2008) run over the planes of a multi-view plane sweep instead of a rectified
pair's disparities, as plane-sweep stereo does (Häne et al., "Real-time direct dense matching on
fisheye images using plane-sweeping stereo", 3DV 2014; the tSGM of Rothermel et al., "SURE", 2012).
Along each of ``paths`` (4 or 8) image directions r, every pixel p's cost at plane d is

    L_r(p, d) = C(p, d) + min(L_r(p - r, d), L_r(p - r, d ± 1) + P1, min_k L_r(p - r, k) + P2)
                - min_k L_r(p - r, k)

and the plane chosen is the argmin of S(p, d) = sum_r L_r(p, d). P1 charges a step of one
plane (a slanted surface), P2 a larger jump; P2 is divided by the grey-level step between p and
p - r where it exceeds ``grad`` (the paper's P2 / |I_p - I_q|, bounded below by P1), so depth
may jump where the image has an edge. A wide, weakly textured surface whose own cost curves are
flat takes the plane that its textured surroundings and borders agree on, instead of whichever
plane the noise favours (measured in docs/measurements.md, "Semi-global aggregation").

The volume is the sweep's bilaterally filtered slices, held per pixel (``(H W, D)``) so that the
inner loop over the planes reads contiguous memory: uint16, the cost scaled by
:data:`SCALE` (the filtered ZNCC cost lies in 0..256: resolution 1/64 of a grey level). Written
with numba because the recursion along a path is sequential per pixel and no array library runs
it without a volume-sized temporary per step.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["SCALE", "SgmVolume", "volume_bytes"]

#: the stored cost's scale: uint16 = round(cost * SCALE), cost in 0..1023
SCALE = 64.0
#: planes staged before they are written into the per-pixel volume
BLOCK = 16


def volume_bytes(width: int, height: int, planes: int) -> int:
    """Bytes one view's aggregation holds: the uint16 costs and the float32 sums, per pixel and
    plane (6 bytes), the staged slices and the scans' row buffers."""
    return width * height * (planes * 6 + min(BLOCK, planes) * 4) + 16 * width * planes * 4


class SgmVolume:
    """One reference view's cost volume, filled a plane at a time (:meth:`put`), then aggregated
    (:meth:`solve`).

    guide (H, W) or (H, W, C) float32 levels (the reference, grey or colour: the step between
    neighbours is the largest over the channels); p1, p2 in cost units (the filtered cost's,
    128 (1 - ZNCC) for ZNCC); grad in levels; paths 4 or 8."""

    def __init__(
        self, guide: np.ndarray, planes: int, p1: float, p2: float, grad: float, paths: int
    ):
        H, W = guide.shape[:2]
        self.shape, self.planes = (H, W), planes
        g = guide if guide.ndim == 3 else guide[:, :, None]
        self.guide = np.ascontiguousarray(g, np.float32)
        self.p1, self.p2, self.grad, self.paths = float(p1), float(p2), float(grad), int(paths)
        self.cost = np.empty((H * W, planes), np.uint16)
        # slices are staged BLOCK at a time and written per pixel in one contiguous run: a
        # slice written straight into the per-pixel volume touches one cache line per pixel
        # for 2 bytes (measured: 1.0 s a `paper` view against 0.2 s staged)
        self._stage = np.empty((min(BLOCK, planes), H * W), np.float32)
        self._k0, self._n = 0, 0

    def put(self, k: int, f: np.ndarray) -> None:
        """Store plane ``k``'s filtered slice ``f`` (H, W) float32 cost units (planes in any
        order; in order they are staged and written a block at a time)."""
        if self._n and k != self._k0 + self._n:
            self._flush()
        if not self._n:
            self._k0 = k
        self._stage[self._n] = np.ravel(f)
        self._n += 1
        if self._n == self._stage.shape[0] or self._k0 + self._n == self.planes:
            self._flush()

    def _flush(self) -> None:
        if self._n:
            _put_block(self._stage, self._n, self._k0, np.float32(SCALE), self.cost)
            self._n = 0

    def solve(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The aggregated argmin: ``(cost, idx, s_min, s_prev, s_next)``, flat (H W,): the filtered
        cost at the chosen plane (float32 cost units), the plane (int32), and the three costs for
        the sub-plane parabola there and at the planes either side (inf at the ends): the
        pixel's own filtered costs where they have a local minimum at the plane, the summed
        path costs elsewhere."""
        self._flush()
        H, W = self.shape
        D = self.planes
        S = np.empty((H * W, D), np.float32)
        inv = np.float32(1.0 / SCALE)
        for forward in (True, False):
            _scan(
                self.cost, H, W, D, self.guide, forward, self.paths,
                np.float32(self.p1), np.float32(self.p2), np.float32(self.grad), inv, S,
            )  # fmt: skip
        n = H * W
        out = (
            np.empty(n, np.float32),
            np.empty(n, np.int32),
            np.empty(n, np.float32),
            np.empty(n, np.float32),
            np.empty(n, np.float32),
        )
        _argmin(S, self.cost, inv, *out)
        return out


@njit(nogil=True, cache=True)
def _put_block(stage, n, k0, scale, cost):
    """Planes k0 .. k0 + n - 1 from ``stage`` (n rows of H W) into the per-pixel volume."""
    for p in range(cost.shape[0]):
        for j in range(n):
            v = stage[j, p] * scale + np.float32(0.5)
            if not v < 65535.0:  # also NaN
                v = 65535.0
            elif v < 0:
                v = 0.0
            cost[p, k0 + j] = np.uint16(v)


@njit(nogil=True, cache=True, fastmath=True)
def _step(cf, q_l, q_min, penalty2, p1, D, tmp, out, acc):
    """L at a pixel whose costs are ``cf`` (D,) from its predecessor's ``q_l`` (D,) and its
    minimum: written to ``out`` (D,) and added to ``acc`` (D,); returns out's minimum. One
    branch-free pass over the inner planes, which the compiler vectorises (``tmp`` unused)."""
    big = q_min + penalty2
    v = min(min(q_l[0], q_l[1] + p1), big)
    lv = cf[0] + v - q_min
    out[0] = lv
    acc[0] += lv
    m = lv
    for d in range(1, D - 1):
        v = min(min(q_l[d], min(q_l[d - 1], q_l[d + 1]) + p1), big)
        lv = cf[d] + v - q_min
        out[d] = lv
        acc[d] += lv
        m = min(m, lv)
    v = min(min(q_l[D - 1], q_l[D - 2] + p1), big)
    lv = cf[D - 1] + v - q_min
    out[D - 1] = lv
    acc[D - 1] += lv
    return min(m, lv)


@njit(nogil=True, cache=True, fastmath=True)
def _scan(cost, H, W, D, guide, forward, npaths, p1, p2, grad, inv, S):
    """Half of the aggregation in one raster scan: forward (rows down, pixels left to right)
    the directions whose predecessor lies left, up, up-left and up-right; backward the four
    opposite ones. ``npaths`` 4 = the first two of each scan (the row and the column), 8 = all
    four. Forward writes S (H W, D), backward adds to it: the volume is read twice and S
    written twice whatever the number of paths. A pixel whose predecessor lies outside the
    image starts a path (L = C)."""
    sgn = 1 if forward else -1
    # (dx, dy) per direction, the predecessor being (x - dx, y - dy)
    dxs = np.array([sgn, 0, sgn, -sgn])
    dys = np.array([0, sgn, sgn, sgn])
    nd = 2 if npaths == 4 else 4
    nc = guide.shape[2]
    prev = np.empty((nd, W, D), np.float32)
    cur = np.empty((nd, W, D), np.float32)
    pmin = np.empty((nd, W), np.float32)
    cmin = np.empty((nd, W), np.float32)
    cf = np.empty(D, np.float32)
    acc = np.empty(D, np.float32)
    tmp = np.empty(D, np.float32)
    for yi in range(H):
        y = yi if forward else H - 1 - yi
        for xi in range(W):
            x = xi if forward else W - 1 - xi
            p = y * W + x
            for d in range(D):
                cf[d] = cost[p, d] * inv
                acc[d] = 0.0
            for r in range(nd):
                dx, dy = dxs[r], dys[r]
                qx, qy = x - dx, y - dy
                out = cur[r, x]
                if qx < 0 or qx >= W or qy < 0 or qy >= H:
                    m = np.float32(np.inf)
                    for d in range(D):
                        out[d] = cf[d]
                        acc[d] += cf[d]
                        m = min(m, cf[d])
                    cmin[r, x] = m
                    continue
                g = np.float32(0.0)
                for c in range(nc):
                    g = max(g, abs(guide[y, x, c] - guide[qy, qx, c]))
                pen = p2
                if g > grad:
                    pen = p2 * grad / g
                if pen < p1:
                    pen = p1
                if dy == 0:
                    cmin[r, x] = _step(cf, cur[r, qx], cmin[r, qx], pen, p1, D, tmp, out, acc)
                else:
                    cmin[r, x] = _step(cf, prev[r, qx], pmin[r, qx], pen, p1, D, tmp, out, acc)
            if forward:
                for d in range(D):
                    S[p, d] = acc[d]
            else:
                for d in range(D):
                    S[p, d] += acc[d]
        prev, cur = cur, prev
        pmin, cmin = cmin, pmin


@njit(nogil=True, cache=True)
def _argmin(S, cost, inv, best, idx, smin, sprev, snext):
    n, D = S.shape
    inf = np.float32(np.inf)
    for p in range(n):
        b = 0
        bv = S[p, 0]
        for d in range(1, D):
            if S[p, d] < bv:
                bv = S[p, d]
                b = d
        idx[p] = b
        best[p] = cost[p, b] * inv
        if 0 < b < D - 1 and cost[p, b - 1] > cost[p, b] < cost[p, b + 1]:
            # the pixel's own filtered costs have their minimum at the chosen plane: the
            # sub-plane parabola through them, as without the aggregation (the summed costs'
            # curvature is mostly the penalties', which pull the parabola to the plane)
            smin[p] = best[p]
            sprev[p] = cost[p, b - 1] * inv
            snext[p] = cost[p, b + 1] * inv
        else:
            smin[p] = bv
            sprev[p] = S[p, b - 1] if b > 0 else inf
            snext[p] = S[p, b + 1] if b < D - 1 else inf
