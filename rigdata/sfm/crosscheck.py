"""Cross-checks that a wrong minimum of SfM fails (issue 29): figures computed from one solution
and compared by :mod:`rigdata.stages.sfm` against the bounds of :class:`SfmConfig`.

A wrong minimum of a near-parallel rig can reproject as well as the right one (0.37 px with a
phone 45 mm off), so the reprojection error alone cannot reject it. Each check here looks at the
solution from a side that the adjustment did not optimise:

- :func:`rig_offsets`: the rig-free model (before the rig is imposed) against each phone's
  prior wide<->tele ``cam_from_rig``: a model that bent to fit the matches recovers offsets the
  phones do not have. With :func:`rigdata.sfm.rig.scale_to_metric`'s per-phone scale ratios.
- :func:`residual_profile`: each view's reprojection residuals against the pooled ones: a view
  that the solution fits worse than the others is the one whose pose it got wrong.
- :func:`row_drift`: each view's residuals against the image row: a rolling shutter read out
  while the rig moves images every row from its own pose, and what the points cannot absorb
  of it is left as residuals that change steadily from the top row to the bottom.
- :func:`attempt_agreement`: two solutions from different initial pairs (when SfM retried
  an uncertain attempt): the tracks, their filtering and so the minimum depend on the path, and
  on a weakly determined rig two paths can end centimetres apart at the same reprojection
  error (tuning small 6100-0017: 109 mm).
- :func:`split_agreement`: two solutions, each from half of the tracks, started from the
  solution: their disagreement is an empirical measure of how well the data determine each
  pose (the delete-half jackknife, Efron & Tibshirani, "An introduction to the bootstrap",
  1993, ch. 11), independent of the covariance's model of the noise.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rigdata.geometry.camera import Camera, Pose, rotation_angle_deg
from rigdata.io.capture import Capture, frame_number

__all__ = [
    "attempt_agreement",
    "capture_sync",
    "residual_profile",
    "rig_offsets",
    "row_drift",
    "split_agreement",
]


def rig_offsets(cap: Capture, views: dict[str, tuple[Camera, Pose]]) -> dict[str, dict]:
    """Per phone with both cameras in ``views`` (a rig-free model, already scaled metric): the
    recovered ``tele_from_wide`` against the prior's, ``rotation_deg`` (the angle between the
    two rotations) and ``offset_mm`` (the distance between the two translations, metres x 1000).
    """
    from rigdata.sfm.rig import tele_from_wide

    out = {}
    for v in cap.views:
        w = cap.phone_view(v.phone, "wide")
        if v.camera != "tele" or w is None or v.id not in views or w.id not in views:
            continue
        model = views[v.id][1] @ views[w.id][1].inverse()
        prior = tele_from_wide(cap, v)
        out[v.phone] = {
            "rotation_deg": float(rotation_angle_deg(model.R @ prior.R.T)),
            "offset_mm": float(1000 * np.linalg.norm(model.t - prior.t)),
        }
    return out


def residual_profile(
    residuals_px: np.ndarray,
    obs_cam: np.ndarray,
    vids: list[str],
    kinds: list[str] | None = None,
) -> dict:
    """Each view's reprojection residuals (``residuals_px`` (N,) px, ``obs_cam`` (N,) the view
    index into ``vids``): ``median_px``, ``p90_px``, ``observations`` and ``ratio`` (its median
    over the pooled median), with the pooled ``median_px`` and the worst view's ratio.

    ``kinds`` (one per view, e.g. "wide" / "tele"; None = one kind): a view's ratio is over the
    pooled median of the views of its kind (``kind_median_px``). Refined keypoints
    (:mod:`rigdata.sfm.track_refine`) are aligned to a wide reference, a tele's at 2-3x the
    scale: the two kinds' residuals differ on good solutions, each kind's views do not."""
    r = np.asarray(residuals_px, float)
    oc = np.asarray(obs_cam, int)
    ok = np.isfinite(r)
    pooled = float(np.median(r[ok])) if ok.any() else 0.0
    kinds = list(kinds) if kinds is not None else ["all"] * len(vids)
    kind_median = {}
    for k in sorted(set(kinds)):
        m = ok & np.isin(oc, [i for i, kk in enumerate(kinds) if kk == k])
        kind_median[k] = float(np.median(r[m])) if m.any() else 0.0
    views = {}
    for i, v in enumerate(vids):
        ri = r[(oc == i) & ok]
        if not len(ri):
            continue
        med = float(np.median(ri))
        base = kind_median[kinds[i]]
        views[v] = {
            "median_px": med,
            "p90_px": float(np.percentile(ri, 90)),
            "observations": len(ri),
            "ratio": med / base if base > 0 else 1.0,
        }
    worst = max(views, key=lambda v: views[v]["ratio"], default=None)
    return {
        "median_px": pooled,
        "kind_median_px": kind_median,
        "views": views,
        "worst_view": worst,
        "worst_ratio": views[worst]["ratio"] if worst else 1.0,
    }


def capture_sync(metadata: dict) -> dict | None:
    """The spread of the views' exposure starts as the capture records them
    (``metadata.frames.<view>.offset_ms``, the layout ``rigdata import`` and ``rigdata simulate
    --realism motion`` write, from the phones' sensor timestamps): ``spread_ms`` (latest minus
    earliest), ``earliest`` and ``latest`` (view, offset ms); None when the capture records no
    times (two or more finite offsets are needed)."""
    frames = metadata.get("frames") if isinstance(metadata, dict) else None
    if not isinstance(frames, dict):
        return None
    offs = {}
    for v in frames:
        if (o := frame_number(metadata, v, "offset_ms")) is not None:
            offs[str(v)] = o
    if len(offs) < 2:
        return None
    lo, hi = min(offs, key=offs.get), max(offs, key=offs.get)
    return {
        "spread_ms": offs[hi] - offs[lo],
        "earliest": [lo, offs[lo]],
        "latest": [hi, offs[hi]],
        "offsets_ms": offs,
    }


def row_drift(
    residuals_uv: np.ndarray,
    obs_uv: np.ndarray,
    obs_cam: np.ndarray,
    vids: list[str],
    heights: dict[str, int],
    min_observations: int = 30,
    widths: dict[str, int] | None = None,
    floor_px: float = 0.0,
) -> dict:
    """Each view's reprojection residuals (``residuals_uv`` (N, 2) predicted minus observed px,
    ``obs_uv`` (N, 2) the observed pixels, ``obs_cam`` (N,) the view index into ``vids``,
    ``heights`` view -> image height px) regressed on the row: the observed minus predicted
    x and y residuals, each fitted by least squares as ``a + b (y / H - 1/2) + c (x / W - 1/2)``
    (``widths`` view -> image width px; None = square images).

    A rolling shutter read out while the rig turns at ``w`` rad/s over ``T`` s shifts a row
    ``f w T / H`` px more than the row above it, in the direction of the turn (the
    constant-velocity model of Meingast, Geyer & Sastry 2005, "Geometric models of
    rolling-shutter cameras"); a moving rig adds parallax that grows the same way. A
    global-shutter adjustment leaves what the points and poses cannot absorb of it as ``b``.

    A solution whose focal length or roll is slightly off leaves residuals that grow over the
    rows too (a scale: x with x, y with y; a roll: x with y, y with x); what either explains is
    taken out: the drift is ``(b_x + c_y H / W, b_y - c_x H / W)``, zero for any similarity.

    ``floor_px``: a floor under each drift component's standard error, added in quadrature:
    the structure a clean capture's residuals keep that no noise model has (what the model
    leaves unexplained: an unmodelled lens term, a feature bias). Without it the test measures
    how precise the keypoints are, not whether the rig moved: with refined keypoints
    (:mod:`rigdata.sfm.track_refine`) a clean `small` capture reached chi2 76 on 20 dof.

    Per view (with at least ``min_observations``): ``drift_px`` = its norm, the residual's
    change from the top row to the bottom; ``chi2`` = the sum of each component's square over
    its variance (2 degrees of freedom without a drift); ``t`` = sqrt(chi2). For the capture: ``chi2`` summed over the
    views with its ``dof`` (2 a view) and ``p`` (the chance of a chi2 this large without any
    drift), and the worst view (largest drift)."""
    # the chi-square survival function (scipy.stats.chi2.sf: 0.5-1 s more to import)
    from scipy.special import chdtrc

    r = -np.asarray(residuals_uv, float)
    uv = np.asarray(obs_uv, float)
    oc = np.asarray(obs_cam, int)
    ok = np.all(np.isfinite(r), 1) & np.all(np.abs(r) < 1e3, 1)
    views = {}
    for i, v in enumerate(vids):
        m = (oc == i) & ok
        if m.sum() < min_observations or v not in heights:
            continue
        H = heights[v]
        W = widths.get(v, H) if widths else H
        yn, xn = uv[m, 1] / H - 0.5, uv[m, 0] / W - 0.5
        A = np.stack([np.ones_like(yn), yn, xn], 1)
        coef, *_ = np.linalg.lstsq(A, r[m], rcond=None)  # (3, 2): [a; b; c] for x and y
        dof = max(1, m.sum() - 3)
        sig2 = np.sum((r[m] - A @ coef) ** 2, 0) / dof  # (2,) residual variance of x and y
        cov = np.linalg.pinv(A.T @ A)  # (3, 3), times sig2 of each component
        # the drift over the rows, less what a focal or roll error of the solution explains (a
        # scale s gives x ~ s W xn, y ~ s H yn; a roll t gives x ~ -t H yn, y ~ t W xn)
        k = H / W
        d = np.array([coef[1, 0] + k * coef[2, 1], coef[1, 1] - k * coef[2, 0]])
        var = np.array(
            [
                sig2[0] * cov[1, 1] + k * k * sig2[1] * cov[2, 2],
                sig2[1] * cov[1, 1] + k * k * sig2[0] * cov[2, 2],
            ]
        )
        se = np.sqrt(np.maximum(var + floor_px**2, 1e-24))
        c2 = float(np.sum((d / se) ** 2))
        views[v] = {
            "drift_px": float(np.hypot(*d)),
            "drift_xy_px": [float(d[0]), float(d[1])],
            "se_xy_px": [float(se[0]), float(se[1])],
            "chi2": c2,
            "t": float(np.sqrt(c2)),
            "observations": int(m.sum()),
        }
    total = float(sum(d["chi2"] for d in views.values()))
    dof = 2 * len(views)
    worst = max(views, key=lambda v: views[v]["drift_px"], default=None)
    return {
        "views": views,
        "chi2": total,
        "dof": dof,
        "p": float(chdtrc(dof, total)) if dof else 1.0,
        "worst_view": worst,
        "worst_drift_px": views[worst]["drift_px"] if worst else 0.0,
    }


def _half(prob, res, keep: np.ndarray):
    """The problem restricted to the points ``keep`` (bool (M,)), started at ``res``."""
    idx = np.flatnonzero(keep)
    remap = np.full(len(keep), -1)
    remap[idx] = np.arange(len(idx))
    o = keep[prob.obs_point]
    return replace(
        prob,
        obs_cam=prob.obs_cam[o],
        obs_point=remap[prob.obs_point[o]],
        obs_uv=prob.obs_uv[o],
        rig_R=res.rig_R,
        rig_t=res.rig_t,
        intr=res.intr,
        points=res.points[idx],
        obs_time=None if prob.obs_time is None else prob.obs_time[o],
        motion=res.motion,
    )


def split_agreement(prob, res, cfr: list[Pose], vids: list[str], adjust, seed: int = 0) -> dict:
    """Two adjustments, each of a random half of the points (``seed``), started from the
    solution ``res`` of ``prob``; ``adjust(problem)`` runs one (the settings of the final
    adjustment). Per view the two halves' disagreement: ``centre_mm`` (distance between the two
    camera centres) and ``rotation_deg``; ``max`` over the views. Returns an empty ``views`` when
    there are too few points to halve (< 40)."""
    M = len(prob.points)
    if M < 40:
        return {
            "views": {},
            "max": {"centre_mm": 0.0, "rotation_deg": 0.0},
            "note": "too few points",
        }
    rng = np.random.default_rng(seed)
    a = np.zeros(M, bool)
    a[rng.permutation(M)[: M // 2]] = True
    halves = [adjust(_half(prob, res, m)) for m in (a, ~a)]
    views = {}
    for i, v in enumerate(vids):
        g = int(prob.cam_phone[i])
        p = [cfr[i] @ Pose(h.rig_R[g], h.rig_t[g]) for h in halves]
        views[v] = {
            "centre_mm": float(1000 * np.linalg.norm(p[0].center - p[1].center)),
            "rotation_deg": float(rotation_angle_deg(p[0].R @ p[1].R.T)),
        }
    vs = views.values()
    return {
        "views": views,
        "max": {k: max((x[k] for x in vs), default=0.0) for k in ("centre_mm", "rotation_deg")},
        "points_per_half": [int(a.sum()), int((~a).sum())],
    }


def attempt_agreement(
    a: dict[str, tuple[Camera, Pose]], b: dict[str, tuple[Camera, Pose]], ref_view: str
) -> dict:
    """How far two solutions of one capture (``{view: (camera, cam_from_world)}``, e.g. two
    mapping attempts from different initial pairs) are apart, per view registered in both:
    ``centre_mm`` (distance between its centres relative to ``ref_view``, the gauge) and
    ``rotation_deg`` (the angle between its rotations relative to it); ``max`` over the views.
    Empty ``views`` when ``ref_view`` is not in both."""
    views = {}
    if ref_view in a and ref_view in b:
        ra, rb = a[ref_view][1].inverse(), b[ref_view][1].inverse()
        for v in sorted(set(a) & set(b) - {ref_view}):
            pa, pb = a[v][1] @ ra, b[v][1] @ rb  # cam_from_ref
            views[v] = {
                "centre_mm": float(1000 * np.linalg.norm(pa.center - pb.center)),
                "rotation_deg": float(rotation_angle_deg(pa.R @ pb.R.T)),
            }
    vs = views.values()
    return {
        "views": views,
        "max": {k: max((x[k] for x in vs), default=0.0) for k in ("centre_mm", "rotation_deg")},
    }
