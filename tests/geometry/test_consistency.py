from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.geometry.consistency import (
    confident_speckles,
    free_space_violation,
    kth_pair_product,
    pair_consistency,
    top2_product,
)
from rigdata.io.images import read_exr
from rigdata.io.jsonio import read_json


def _views(cap):
    doc = read_json(cap / "truth/calibration.json")
    return {
        v: (
            PinholeCamera.from_json(d["intrinsics"]),
            Pose.from_json(d["cam_from_world"]),
            read_exr(cap / f"truth/depth/{v}.exr"),
        )
        for v, d in doc["views"].items()
    }


def test_truth_depth_is_consistent_and_wrong_depth_is_not(tiny_capture):
    V = _views(tiny_capture)
    ki, pi, di = V["p2_wide"]
    kj, pj, dj = V["p0_wide"]
    c = pair_consistency(di, ki, pi, dj, kj, pj, 1.0)
    assert c.dtype == np.float32 and c.min() >= 0 and c.max() <= 1
    assert np.median(c[c > 0]) > 0.9  # visible pixels agree to well under a pixel
    wrong = pair_consistency(di * 1.3, ki, pi, dj, kj, pj, 1.0)
    near = di < 5  # far points barely move with depth at a 13 cm baseline
    assert near.mean() > 0.1
    assert wrong[near].mean() < 0.5 * c[near].mean()
    unknown = pair_consistency(np.zeros_like(di), ki, pi, dj, kj, pj, 1.0)
    assert unknown.max() == 0


def test_top2_product():
    a = np.array([[0.9, 0.1]], np.float32)
    b = np.array([[0.5, 0.8]], np.float32)
    c = np.array([[0.7, 0.2]], np.float32)
    assert np.allclose(top2_product([a, b, c]), [[0.9 * 0.7, 0.8 * 0.2]])
    assert np.allclose(top2_product([a]), 0)


def test_kth_pair_product_holds_the_rule_to_k_partners():
    """k partners required: the (k-1)-th and k-th largest multiplied; k = 2 is the paper's
    product, k beyond the maps uses them all, one map gives 0."""
    a = np.array([[0.9, 0.1, 1.0]], np.float32)
    b = np.array([[0.5, 0.8, 1.0]], np.float32)
    c = np.array([[0.7, 0.2, 0.0]], np.float32)
    d = np.array([[0.6, 0.9, 1.0]], np.float32)
    assert np.allclose(kth_pair_product([a, b, c, d], 2), top2_product([a, b, c, d]))
    assert np.allclose(kth_pair_product([a, b, c, d], 3), [[0.7 * 0.6, 0.8 * 0.2, 1.0]])
    assert np.allclose(kth_pair_product([a, b, c, d], 4), [[0.6 * 0.5, 0.2 * 0.1, 0.0]])
    assert np.allclose(kth_pair_product([a, b, c], 9), kth_pair_product([a, b, c], 3))
    assert np.allclose(kth_pair_product([a], 3), 0)
    assert kth_pair_product([a, b, c, d], 3).dtype == np.float32


def test_fused_kernel_equals_the_numpy_reference(tiny_capture):
    from rigdata.geometry.consistency import pair_consistency_numpy

    V = _views(tiny_capture)
    ki, pi, di = V["p2_wide"]
    kj, pj, dj = V["p0_tele"]
    rng = np.random.default_rng(0)
    noisy = (di * rng.uniform(0.97, 1.03, di.shape)).astype(np.float32)
    noisy[::7, ::5] = 0  # unknown pixels
    for sigma in (1.0, 2.5):
        want = pair_consistency_numpy(noisy, ki, pi, dj, kj, pj, sigma)
        got = pair_consistency(noisy, ki, pi, dj, kj, pj, sigma)
        assert got.dtype == np.float32 and 0.05 < (got > 0).mean()
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_free_space_violation_where_a_confident_partner_saw_through(tiny_capture):
    V = _views(tiny_capture)
    ki, pi, di = V["p2_wide"]
    kj, pj, dj = V["p0_wide"]
    sure = np.ones_like(dj)  # j confident everywhere; margins in inverse depth (1/m)
    # the truth: each point is seen, or occluded (a nearer surface in j): no violation
    ok = free_space_violation(di, ki, pi, dj, sure, kj, pj, 0.02, 0.5)
    assert ok.dtype == np.bool_ and not ok.any()
    # i's points pulled nearer, into the space j saw through: violated where j sees them
    nearer = free_space_violation(0.7 * di, ki, pi, dj, sure, kj, pj, 0.02, 0.5)
    seen = (pair_consistency(di, ki, pi, dj, kj, pj, 1.0) > 0.5) & (di < 10)  # 0.7x: > 0.02 /m
    assert nearer[seen].mean() > 0.9
    # pushed farther: behind j's surfaces mostly (occluded there, no evidence), in front of a
    # farther background where j sees past the object that should hide it
    farther = free_space_violation(1.4 * di, ki, pi, dj, sure, kj, pj, 0.02, 0.5)
    assert farther.mean() < 0.25 * nearer.mean()
    # only a confident partner is evidence; within the margin nothing is
    unsure = free_space_violation(0.7 * di, ki, pi, dj, 0 * sure, kj, pj, 0.02, 0.5)
    assert not unsure.any()
    within = free_space_violation(0.99 * di, ki, pi, dj, sure, kj, pj, 0.02, 0.5)
    assert within[di > 1].mean() < 0.005  # 1 % nearer is < 0.01 /m there (a few grazing pixels)


def test_confident_speckles_are_the_small_segments_of_one_surface():
    depth = np.full((100, 100), 2.0, np.float32)
    sure = np.zeros((100, 100), bool)
    sure[10:60, 10:60] = True  # a large confident surface (2500 px)
    sure[80:84, 80:84] = True  # an island of 16 px
    depth[30:35, 30:35] = 5.0  # 25 px of another depth inside the large one: its own segment
    depth[50:60, 10:60] = 2.0 / (1 + 0.02 * 2.0 * np.arange(10))[:, None]  # a slant: 1 plane a row
    spacing = 0.02  # 1/m a plane
    none = confident_speckles(depth, sure, spacing, 1e-3)  # segments under 10 px: none
    assert not none.any()
    got = confident_speckles(depth, sure, spacing, 3e-3)  # under 30 px
    assert got[80:84, 80:84].all() and got[30:35, 30:35].all()
    assert got.sum() == 16 + 25  # the slant (steps of one plane) stays joined to the surface
    # a jump of more than max_jump_planes cuts: the slant's rows become 50-px segments
    cut = confident_speckles(depth, sure, spacing, 6e-3, max_jump_planes=0.5)
    assert cut[51:60, 10:60].all() and not cut[10:30, 10:60].any()  # row 50: the surface's depth
    assert not confident_speckles(depth, np.zeros_like(sure), spacing, 0.1).any()
    unknown = depth.copy()
    unknown[80:84, 80:84] = 0  # no depth: not confident, never a speckle
    assert not confident_speckles(unknown, sure, spacing, 3e-3)[80:84, 80:84].any()
