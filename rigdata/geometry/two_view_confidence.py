"""A calibrated confidence for a view with a single partner view (issue 27, item 4).

With one partner, the paper's rule (the product of two consistencies) has nothing to multiply:
rigdata used the square of the one consistency, cut to 0 in the band around depth edges. On a
real pair (Middlebury Aloe) that C is far from what it claims: 47 % of the pixels had C < 0.1
and 59 % of those were within 1 px. This module replaces it, for one-partner views, by the
probability that the pixel's disparity is within 1 px, predicted from confidence measures of
two-view stereo, each a standard one (Hu & Mordohai, "A quantitative evaluation of confidence
measures for stereo vision", PAMI 2012):

* the **left-right check**: the reprojection error ``e`` (px) of the pixel's depth into the
  partner and back, recovered from the consistency ``c = exp(-e^2 / 2 sigma^2)``
  (:func:`rigdata.geometry.consistency.pair_consistency`), capped at 3 px;
* the **peak ratio** of the cost curve (``1 - m1 / m2`` of its two smallest local minima:
  the MVS's distinctiveness map);
* the **local texture**: the grey level's standard deviation over the ZNCC window;
* the **matching cost** at the winner (the matching score measure) and the deviation of the
  pixel's inverse depth from its 5 x 5 median (the disparity's local consistency, one of the
  strongest inputs of learned confidence: Haeusler et al. 2013, Spyropoulos et al. 2014);
* the **distance to a depth edge** (the foreground-fattening band, Scharstein & Szeliski
  2002), on the near and on the far side of the jump.

These are combined by logistic regression, which is how learned confidence measures combine
several measures into a probability (Haeusler, Nair & Kondermann, "Ensemble learning for
confidence measures in stereo vision", CVPR 2013, with random forests; logistic regression is
Platt's calibration, 1999, over several inputs). The weights are fitted on simulated two-view
pairs with exact truth (``rigdata bench two-view``) and shipped (:func:`builtin_model`); they are
never fitted on the real pair they are scored on.

Pure numpy/OpenCV: no I/O.
"""

from __future__ import annotations

import numpy as np

from rigdata.geometry.depth_edges import depth_edge_band

__all__ = [
    "builtin_model",
    "FEATURES",
    "features",
    "fit",
    "local_std",
    "median_deviation",
    "predict",
]

#: the model's inputs, in the order of its weights (each standardised by the model's mean/std)
FEATURES = (
    "lr_error",  # left-right reprojection error, pixels, capped at 3
    "lr_error_sq",
    "distinct",  # peak ratio 1 - m1 / m2, 0..1
    "distinct_sq",
    "texture",  # log(1 + local grey std)
    "near_band",  # 1 on the near (foreground) side of a depth jump within the band
    "far_band",  # 1 on the far side within the band
    "edge_dist",  # distance to the nearest jump / band width, capped at 1
    "lr_x_distinct",
    "cost",  # the best filtered matching cost / 128 (ZNCC: 1 - zncc), the matching score measure
    "median_dev",  # |inverse depth - its 5x5 median| in plane spacings, capped at 4
)


def builtin_model() -> dict:
    """The fitted model rigdata ships (``confidence.two_view_model = "builtin"``,
    ``rigdata/data/two_view_model.json``): what ``rigdata bench two-view`` wrote on the tuning
    captures (``paper`` seeds 9300 and 9301, noise and natural textures; README, "A calibrated
    two-view confidence")."""
    import json
    from importlib.resources import files

    return json.loads(files("rigdata").joinpath("data/two_view_model.json").read_text())


def local_std(gray: np.ndarray, window: int) -> np.ndarray:
    """(H, W) float32: the standard deviation of ``gray`` (H, W) over a ``window`` x ``window``
    box (grey levels); 0 where the image is 0 (outside)."""
    import cv2

    g = gray.astype(np.float32)
    k = (int(window), int(window))
    m = cv2.boxFilter(g, -1, k, normalize=True, borderType=cv2.BORDER_REFLECT)
    m2 = cv2.boxFilter(g * g, -1, k, normalize=True, borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(m2 - m * m, 0)).astype(np.float32)


def edge_distance(
    depth: np.ndarray, spacing: float, band_px: int, jump_planes: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the view's inverse depth jumps by more than ``jump_planes`` plane spacings
    (``spacing``, 1/m) between neighbours: for each known pixel, its distance (px, Euclidean)
    to the nearest jump, and whether it is on the near or the far side of one within
    ``band_px`` (:func:`~rigdata.geometry.depth_edges.depth_edge_band`, the confidence
    stage's edge band). Returns (distance (H, W) float32, near (H, W) bool, far (H, W) bool)."""
    import cv2

    jump = depth_edge_band(depth, spacing, 1, jump_planes)
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32)
    r = max(1, int(band_px))
    band = depth_edge_band(depth, spacing, r, jump_planes)
    near = depth_edge_band(depth, spacing, r, jump_planes, far_px=0)
    return dist, near, band & ~near


def median_deviation(depth: np.ndarray, spacing: float) -> np.ndarray:
    """(H, W) float32: ``|1/z - median_5x5(1/z)|`` in plane spacings (``spacing``, 1/m), over
    the known pixels (unknown neighbours count as the pixel itself); 0 where unknown."""
    import cv2

    known = depth > 0
    inv = np.where(known, 1 / np.where(known, depth, 1), 0).astype(np.float32) / spacing
    # an unknown neighbour takes the mean of the known ones around it, so it does not pull
    # the median to 0
    k = np.ones((5, 5), np.float32)
    s = cv2.filter2D(inv, -1, k, borderType=cv2.BORDER_REFLECT)
    n = cv2.filter2D(known.astype(np.float32), -1, k, borderType=cv2.BORDER_REFLECT)
    filled = np.where(known, inv, s / np.maximum(n, 1)).astype(np.float32)
    med = cv2.medianBlur(filled, 5)
    return np.where(known, np.abs(inv - med), 0).astype(np.float32)


def features(
    consistency: np.ndarray,
    sigma_px: float,
    distinct: np.ndarray,
    texture_std: np.ndarray,
    depth: np.ndarray,
    spacing: float,
    band_px: int,
    jump_planes: float,
    cost: np.ndarray,
) -> np.ndarray:
    """(H, W, len(FEATURES)) float32: the model's inputs at every pixel.

    ``consistency`` (H, W) 0..1: the one partner's consistency (not squared); ``sigma_px``
    its Gaussian's sigma; ``distinct`` (H, W) 0..1; ``texture_std`` (H, W) grey levels
    (:func:`local_std`); ``depth`` (H, W) m, 0 = unknown; ``spacing`` the plane spacing in
    inverse depth (1/m); ``band_px`` and ``jump_planes`` as ``confidence.edge_band_px`` and
    ``edge_jump_planes``; ``cost`` (H, W) the MVS's best filtered cost (``cost_<view>.exr``,
    0..256)."""
    c = np.clip(consistency.astype(np.float64), 1e-12, 1.0)
    # the error in pixels, whatever sigma the consistency was computed with (the built-in
    # model was fitted at confidence.sigma_px = 1, where sigma units and pixels agree)
    e = np.minimum(float(sigma_px) * np.sqrt(np.maximum(-2.0 * np.log(c), 0.0)), 3.0)
    d = np.clip(distinct.astype(np.float64), 0, 1)
    t = np.log1p(np.maximum(texture_std.astype(np.float64), 0))
    dist, near, far = edge_distance(depth, spacing, band_px, jump_planes)
    ed = np.minimum(dist / max(1, band_px), 1.0)
    c_best = np.clip(cost.astype(np.float64), 0, 256) / 128.0
    md = np.minimum(median_deviation(depth, spacing), 4.0)
    cols = (e, e * e, d, d * d, t, near, far, ed, e * d, c_best, md)
    return np.stack([np.asarray(x, np.float32) for x in cols], axis=-1)


def _bin_index(x: np.ndarray, edges) -> np.ndarray:
    """The bin of each value of ``x`` among ``edges`` (sorted): 0 .. len(edges)."""
    return np.searchsorted(np.asarray(edges, np.float64), x, side="right")


def logit(model: dict, feats: np.ndarray) -> np.ndarray:
    """(...) float64: the model's log-odds at ``feats`` (..., F): the linear term plus each
    feature's per-bin term, in chunks of rows so that no design matrix is formed."""
    if tuple(model["features"]) != FEATURES:
        raise ValueError(
            f"the two-view model's features {model['features']} are not this rigdata's {FEATURES}"
        )
    coef = np.asarray(model["coef"], np.float64)
    shape = feats.shape[:-1]
    f = feats.reshape(-1, feats.shape[-1])
    z = np.empty(f.shape[0], np.float64)
    step = 1 << 18
    for a in range(0, f.shape[0], step):
        x = f[a : a + step].astype(np.float64)
        zz = x @ coef + float(model["bias"])
        for j, (edges, table) in enumerate(zip(model["bins"], model["tables"])):
            if table:
                zz += np.asarray(table, np.float64)[_bin_index(x[:, j], edges)]
        z[a : a + step] = zz
    return z.reshape(shape)


def predict(model: dict, feats: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(H, W) float32 in 0..1: the model's probability that each pixel is within its tolerance
    (``model["tol_px"]``); 0 where ``known`` (H, W) bool is false. ``feats`` (H, W, F) from
    :func:`features`."""
    z = logit(model, feats)
    p = 1 / (1 + np.exp(-np.clip(z, -40, 40)))
    return np.where(known, p, 0).astype(np.float32)


def fit(X: np.ndarray, y: np.ndarray, l2: float = 1e-3, bins: int = 10) -> dict:
    """Logistic regression of ``y`` (N,) bool on ``X`` (N, F) float (the columns of
    :data:`FEATURES`): each feature enters linearly and through ``bins`` quantile bins (a
    piecewise-constant additive term, as a generalised additive model: Hastie & Tibshirani
    1986), so that a measure that is informative over part of its range only (the texture,
    the cost) is not forced into one slope. Fitted by L-BFGS on the mean log-loss plus ``l2``
    times the squared weights of the standardised columns; the standardisation is folded
    back, so the model holds coefficients on the raw features, the bin edges and each bin's
    term. Returns the model dict (features, coef, bins, tables, bias, fit figures)."""
    from scipy.optimize import minimize

    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    n, nf = X.shape
    edges = []
    for j in range(nf):
        q = np.unique(np.quantile(X[:, j], np.linspace(0, 1, bins + 1)[1:-1]))
        edges.append(q.tolist() if q.size >= 1 and np.ptp(X[:, j]) > 0 else [])
    cols = [X]
    for j, e in enumerate(edges):
        if e:
            idx = _bin_index(X[:, j], e)
            cols.append((idx[:, None] == np.arange(len(e) + 1)[None]).astype(np.float64))
    D = np.concatenate(cols, axis=1).astype(np.float32)
    mu = D.mean(0)
    sd = D.std(0)
    sd[sd < 1e-9] = 1.0
    Z = ((D - mu) / sd).astype(np.float32)
    del D
    f = Z.shape[1]

    def loss(theta):
        w, b = theta[:f], theta[f]
        z = Z @ w + b
        val = np.mean(np.logaddexp(0, z) - y * z) + l2 * w @ w
        g = (1 / (1 + np.exp(-z)) - y) / n
        return val, np.concatenate([Z.T @ g + 2 * l2 * w, [g.sum()]])

    res = minimize(loss, np.zeros(f + 1), jac=True, method="L-BFGS-B", options={"maxiter": 1000})
    w = res.x[:f] / sd  # on the raw columns
    bias = float(res.x[f] - (mu * w).sum())
    tables, k = [], nf
    for e in edges:
        m = len(e) + 1 if e else 0
        tables.append(w[k : k + m].tolist())
        k += m
    return {
        "features": list(FEATURES),
        "coef": w[:nf].tolist(),
        "bins": edges,
        "tables": tables,
        "bias": bias,
        "log_loss": float(res.fun),
        "samples": int(n),
        "positive_share": float(y.mean()),
    }
