"""Label sources for training (issue 28): rigdata's ground truth, or the pseudo-labels a team
without rigdata would make from the same rectified pairs.

- ``rigdata``: the sample's ``disp_right`` and ``conf_right`` (C_gt), as packed.
- ``truth``: the simulator's exact disparity (``truth_disp_right``, packed with
  ``pack.truth_labels = true``), confidence 1 wherever it is known: the upper bound.
- ``sgbm``: OpenCV's semi-global matching (Hirschmueller, "Stereo processing by semiglobal
  matching and mutual information", TPAMI 2008) on the sample's rectified ``left`` / ``right``
  images, the right view's disparity, with a left-right consistency check as its confidence
  (1 where the left view's disparity at the matched pixel agrees within ``lr_tolerance_px``,
  else 0; Hirschmueller's own occlusion and mismatch test). The search range is the sample's
  ``meta.json`` ``disparity_px`` range, padded.

Conventions as the shards': ``x_left = x_right + disp_right``; disparity 0 = unknown.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

__all__ = ["LabelSource", "relabel", "sgbm_right"]


class LabelSource(StrEnum):
    RIGDATA = "rigdata"
    SGBM = "sgbm"
    TRUTH = "truth"


def _sgbm(ref: np.ndarray, other: np.ndarray, num: int, block: int) -> np.ndarray:
    """SGBM disparity of ``ref`` (OpenCV's convention: ``x_other = x_ref - d``), float32 px,
    0 where SGBM has no estimate."""
    import cv2

    m = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num,
        blockSize=block,
        P1=8 * 3 * block**2,
        P2=32 * 3 * block**2,
        disp12MaxDiff=-1,  # the left-right check is ours, below
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )
    d = m.compute(np.ascontiguousarray(ref), np.ascontiguousarray(other)).astype(np.float32) / 16
    d[d <= 0] = 0
    return d


def sgbm_right(
    left: np.ndarray,
    right: np.ndarray,
    max_disparity_px: float,
    block: int = 5,
    lr_tolerance_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The right view's SGBM disparity (H, W) float32 px (``x_left = x_right + d``, 0 =
    unknown) and its confidence (H, W) float32 in {0, 1} from the left-right check, for the
    rectified uint8 RGB pair ``left`` / ``right`` (H, W, 3), disparities up to
    ``max_disparity_px``."""
    num = int(np.ceil((max(max_disparity_px, 1.0) * 1.1 + 4) / 16) * 16)
    # SGBM needs width > numDisparities + block / 2: the search never exceeds the image
    num = max(16, min(num, (left.shape[1] - block // 2 - 1) // 16 * 16))
    # the right view as SGBM's reference: mirrored, the right image is the "left" one
    d_r = _sgbm(right[:, ::-1], left[:, ::-1], num, block)[:, ::-1]
    d_l = _sgbm(left, right, num, block)  # x_right = x_left - d_l
    H, W = d_r.shape
    xs = np.arange(W, dtype=np.float32)[None].repeat(H, 0)
    xl = np.rint(xs + d_r).astype(int)
    inside = (d_r > 0) & (xl < W)
    back = np.zeros_like(d_r)
    rows = np.nonzero(inside)
    back[rows] = d_l[rows[0], xl[rows]]
    conf = (inside & (back > 0) & (np.abs(back - d_r) <= lr_tolerance_px)).astype(np.float32)
    return np.where(conf > 0, d_r, 0).astype(np.float32), conf


def relabel(sample: dict, source: LabelSource | str) -> dict:
    """``sample`` (a decoded shard sample) with its right-view labels from ``source``: the
    packed ones for ``rigdata``; for ``sgbm``, ``disp_right`` / ``conf_right`` replaced by
    :func:`sgbm_right` on its rectified pair (``occ_right`` kept: it weights nothing in the
    loss). Returns a new dict; the input is not changed."""
    source = LabelSource(source)
    if source == LabelSource.RIGDATA:
        return sample
    if source == LabelSource.TRUTH:
        if "truth_disp_right" not in sample:
            from rigdata.errors import InputError

            raise InputError(
                f"sample {sample.get('key')!r} has no exact truth: pack the captures with "
                "--set pack.truth_labels=true (simulated captures only)"
            )
        d = sample["truth_disp_right"].astype(np.float32)
        return sample | {"disp_right": d, "conf_right": (d > 0).astype(np.float32)}
    W = float(sample["left"].shape[1])
    lo_hi = (sample.get("meta") or {}).get("disparity_px") or [0.0, 0.0]
    try:  # the shard's own range, bounded by the image: a crafted meta.json sizes nothing
        dmax = float(lo_hi[1])
    except (TypeError, ValueError, IndexError):
        dmax = 0.0
    dmax = min(dmax, W) if np.isfinite(dmax) and dmax > 0 else W / 4
    d, c = sgbm_right(sample["left"], sample["right"], dmax)
    return sample | {"disp_right": d, "conf_right": c}
