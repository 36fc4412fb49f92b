"""Sub-pixel refinement of the SfM tracks' keypoints by patch alignment.

SIFT places each keypoint in each image on its own: the observations of one track are each off
by a fraction of a pixel, and not independently (the blob's centre moves with the image's
resolution, blur and view). Issue 29 measured what that does on `small` captures: the tracks'
worst truth inconsistency (each observation lifted with the true depth and pose, projected into
the track's other views) had a median of 0.57-0.82 px; dropping the tracks above 1 px (an
oracle, with the truth) brought phones that were 3-6 mm off to under 1 mm, as many random
tracks dropped did not.

This module does what the multi-view keypoint refinements of the literature do (Dusmanu,
Schönberger & Pollefeys, "Multi-View Optimization of Local Feature Geometry", ECCV 2020;
Lindenberger et al., "Pixel-Perfect Structure-from-Motion with Featuremetric Refinement", ICCV
2021), with image intensities in place of learned features: every observation of a track is
aligned to one reference observation of it, the track's first wide view, by an affine
enhanced-correlation alignment (OpenCV's ``findTransformECC``, Evangelidis & Psarakis 2008) of
a square patch, started at the scale the two focal lengths give. The reference stays where
SIFT put it (its own error moves the 3D point, not the poses). An observation moves only when
the alignment converged, the patches' correlation is at least ``min_zncc`` and the shift is at
most ``max_shift_px``; otherwise it keeps its SIFT position (the adjustment's point filter
judges it as before). Hand-written because no library refines COLMAP tracks without learned
features (pixsfm needs a CNN and its weights, which rigdata may not download).

Pure numpy/OpenCV; coordinates in rigdata's pixel convention (pixel centres at integers), the
one ``cv2.getRectSubPix`` uses."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["TrackRefiner", "gray_float"]


def gray_float(img: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1] from an RGB (H, W, 3) or gray (H, W) image of 8 or 16 bits."""
    a = np.asarray(img)
    scale = 65535.0 if a.dtype == np.uint16 else 255.0 if a.dtype == np.uint8 else 1.0
    a = a.astype(np.float32) / scale
    if a.ndim == 3:
        a = cv2.cvtColor(a[..., :3], cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(a)


@dataclass
class TrackRefiner:
    """Refines the observations of SfM tracks (:meth:`refine`); caches every alignment, so that
    the adjustment's repeated passes over the same tracks cost one alignment each.

    ``image_of(view_id)`` gives a view's (H, W) float32 gray image (:func:`gray_float`);
    ``radius`` the reference patch's half size (px, the patch is 2 r + 1 square);
    ``min_zncc`` the least correlation of the aligned patches for a move; ``max_shift_px`` the
    farthest move; ``workers`` the threads that read the images and align (they share the
    cache: a key two threads both fill gets the same value twice)."""

    image_of: Callable[[str], np.ndarray]
    radius: int = 7
    min_zncc: float = 0.8
    max_shift_px: float = 1.5
    max_iterations: int = 30
    workers: int = 2
    _images: dict = field(default_factory=dict, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)

    @staticmethod
    def _key(view: str, scale: float) -> tuple[str, float]:
        """The cache key of :meth:`_image`: scales to 0.1, 0 for the unfiltered image."""
        return (view, 0.0 if scale <= 1.2 else round(scale, 1))

    def _image(self, view: str, scale: float) -> np.ndarray:
        """The view's image, low-pass filtered for sampling at 1 / ``scale`` of its pixels
        (a tele patch aligned to a wide reference); unfiltered below scale 1.2."""
        key = self._key(view, scale)
        if key not in self._images:
            img = self._images.get((view, 0.0))
            if img is None:
                img = self._images[(view, 0.0)] = self.image_of(view)
            if key[1]:
                # a Gaussian of sigma 0.5 sqrt(s^2 - 1) px: the tele's blur brought to the wide's
                img = cv2.GaussianBlur(img, (0, 0), 0.5 * np.sqrt(key[1] ** 2 - 1))
            self._images[key] = img
        return self._images[key]

    def _load(self, wanted: set[tuple[str, float]], pool: ThreadPoolExecutor) -> None:
        """Every (view, scale) image of ``wanted`` into the cache (:meth:`_image`), read and
        filtered in ``pool``'s threads, so that the alignments' threads only read the cache."""
        views = sorted({v for v, _ in wanted if (v, 0.0) not in self._images})
        for v, img in zip(views, pool.map(self.image_of, views)):
            self._images[(v, 0.0)] = img
        # one task per filtered image (scales that round alike share it)
        todo = sorted({self._key(*vs) for vs in wanted} - set(self._images))
        list(pool.map(lambda vs: self._image(*vs), todo))

    def _align(self, ref_view, ref_uv, view, uv, scale) -> tuple[np.ndarray, float] | None:
        """Shift (2,) px that aligns ``view``'s patch at ``uv`` to the reference patch, and the
        patches' correlation; None when the alignment failed."""
        key = (
            ref_view,
            round(float(ref_uv[0]), 3),
            round(float(ref_uv[1]), 3),
            view,
            round(float(uv[0]), 3),
            round(float(uv[1]), 3),
        )
        if key in self._cache:
            return self._cache[key]
        r = self.radius
        tmpl = cv2.getRectSubPix(
            self._image(ref_view, 1.0), (2 * r + 1, 2 * r + 1), (float(ref_uv[0]), float(ref_uv[1]))
        )
        big = int(np.ceil(r * scale + self.max_shift_px)) + 3
        patch = cv2.getRectSubPix(
            self._image(view, scale), (2 * big + 1, 2 * big + 1), (float(uv[0]), float(uv[1]))
        )
        # template pixel (x, y) -> patch pixel; starts as the focal ratio about the centres
        warp = np.array([[scale, 0, big - scale * r], [0, scale, big - scale * r]], np.float32)
        out = None
        if float(cv2.meanStdDev(tmpl)[1][0, 0]) > 1e-4:
            try:
                rho, warp = cv2.findTransformECC(
                    tmpl,
                    patch,
                    warp,
                    cv2.MOTION_AFFINE,
                    (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.max_iterations, 1e-3),
                    None,
                    1,
                )
                shift = warp @ np.array([r, r, 1.0]) - big
                out = (shift.astype(float), float(rho))
            except cv2.error:  # did not converge, or a flat patch
                out = None
        self._cache[key] = out
        return out

    def refine(
        self,
        obs_cam: np.ndarray,
        obs_point: np.ndarray,
        obs_uv: np.ndarray,
        views: list[str],
        focal: np.ndarray,
        is_wide: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, dict]:
        """Refined positions of N observations.

        obs_cam (N,) camera index of each observation into ``views`` (C view ids); obs_point
        (N,) track index; obs_uv (N, 2) px; focal (C,) px, each camera's current focal length;
        is_wide (C,) bool, the cameras that may hold a track's reference (its first wide
        observation; the first observation where it has none).

        Returns (uv (N, 2) px; reference (N,) bool, the tracks' reference observations, whose
        residuals the alignment made small; stats: observations aligned, moved, median and p90
        shift px)."""
        obs_cam, obs_point = np.asarray(obs_cam, int), np.asarray(obs_point, int)
        uv = np.asarray(obs_uv, float).copy()
        n = len(uv)
        if n == 0:
            return uv, np.zeros(0, bool), {"observations": 0, "aligned": 0, "moved": 0}
        # order: by track, a track's wide observations first (stable within)
        order = np.lexsort((np.arange(n), ~np.asarray(is_wide, bool)[obs_cam], obs_point))
        starts = np.flatnonzero(np.r_[True, np.diff(obs_point[order]) != 0])
        ends = np.r_[starts[1:], n]
        jobs = []  # (observation, reference view, its uv, view, uv, scale)
        reference = np.zeros(n, bool)
        for s, e in zip(starts, ends):
            idx = order[s:e]
            ref = idx[0]
            reference[ref] = True
            rc = obs_cam[ref]
            for j in idx[1:]:
                c = obs_cam[j]
                jobs.append((j, views[rc], obs_uv[ref], views[c], obs_uv[j], focal[c] / focal[rc]))

        def align(chunk):
            return [self._align(*job[1:]) for job in chunk]

        # the images and the alignments in `workers` threads (the alignments in contiguous
        # shares): PNG decoding, the filters and findTransformECC release the GIL (a `paper`
        # capture's 3 passes: 1.50 -> 0.93 s on 2 cores); the results are one thread's, in order
        k = max(1, self.workers)
        with ThreadPoolExecutor(k) as pool:
            self._load({(rv, 1.0) for _, rv, *_ in jobs} | {(v, sc) for *_, v, _, sc in jobs}, pool)
            if k == 1 or len(jobs) < 64:
                got = align(jobs)
            else:
                shares = [jobs[i * len(jobs) // k : (i + 1) * len(jobs) // k] for i in range(k)]
                got = [g for share in pool.map(align, shares) for g in share]
        shifts = []
        for job, g in zip(jobs, got):
            if g is None:
                continue
            j, (d, rho) = job[0], g
            if rho >= self.min_zncc and np.hypot(*d) <= self.max_shift_px:
                uv[j] = obs_uv[j] + d
                shifts.append(float(np.hypot(*d)))
        sh = np.asarray(shifts)
        return (
            uv,
            reference,
            {
                "observations": int(n),
                "aligned": len(jobs),
                "moved": int(len(sh)),
                "median_shift_px": round(float(np.median(sh)), 3) if len(sh) else 0.0,
                "p90_shift_px": round(float(np.percentile(sh, 90)), 3) if len(sh) else 0.0,
            },
        )
