"""Occlusion sets (supplement B.2) on hand-built cases: a fronto-parallel plane in front of another."""

from __future__ import annotations

import numpy as np
import pytest

from rigdata.geometry.occlusion import occlusion_confidence, occlusion_set

W, H = 40, 3
BG, FG = 4.0, 10.0  # disparities (px) of the background and the foreground plane
FG_RIGHT = (15, 25)  # columns the foreground covers in the right view


def _scene():
    """Positive disparities of both views: x_left = x_right + d_r, x_right = x_left - d_l."""
    d_r = np.full((H, W), BG)
    d_r[:, FG_RIGHT[0] : FG_RIGHT[1]] = FG
    d_l = np.full((H, W), BG)
    d_l[:, FG_RIGHT[0] + int(FG) : FG_RIGHT[1] + int(FG)] = (
        FG  # the foreground seen from the left: [25, 35)
    )
    return d_r, d_l


def test_plane_in_front_of_plane_by_hand():
    d_r, d_l = _scene()
    occ_r, _ = occlusion_set(d_r, d_l, "right")
    occ_l, _ = occlusion_set(d_l, d_r, "left")
    # right view: background pixels x whose left position x + 4 lies on the foreground [25, 35),
    # minus the foreground itself: x in [25, 31), i.e. FG - BG = 6 px beside the object
    exp_r = np.zeros(W, bool)
    exp_r[25:31] = True
    # left view: background pixels x whose right position x - 4 lies on the foreground [15, 25),
    # minus the left's foreground [25, 35): x in [19, 25)
    exp_l = np.zeros(W, bool)
    exp_l[19:25] = True
    for row in range(H):
        np.testing.assert_array_equal(occ_r[row], exp_r)
        np.testing.assert_array_equal(occ_l[row], exp_l)


def test_confidence_is_product_and_zero_elsewhere():
    d_r, d_l = _scene()
    c_r = np.full((H, W), 0.8)
    c_l = np.full((H, W), 0.5)
    c_l[:, 30] = 0.25  # the occluder of right pixel 26 (26 + 4 = 30)
    occ = occlusion_confidence(d_r, d_l, c_r, c_l, "right")
    assert occ.dtype == np.float32
    np.testing.assert_allclose(occ[0, 25], 0.8 * 0.5)
    np.testing.assert_allclose(occ[0, 26], 0.8 * 0.25)
    assert np.all(occ[:, :25] == 0) and np.all(occ[:, 31:] == 0)


def test_out_of_view_unknown_and_inconsistent_occluder_are_not_occluded():
    d_r, d_l = _scene()
    # a far-right background pixel leaves the left view (x + 4 >= W): not in the set
    occ_r, xp = occlusion_set(d_r, d_l, "right")
    assert not occ_r[:, 36:].any() and np.all(xp[:, 36:] == -1)
    # unknown disparity (0) is never occluded
    d_r2 = d_r.copy()
    d_r2[:, 27] = 0
    assert not occlusion_set(d_r2, d_l, "right")[0][:, 27].any()
    # an occluder whose own left/right check fails does not count (third condition)
    d_l2 = d_l.copy()
    d_l2[:, 29] = 7.0  # right pixel 25 -> x' = 29; 29 - 7 = 22 has d_r 10 != 7
    assert not occlusion_set(d_r, d_l2, "right")[0][:, 25].any()
    # a "hidden" pixel whose partner is behind it is not occluded (fourth condition)
    d_r3 = np.full((H, W), FG)
    d_l3 = np.full((H, W), BG)
    assert not occlusion_set(d_r3, d_l3, "right")[0].any()


def test_side_is_checked():
    d = np.ones((2, 2))
    with pytest.raises(ValueError):
        occlusion_set(d, d, "up")


def test_occluder_margin_removes_the_false_occlusions_of_a_fattened_foreground():
    """Both views' foreground one pixel too wide toward the occluded side (foreground fattening):
    the paper's test then marks one visible background pixel at the far end of the strip as
    occluded; ``margin = 1`` removes it and keeps only truly occluded pixels."""
    d_r, d_l = _scene()
    true = occlusion_set(d_r, d_l, "right")[0][0]  # [25, 31)
    d_r[:, FG_RIGHT[1]] = FG  # right: the foreground spreads over column 25
    d_l[:, FG_RIGHT[1] + int(FG)] = FG  # left: over column 35
    paper = occlusion_set(d_r, d_l, "right")[0][0]
    assert paper[31] and not true[31]  # a visible pixel marked occluded
    for margin in (1, 2):
        m = occlusion_set(d_r, d_l, "right", margin=margin)[0][0]
        assert not (m & ~true).any()  # every pixel it marks is truly occluded
        assert m.sum() == true.sum() - margin  # at the price of margin px of the strip
    # the clean scene keeps all but `margin` pixels of the strip, at its far end
    d_r, d_l = _scene()
    m = occlusion_set(d_r, d_l, "right", margin=2)[0][0]
    np.testing.assert_array_equal(np.flatnonzero(m), np.arange(25, 29))
    ml = occlusion_set(d_l, d_r, "left", margin=2)[0][0]
    np.testing.assert_array_equal(np.flatnonzero(ml), np.arange(21, 25))


def _tall_scene(rows_fg: tuple[int, int], h: int = 7):
    """Like :func:`_scene` but ``h`` rows high, the foreground on rows ``rows_fg`` only."""
    d_r = np.full((h, W), BG)
    d_l = np.full((h, W), BG)
    r0, r1 = rows_fg
    d_r[r0:r1, FG_RIGHT[0] : FG_RIGHT[1]] = FG
    d_l[r0:r1, FG_RIGHT[0] + int(FG) : FG_RIGHT[1] + int(FG)] = FG
    return d_r, d_l


def test_occluder_rows_remove_the_false_occlusions_of_a_foreground_fattened_upwards():
    """The foreground truly on rows 2..5, estimated one row too high (row 1) in both views: the
    paper's test then marks a strip on row 1, where nothing is occluded; ``rows = 1`` asks the
    occluder to be in front on the rows above and below too, and marks only true occlusions."""
    true = occlusion_set(*_tall_scene((2, 6)), "right")[0]
    d_r, d_l = _tall_scene((1, 6))
    paper = occlusion_set(d_r, d_l, "right")[0]
    assert paper[1, 25:31].all() and not true[1].any()  # a visible strip marked occluded
    m = occlusion_set(d_r, d_l, "right", rows=1)[0]
    assert not (m & ~true).any()
    np.testing.assert_array_equal(np.flatnonzero(m.any(axis=1)), [2, 3, 4])  # rows 1 and 5 lost
    np.testing.assert_array_equal(np.flatnonzero(m[3]), np.arange(25, 31))


def test_near_margin_removes_a_foreground_edge_placed_too_far_in():
    """The right view's foreground edge one pixel too far in (column 24, truly foreground, took
    the background's disparity): the paper's test marks that visible pixel occluded (its left
    position lands on the foreground); ``near = 1`` asks the pixel to lie a pixel inside its strip."""
    d_r, d_l = _scene()
    true = occlusion_set(d_r, d_l, "right")[0][0]  # [25, 31)
    d_r[:, FG_RIGHT[1] - 1] = BG
    paper = occlusion_set(d_r, d_l, "right")[0][0]
    assert paper[24] and not true[24]  # [24, 30): 30's occluder no longer maps back consistently
    m = occlusion_set(d_r, d_l, "right", near=1)[0][0]
    assert not (m & ~true).any()
    np.testing.assert_array_equal(np.flatnonzero(m), np.arange(25, 30))
    # on the clean scene it costs `near` pixels at the strip's occluding end, in both views
    d_r, d_l = _scene()
    np.testing.assert_array_equal(
        np.flatnonzero(occlusion_set(d_r, d_l, "right", near=2)[0][0]), np.arange(27, 31)
    )
    np.testing.assert_array_equal(
        np.flatnonzero(occlusion_set(d_l, d_r, "left", near=2)[0][0]), np.arange(19, 23)
    )
    with pytest.raises(ValueError):
        occlusion_set(d_r, d_l, "right", near=-1)
