"""Moving objects found in a rig adjustment: clusters of points that moved between the phones'
exposures (issue 26).

A rig's phones are triggered over a radio link, so their exposures start a few milliseconds
apart (and last 2-16 ms each); an object moving through the scene at 1 m/s is a few
millimetres elsewhere in each phone's images. One point on it is no evidence (a track's
displacement of a few millimetres, mostly along the viewing direction, is within its
triangulation's noise; and each phone has its own instant, so a phone's pose error looks like
motion), but a thousand of them pull the phones' poses together: measured on a realistic
``paper`` capture (20700-0000), 1,454 of 4,623 points on a moving object took the poses 9.3 mm
and 0.135 deg off the truth (0.25 mm / 0.005 deg with them left out).

What this module does (:func:`moving_bodies`), in three steps:

1. The points are clustered by where they are (:func:`clusters`: k-means on the image direction
   and log depth in the reference phone's frame; an object is compact there, and with enough
   clusters one rarely mixes it with what is behind it), and the rig adjustment is run once
   more with every cluster moving at a velocity of its own (:mod:`rigdata.geometry.rig_ba`'s
   moving bodies: the multi-body bundle adjustment of Ozden, Schindler & Van Gool, PAMI 2010,
   with one constant velocity per cluster). A velocity common to every cluster is a shift of
   each phone by its instant times it, which the data cannot tell (the weak velocity prior
   holds it); the differences between clusters are determined, and their chi-square (3 dof,
   the joint covariance inflated as the poses') says whether two clusters moved alike.
2. Candidate bodies: each cluster with the clusters that moved alike with it, leaving out the
   clusters alike with every other (far points: their velocity is nearly that of the phones
   turning in proportion to their instants, so it tells nothing), and any candidate holding
   more than ``max_fraction`` of the points (the static majority).
3. The candidate that explains the joint fit best (the least Gauss-Markov misfit of "the
   candidate at one velocity, every other cluster at another" on the joint estimate: Wald's
   linearisation of refitting each) is fitted on its own, the rest static; it moved if its
   velocity's chi-square is beyond ``p`` and it is faster than ``min_speed_mps``.
4. The best candidate apart from it is fitted with it, both moving, the rest static: where it
   moved too (beyond ``p``, faster than ``min_speed_mps``), the two groups moved against each
   other and the rest cannot tell which one did, so both are left out.

The caller leaves its points out of the adjustment (the ground truth's poses come from the
static scene alone) and searches again. Measured on 20700-0000 (16 clusters): the four clusters
on the moving object agree with one another within chi-square 30 and differ from every static
one by >= 322; the static ones agree within 20: one candidate, 1,056 points, chi-square 7,897.
On 21000-0007 (an object at 1.6 m, the background at 5 m) nine far clusters were alike with
every other, and both the object (420 points) and a group of near static points (272) moved
against the rest; the object's candidate fits far better (misfit 127 against 465-1,399;
refitted: a cost decrease of 872 sigma^2 against 420) and its velocity comes out within 0.07
m/s of the simulator's.
On 21100-0003 (fresh for the test, seen since) a group of 76 static points (none on the
object) and the object's 632 moved against each other, the twelve other clusters alike with
both: the static group had the lower misfit (168 against 188) and, fitted alone, a velocity
the object's negative (-0.20, 0.05, 0.47 against the truth's 0.19, -0.04, -0.44); fitted
together both moved (chi-square 110 and 118), so step 4 leaves both out. On 21000-0007 the
second group's chi-square together with the object is 1.2: kept.

Tried and dropped (README, "Moving objects in SfM"): testing one cluster at a time (a velocity
for it, the rest static) and keeping the most significant: while the moving object pulls the
poses every cluster looks as if it moved, and a few near points, with the most leverage on the
poses, outscored each part of a moving object split across clusters. Taking as static the
mutually alike clusters that hold the most points: on 21000-0007 the far clusters, alike with
everything, made the object and the near points both "static".

An observation's instant is its view's exposure middle (:func:`view_instants`: the phone's
recorded start ``offset_ms`` plus half its ``exposure_time_ns``: where a moving object's blurred
image is centred). Not modelled: a rolling shutter reading a moving object row by row (its rows
at instants up to the readout time apart: the simulator does not render that either); an
object that turns.

Layer: ``sfm`` (numpy, scipy and the rig adjustment).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from rigdata.io.capture import Capture, frame_number

__all__ = ["clusters", "moving_bodies", "view_instants"]


def view_instants(cap: Capture) -> dict[str, float] | None:
    """Each view's exposure middle (s) relative to the capture's reference instant: its
    ``metadata.frames.<view>.offset_ms`` (the phone's sensor timestamp against the leader's)
    plus half its ``exposure_time_ns`` (0 where not recorded). None unless every view records
    a finite ``offset_ms`` (nothing to tell the views' instants apart)."""
    out = {}
    for v in cap.views:
        off = frame_number(cap.metadata, v.id, "offset_ms")
        if off is None or abs(off) > 1e4:
            return None
        exp = frame_number(cap.metadata, v.id, "exposure_time_ns")
        out[v.id] = off * 1e-3 + (0.5e-9 * exp if exp is not None and 0 < exp < 1e10 else 0.0)
    return out


def clusters(points_cam: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """(M,) int cluster of each point: k-means (scipy's ``kmeans2``, k-means++ seeding from
    ``seed``) on the image direction ``(x/z, y/z)`` and ``log z`` of ``points_cam`` (M, 3),
    metres in a reference camera's frame, each feature scaled to unit variance."""
    from scipy.cluster.vq import kmeans2

    z = np.maximum(points_cam[:, 2], 1e-3)
    f = np.c_[points_cam[:, 0] / z, points_cam[:, 1] / z, np.log(z)]
    f = (f - f.mean(0)) / np.maximum(f.std(0), 1e-12)
    k = max(1, min(int(k), len(f)))
    _, lab = kmeans2(f, k, seed=np.random.default_rng(seed), minit="++")
    return lab.astype(int)


def _chi2(d: np.ndarray, C: np.ndarray) -> float:
    """``d' C^-1 d`` (NaN where ``C`` is singular)."""
    try:
        return float(d @ np.linalg.solve(C, d))
    except np.linalg.LinAlgError:
        return float("nan")


def _difference_chi2(V: np.ndarray, C: np.ndarray, a: int, b: int) -> float:
    """Clusters ``a`` and ``b``'s velocity difference against none (3 dof): ``V`` (B, 3), ``C``
    (B, 3, B, 3) their joint covariance."""
    return _chi2(V[a] - V[b], C[a, :, a] + C[b, :, b] - C[a, :, b] - C[b, :, a])


def _body_row(r, b: int, clusters: list[int], on: np.ndarray, inflation: float) -> dict | None:
    """Body ``b`` of the adjustment ``r`` (its points ``on``, its clusters): points, speed,
    velocity and the velocity's chi-square against none (the covariance inflated); None where
    the covariance is singular."""
    if r.body_cov is None:
        return None
    v = r.body_velocity[b]
    return {
        "clusters": clusters,
        "points": int(on.sum()),
        "speed_mps": round(float(np.linalg.norm(v)), 3),
        "velocity_mps": [round(float(x), 3) for x in v],
        "chi2": round(_chi2(v, r.body_cov[b, :, b] * inflation**2), 1),
    }


def moving_bodies(
    prob,
    res,
    obs_instant: np.ndarray,
    adjust: Callable,
    *,
    k: int = 16,
    p: float = 1e-9,
    min_speed_mps: float = 0.1,
    min_points: int = 10,
    max_fraction: float = 0.5,
    inflation: float = 1.0,
    seed: int = 0,
) -> dict:
    """The points of ``prob`` on the one body that moved most clearly, at the adjustment
    ``res`` (module docstring).

    ``obs_instant`` (N,) s each observation's instant; ``adjust(problem)`` runs the rig
    adjustment (as the caller's: its loss and priors). Clusters of fewer than ``min_points``
    points stay with the static scene, untested; a candidate body holding more than
    ``max_fraction`` of the points is not one (the static majority). Returns ``{"points":
    indices into prob.points of the moving body's points (empty: none moved), "moving":
    [{cluster, points, speed_mps, velocity_mps, chi2}] its clusters (each one's velocity against
    the body's static rest, from the joint fit), "body": {clusters, points, speed_mps,
    velocity_mps, chi2, cost_decrease} (the body fitted on its own: its velocity's chi-square
    against none, and the cost it takes off in units of sigma^2), "candidates": [{clusters,
    points, chi2, cost_decrease}], "clusters": k, "alike_with_all": n (clusters whose velocity
    tells nothing), "max_alike_chi2": the largest chi-square between two alike clusters,
    "chi2_bound", "second": {clusters, points, speed_mps, velocity_mps, chi2, left_out} (step
    4: the next candidate fitted with the body; ``left_out`` where it moved too, its points then
    in ``points``)}``; ``"singular": True`` where the joint fit's covariance is singular."""
    from scipy.special import chdtri

    f = int(prob.fixed_phone)
    lab = clusters(res.points @ res.rig_R[f].T + res.rig_t[f], k, seed)
    sizes = np.bincount(lab)
    tested = np.flatnonzero(sizes >= min_points)
    bound = float(chdtri(3, p))  # the chi-square (3 dof) with chance p of two clusters alike
    out = {"points": np.zeros(0, int), "moving": [], "candidates": [], "clusters": int(len(sizes))}
    out["chi2_bound"] = round(bound, 1)
    if len(tested) < 2:
        return out
    base = replace(
        prob,
        rig_R=res.rig_R,
        rig_t=res.rig_t,
        intr=res.intr,
        points=res.points,
        motion=res.motion,
        obs_body_time=np.asarray(obs_instant, float),
    )
    # 1. every tested cluster at a velocity of its own: which clusters moved alike
    body = np.full(len(sizes), -1)
    body[tested] = np.arange(len(tested))
    r = adjust(replace(base, point_body=body[lab]))
    if r.body_cov is None:
        return out | {"singular": True}
    V, C = r.body_velocity, r.body_cov * inflation**2
    B = len(tested)
    chi = np.array(
        [[_difference_chi2(V, C, a, b) if a != b else 0.0 for b in range(B)] for a in range(B)]
    )
    alike = chi <= bound  # NaN: not alike
    everyone = alike.all(axis=1)  # a velocity that tells nothing (far points: module docstring)
    out["alike_with_all"] = int(everyone.sum())
    out["max_alike_chi2"] = round(float(np.nanmax(np.where(alike, chi, np.nan))), 1)
    # 2. the candidate bodies: each informative cluster with those that moved alike with it
    cands = []
    for a in np.flatnonzero(~everyone):
        g = tuple(np.flatnonzero(alike[a] & ~everyone))
        if g not in cands and sizes[tested[list(g)]].sum() <= max_fraction * len(lab):
            cands.append(g)
    # 3. the candidate that explains the joint fit best (the least misfit of "it moves at one
    # velocity, the rest at another", Wald's linearisation of refitting each: Gauss-Markov on the
    # joint estimate), then fitted on its own, the rest static, for its figures
    Cflat = C.reshape(3 * B, 3 * B)
    try:
        W = np.linalg.inv(Cflat + 1e-12 * np.eye(3 * B))
    except np.linalg.LinAlgError:
        return out | {"singular": True}
    x = V.reshape(-1)
    misfit = {}
    for g in cands:
        A = np.zeros((3 * B, 6))
        for b in range(B):
            A[3 * b : 3 * b + 3, (3 if b in g else 0) : (6 if b in g else 3)] = np.eye(3)
        theta = np.linalg.lstsq(A.T @ W @ A, A.T @ W @ x, rcond=None)[0]
        e = x - A @ theta
        misfit[g] = float(e @ W @ e)
    best = None
    if cands:
        g = min(cands, key=misfit.get)
        on = np.isin(lab, tested[list(g)])
        r0 = adjust(base)
        rb = adjust(replace(base, point_body=np.where(on, 0, -1)))
        row = _body_row(rb, 0, [int(tested[a]) for a in g], on, inflation)
        if row is not None:
            row["cost_decrease"] = round(
                float((r0.cost - rb.cost) / max(r0.sigma_px, 1e-9) ** 2), 1
            )
            best = (row, g, on)
    out["candidates"] = [
        {
            "clusters": [int(tested[a]) for a in g],
            "points": int(sizes[tested[list(g)]].sum()),
            "misfit": round(misfit[g], 1),
        }
        for g in cands
    ]
    if best is None or not best[0]["chi2"] > bound or best[0]["speed_mps"] < min_speed_mps:
        return out
    row, g, on = best
    rest = [b for b in range(B) if b not in g and not everyone[b]] or [
        b for b in range(B) if b not in g
    ]
    ref = max(rest, key=lambda b: sizes[tested[b]])
    out["body"] = row
    out["moving"] = [
        {
            "cluster": int(tested[a]),
            "points": int(sizes[tested[a]]),
            "speed_mps": round(float(np.linalg.norm(V[a] - V[ref])), 3),
            "velocity_mps": [round(float(x), 3) for x in V[a] - V[ref]],
            "chi2": round(float(chi[ref, a]), 1),
        }
        for a in g
    ]
    out["points"] = np.flatnonzero(on)
    # 4. the best candidate apart from it, both moving at once, the rest static: where that one
    # moved too, the two moved against each other and the rest cannot tell which (far points
    # alike with both): both are left out (module docstring, 21100-0003)
    others = [h for h in cands if not set(h) & set(g)]
    if others:
        h = min(others, key=misfit.get)
        on2 = np.isin(lab, tested[list(h)])
        pb = np.where(on, 0, np.where(on2, 1, -1))
        r2 = adjust(replace(base, point_body=pb))
        second = _body_row(r2, 1, [int(tested[a]) for a in h], on2, inflation)
        if second is not None:
            out["second"] = second
            if second["chi2"] > bound and second["speed_mps"] >= min_speed_mps:
                second["left_out"] = True
                out["points"] = np.flatnonzero(on | on2)
    return out
