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

What this module does (:func:`moving_bodies`): the points are clustered by where they are
(:func:`clusters`: k-means on the image direction and log depth in the reference phone's frame;
an object is compact there, and with enough clusters one rarely mixes it with what is behind
it), and the rig adjustment is run once more with every cluster moving at a velocity of its own
(:mod:`rigdata.geometry.rig_ba`'s moving bodies: the multi-body bundle adjustment of Ozden,
Schindler & Van Gool, PAMI 2010, with one constant velocity per cluster). A velocity common
to every cluster is a shift of each phone by its instant times it: the data cannot tell (the
weak velocity prior holds it), but the differences between clusters are determined, and their
chi-square (3 dof, from the joint covariance inflated as the poses') says whether two clusters
moved alike. The static scene is the set of mutually consistent clusters holding the most
points (the static majority, as in multi-body segmentation); a cluster whose velocity differs
from the reference's beyond ``p`` and by more than ``min_speed_mps`` moved. The caller leaves
its points out of the adjustment: the ground truth's poses come from the static scene alone.
Measured on 20700-0000 (16 clusters): the four clusters on the moving object agree with one
another within chi-square 30 and differ from every static one by >= 322; the static ones
agree within 20.

Tried and dropped (README, "Moving objects in SfM"): testing one cluster at a time (a velocity
for it, the rest static) and keeping the most significant: while the moving object pulls the
poses every cluster looks as if it moved, and a few near points, with the most leverage on the
poses, outscored each part of a moving object split across clusters.

An observation's instant is its view's exposure middle (:func:`view_instants`: the phone's
recorded start ``offset_ms`` plus half its ``exposure_time_ns``: where a moving object's blurred
image is centred). Not modelled: a rolling shutter reading a moving object row by row (its rows
at instants up to the readout time apart: the simulator does not render that either); an
object that turns.

Layer: ``sfm`` (numpy, scipy and the rig adjustment).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from rigdata.io.capture import Capture

__all__ = ["clusters", "moving_bodies", "view_instants"]


def view_instants(cap: Capture) -> dict[str, float] | None:
    """Each view's exposure middle (s) relative to the capture's reference instant: its
    ``metadata.frames.<view>.offset_ms`` (the phone's sensor timestamp against the leader's)
    plus half its ``exposure_time_ns`` (0 where not recorded). None unless every view records
    a finite ``offset_ms`` (nothing to tell the views' instants apart)."""
    frames = cap.metadata.get("frames") if isinstance(cap.metadata, dict) else None
    if not isinstance(frames, dict):
        return None

    def number(x) -> float | None:
        ok = isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
        return float(x) if ok else None

    out = {}
    for v in cap.views:
        f = frames.get(v.id)
        off = number(f.get("offset_ms")) if isinstance(f, dict) else None
        if off is None or abs(off) > 1e4:
            return None
        exp = number(f.get("exposure_time_ns"))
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


def _difference_chi2(V: np.ndarray, C: np.ndarray, a: int, b: int) -> float:
    """Clusters ``a`` and ``b``'s velocity difference against none (3 dof): ``V`` (B, 3), ``C``
    (B, 3, B, 3) their joint covariance."""
    d = V[a] - V[b]
    Cd = C[a, :, a] + C[b, :, b] - C[a, :, b] - C[b, :, a]
    try:
        return float(d @ np.linalg.solve(Cd, d))
    except np.linalg.LinAlgError:
        return float("nan")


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
    inflation: float = 1.0,
    seed: int = 0,
) -> dict:
    """The points of ``prob`` that moved, at the adjustment ``res`` (module docstring).

    ``obs_instant`` (N,) s each observation's instant; ``adjust(problem)`` runs the rig
    adjustment (as the caller's: its loss and priors). Clusters of fewer than
    ``min_points`` points stay with the static scene, untested. Returns ``{"points": indices
    into prob.points of the moving clusters' points, "moving": [{cluster, points, speed_mps
    (relative to the static scene's), chi2}], "static_clusters": n, "static_points": n,
    "clusters": k, "chi2_bound": the chi-square for p, "max_static_chi2": the largest among the
    static clusters against the reference}``; ``points`` empty when nothing moved (or the
    adjustment's covariance is singular: ``"singular": True``)."""
    from scipy.special import chdtri

    f = int(prob.fixed_phone)
    lab = clusters(res.points @ res.rig_R[f].T + res.rig_t[f], k, seed)
    sizes = np.bincount(lab)
    tested = np.flatnonzero(sizes >= min_points)
    bound = float(chdtri(3, p))  # the chi-square (3 dof) with chance p of two clusters alike
    out = {"points": np.zeros(0, int), "moving": [], "clusters": int(len(sizes))}
    out["chi2_bound"] = round(bound, 1)
    if len(tested) < 2:
        return out
    body = np.full(len(sizes), -1)  # the tested clusters are bodies 0..B-1
    body[tested] = np.arange(len(tested))
    r = adjust(
        replace(
            prob,
            rig_R=res.rig_R,
            rig_t=res.rig_t,
            intr=res.intr,
            points=res.points,
            motion=res.motion,
            point_body=body[lab],
            obs_body_time=np.asarray(obs_instant, float),
        )
    )
    if r.body_cov is None:
        return out | {"singular": True}
    V, C = r.body_velocity, r.body_cov * inflation**2
    B = len(tested)
    chi = np.array(
        [[_difference_chi2(V, C, a, b) if a != b else 0.0 for b in range(B)] for a in range(B)]
    )
    alike = chi <= bound  # NaN: not alike
    n = sizes[tested]
    ref = int(np.argmax([n[alike[a]].sum() for a in range(B)]))
    speed = np.linalg.norm(V - V[ref], axis=1)
    moved = ~alike[ref] & (speed >= min_speed_mps)
    static = ~moved
    out |= {
        "static_clusters": int(static.sum()),
        "static_points": int(n[static].sum() + sizes[sizes < min_points].sum()),
        "max_static_chi2": round(float(np.nanmax(np.where(static, chi[ref], np.nan))), 1),
        "moving": [
            {
                "cluster": int(tested[a]),
                "points": int(n[a]),
                "speed_mps": round(float(speed[a]), 3),
                "velocity_mps": [round(float(x), 3) for x in V[a] - V[ref]],
                "chi2": round(float(chi[ref, a]), 1),
            }
            for a in np.flatnonzero(moved)
        ],
    }
    out["points"] = np.flatnonzero(np.isin(lab, tested[moved]))
    return out
