"""Keypoint refinement by patch alignment (rigdata.sfm.track_refine): observations placed off
their true positions come back to them, across a change of scale (a tele seen from a wide), and
nothing moves where the patches do not correlate."""

import cv2
import numpy as np

from rigdata.sfm.track_refine import TrackRefiner, gray_float


def _texture(h=240, w=320, seed=0):
    """A smooth random texture (blobs a few pixels wide), float32 in [0, 1]."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    return (img - img.min()) / (img.max() - img.min())


def _warp(img, scale, shift):
    """The image seen by a camera ``scale`` times the focal length, shifted: a point at x in
    ``img`` lands at scale * x + shift."""
    M = np.array([[scale, 0, shift[0]], [0, scale, shift[1]]], np.float32)
    h, w = img.shape
    return cv2.warpAffine(img, M, (int(w * scale), int(h * scale)), flags=cv2.INTER_CUBIC)


def _tracks(n, rng, lo=40, hi=(200, 280)):
    return np.column_stack([rng.uniform(lo, hi[1], n), rng.uniform(lo, hi[0], n)])


def test_observations_off_by_a_fraction_of_a_pixel_come_back():
    rng = np.random.default_rng(1)
    a = _texture()
    shift = (3.3, -2.6)
    images = {"p0_wide": a, "p1_wide": _warp(a, 1.0, shift), "p1_tele": _warp(a, 2.0, (1.7, 0.9))}
    true = _tracks(40, rng)
    # each track: the reference in p0_wide (exact), noisy observations in the others
    obs_uv, obs_cam, obs_point = [], [], []
    for j, x in enumerate(true):
        for c, (s, t) in enumerate([(1.0, (0, 0)), (1.0, shift), (2.0, (1.7, 0.9))]):
            u = s * x + np.asarray(t)
            if c:
                u = u + rng.normal(0, 0.4, 2)
            obs_uv.append(u), obs_cam.append(c), obs_point.append(j)
    obs_uv, obs_cam, obs_point = map(np.asarray, (obs_uv, obs_cam, obs_point))
    truth = np.array(
        [
            s * true[j] + np.asarray(t)
            for j in range(len(true))
            for s, t in [(1.0, (0, 0)), (1.0, shift), (2.0, (1.7, 0.9))]
        ]
    )
    views = ["p0_wide", "p1_wide", "p1_tele"]
    ref = TrackRefiner(lambda v: images[v])
    args = (obs_cam, obs_point, obs_uv, views, np.array([500.0, 500.0, 1000.0]))
    wide = np.array([True, True, False])
    uv, isref, stats = ref.refine(*args, wide)
    before = np.linalg.norm(obs_uv - truth, axis=1)
    after = np.linalg.norm(uv - truth, axis=1)
    for c in (1, 2):
        m = obs_cam == c
        # the tele errors are in tele pixels (twice the wide's)
        assert np.median(before[m]) > 0.3
        assert np.median(after[m]) < 0.08, (c, np.median(after[m]))
    assert np.all(after[obs_cam == 0] == 0)  # the reference stays where it was
    assert np.array_equal(isref, obs_cam == 0)
    assert stats["aligned"] == 80 and stats["moved"] >= 76
    # the second pass over the same tracks aligns nothing again (the cache)
    n = len(ref._cache)
    uv2, _, _ = ref.refine(*args, wide)
    assert len(ref._cache) == n and np.array_equal(uv, uv2)
    # one thread or three: the same positions, the same figures (80 alignments: three shares)
    for workers in (1, 3):
        uv3, isref3, stats3 = TrackRefiner(lambda v: images[v], workers=workers).refine(*args, wide)
        assert np.array_equal(uv, uv3) and np.array_equal(isref, isref3) and stats3 == stats


def test_a_track_whose_patches_differ_keeps_its_keypoints():
    a, b = _texture(seed=2), _texture(seed=3)  # unrelated images: a wrong match
    rng = np.random.default_rng(4)
    true = _tracks(20, rng)
    obs_uv = np.concatenate([true, true + 0.3])
    obs_cam = np.r_[np.zeros(20, int), np.ones(20, int)]
    obs_point = np.r_[np.arange(20), np.arange(20)]
    ref = TrackRefiner({"a": a, "b": b}.__getitem__, min_zncc=0.8)
    uv, _, stats = ref.refine(
        obs_cam, obs_point, obs_uv, ["a", "b"], np.array([500.0, 500.0]), np.array([True, True])
    )
    assert stats["moved"] <= 1
    assert np.count_nonzero(np.any(uv != obs_uv, axis=1)) == stats["moved"]


def test_the_reference_is_the_tracks_first_wide_observation():
    a = _texture(seed=5)
    images = {"t": _warp(a, 2.0, (0.0, 0.0)), "w": a}
    x = np.array([[150.0, 120.0]])
    # the tele observation comes first in the arrays but the wide is the reference
    obs_uv = np.array([2.0 * x[0] + [0.35, -0.3], x[0]])
    uv, isref, stats = TrackRefiner(images.__getitem__).refine(
        np.array([0, 1]),
        np.array([0, 0]),
        obs_uv,
        ["t", "w"],
        np.array([1000.0, 500.0]),
        np.array([False, True]),
    )
    assert np.array_equal(uv[1], x[0]) and isref.tolist() == [False, True]
    assert np.linalg.norm(uv[0] - 2.0 * x[0]) < 0.1


def test_gray_float_of_8_and_16_bit_rgb():
    rgb8 = np.full((4, 5, 3), 255, np.uint8)
    rgb16 = np.full((4, 5, 3), 65535, np.uint16)
    for img in (rgb8, rgb16, rgb8[..., 0]):
        g = gray_float(img)
        assert g.shape == (4, 5) and g.dtype == np.float32 and np.allclose(g, 1.0)


def test_no_observations_is_not_an_error():
    uv, isref, stats = TrackRefiner({}.__getitem__).refine(
        np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), [], np.zeros(0), np.zeros(0, bool)
    )
    assert uv.shape == (0, 2) and isref.shape == (0,) and stats["observations"] == 0
