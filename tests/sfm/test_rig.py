"""The rig adjustment's choice of tracks (rigdata.sfm.rig.short_tracks), on a stand-in model."""

from __future__ import annotations

from types import SimpleNamespace

from rigdata.sfm.rig import short_tracks


def _model(tracks: dict[int, list[int]], images=(1, 2, 3)):
    """A stand-in for a pycolmap reconstruction: point id -> the image ids that see it."""

    def point(ims):
        els = [SimpleNamespace(image_id=i) for i in ims]
        return SimpleNamespace(track=SimpleNamespace(length=lambda: len(els), elements=els))

    pts = {pid: point(ims) for pid, ims in tracks.items()}
    return SimpleNamespace(
        points3D=pts, reg_image_ids=lambda: list(images), num_points3D=lambda: len(pts)
    )


def test_two_view_tracks_are_left_out():
    rec = _model({1: [1, 2], 2: [1, 2, 3], 3: [1, 2, 3], 4: [2, 3]})
    assert sorted(short_tracks(rec, 3, 2)) == [1, 4]
    assert short_tracks(rec, 2, 2) == []  # 2 keeps every track


def test_short_tracks_kept_where_a_view_would_lose_its_observations():
    # image 3 is seen only by two-view tracks: leaving them out would leave it unheld
    rec = _model({1: [1, 3], 2: [1, 2, 2], 3: [2, 3]})
    assert short_tracks(rec, 3, 1) == []
    # a model of short tracks only keeps them all
    assert short_tracks(_model({1: [1, 2], 2: [2, 3]}), 3, 0) == []
