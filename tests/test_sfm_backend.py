"""The COLMAP glue (:mod:`rigdata.sfm`) on synthetic reconstructions: milliseconds, no SIFT.

A reconstruction is built from a simulated capture's exact calibration: random points in
front of the rig, observed exactly (COLMAP's convention: pixel corner at 0, so observation =
rigdata pixel + 0.5). Wrong +-0.5 handling, a wrong scale or a wrong rig composition shows as
a residual of a pixel or a pose off by millimetres. The database side (initial pairs, a view
added from the database) uses pycolmap's own synthetic dataset.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from rigdata.geometry.camera import rotation_angle_deg  # noqa: E402
from rigdata.geometry.rig_ba import project  # noqa: E402
from rigdata.io.calibration import load_calibration  # noqa: E402
from rigdata.io.capture import load_capture  # noqa: E402
from rigdata.io.layout import TruthLayout  # noqa: E402
from rigdata.sfm import convert, database, mapping, rig  # noqa: E402


@pytest.fixture(scope="module")
def truth(tiny_capture):
    cap = load_capture(tiny_capture)
    return cap, load_calibration(TruthLayout.of_capture(tiny_capture).calibration, cap)


def synthetic_rec(cap, views, n_points: int = 400, seed: int = 0, skip: str | None = None):
    """A pycolmap reconstruction of ``views`` (rigdata calibration) with ``n_points`` points seen
    exactly by every camera they project into. Image ids 1..10 in capture order, names
    ``colmap_name(view)``; view ``skip`` is left out entirely (as if the mapper never saw it)."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    names, iids = {}, {}
    for iid, v in enumerate(cap.views, start=1):
        cam, p = views[v.id]
        name = convert.colmap_name(v)
        names[name] = v.id
        if v.id == skip:
            continue
        c = pycolmap.Camera.create_from_model_name(
            iid, "SIMPLE_PINHOLE", cam.fx, cam.width, cam.height
        )
        c.params = [cam.fx, cam.cx + 0.5, cam.cy + 0.5]
        rec.add_camera_with_trivial_rig(c)
        rec.add_image_with_trivial_frame(
            pycolmap.Image(image_id=iid, name=name, camera_id=iid), convert.rigid(p)
        )
        iids[v.id] = iid
    ref_cam, ref = views[cap.phone_view(cap.center_phone, "wide").id]
    # points 3..12 m in front of the centre wide, inside its field of view
    z = rng.uniform(3, 12, n_points)
    x = (rng.uniform(0, ref_cam.width - 1, n_points) - ref_cam.cx) / ref_cam.fx * z
    y = (rng.uniform(0, ref_cam.height - 1, n_points) - ref_cam.cy) / ref_cam.fy * z
    X = ref.inverse().apply(np.stack([x, y, z], 1))
    shown = [v for v in cap.views if v.id != skip]
    obs: dict[str, list] = {v.id: [] for v in shown}
    tracks = []
    for Xj in X:
        track = []
        for v in shown:
            cam, p = views[v.id]
            xc = p.apply(Xj[None])[0]
            if xc[2] <= 0:
                continue
            u, w = cam.fx * xc[0] / xc[2] + cam.cx, cam.fy * xc[1] / xc[2] + cam.cy
            if -0.5 <= u <= cam.width - 0.5 and -0.5 <= w <= cam.height - 0.5:
                track.append((v.id, len(obs[v.id])))
                obs[v.id].append(
                    (u + 0.5, w + 0.5)
                )  # COLMAP: the top-left pixel's corner at (0, 0)
        tracks.append(track)
    for v in shown:  # points2D must exist before the tracks refer to them
        im = rec.image(iids[v.id])
        im.points2D = pycolmap.Point2DList(
            [pycolmap.Point2D(np.array(uv, float)) for uv in obs[v.id]]
        )
    for Xj, track in zip(X, tracks):
        if len(track) >= 2:
            rec.add_point3D(
                Xj, pycolmap.Track([pycolmap.TrackElement(iids[vid], k) for vid, k in track])
            )
    return rec, names


def _cfg(**kw):
    base = dict(
        prior_focal_sigma=0.005,
        prior_principal_point_sigma_px=2.0,
        refine_focal_length=True,
        refine_principal_point=True,
        refine_distortion=True,
        prior_distortion_sigma=0.01,
        loss_scale_px=1.0,
        loss="soft_l1",
        min_track_length=2,
        min_rig_view_observations=10,
        ba_max_iterations=50,
        ba_tolerance=1e-10,
        filter_max_reproj_error_px=4.0,
        uncertainty_inflation=1.0,
        uncertainty_scale_sigma=0.0,
        rolling_shutter=True,  # no effect: the capture records no readout times
    )
    return types.SimpleNamespace(**(base | kw))


def _pose_err(a, b) -> tuple[float, float]:
    return rotation_angle_deg(a.R @ b.R.T), float(np.linalg.norm(a.center - b.center))


def test_camera_conversion_is_the_half_pixel_and_nothing_else():
    c = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100.0, 64, 48)
    c.params = [100.0, 32.0, 24.0]  # COLMAP's centre of a 64x48 image
    cam = convert.camera_from_colmap(c)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (
        100.0,
        100.0,
        31.5,
        23.5,
    )  # rigdata's: pixel centres at integers
    c2 = pycolmap.Camera.create_from_model_name(2, "PINHOLE", 100.0, 64, 48)
    c2.params = [100.0, 101.0, 10.0, 20.0]
    cam2 = convert.camera_from_colmap(c2)
    assert (cam2.fx, cam2.fy, cam2.cx, cam2.cy) == (100.0, 101.0, 9.5, 19.5)
    with pytest.raises(ValueError, match="FISHEYE"):
        convert.camera_from_colmap(
            pycolmap.Camera.create_from_model_name(3, "SIMPLE_RADIAL_FISHEYE", 100.0, 64, 48)
        )
    # the lens models: the principal point moves by 0.5, the distortion is COLMAP's
    for model, params in (
        ("SIMPLE_RADIAL", [100.0, 32.0, 24.0, -0.05]),
        ("RADIAL", [100.0, 32.0, 24.0, -0.05, 0.01]),
        ("OPENCV", [100.0, 101.0, 32.0, 24.0, -0.05, 0.01, 1e-3, -2e-3]),
    ):
        c3 = pycolmap.Camera.create_from_model_name(4, model, 100.0, 64, 48)
        c3.params = params
        lens = convert.camera_from_colmap(c3)
        assert lens.model == model and (lens.pinhole.cx, lens.pinhole.cy) == (31.5, 23.5)
        assert list(convert.camera_to_colmap(lens, 4).params) == params
        # rigdata's lens projects as COLMAP's camera (pixel centres differ by the 0.5)
        xy = np.array([[0.31, -0.22], [-0.4, 0.35]])
        want = np.array([c3.img_from_cam(np.array([x, y, 1.0])) for x, y in xy]) - 0.5
        got = lens.project(np.column_stack([xy, np.ones(2)]))[0]
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_model_writer_round_trips_a_calibration(truth, tmp_path):
    cap, views = truth
    convert.write_model_from_calibration(cap, views, tmp_path / "model")
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    back = convert.views_from_rec(rec, {convert.colmap_name(v): v.id for v in cap.views})
    assert set(back) == set(views)
    for vid, (cam, p) in views.items():
        c2, p2 = back[vid]
        assert np.allclose(
            [c2.fx, c2.fy, c2.cx, c2.cy], [cam.fx, cam.fy, cam.cx, cam.cy], atol=1e-9
        )
        assert np.allclose(p2.R, p.R, atol=1e-12) and np.allclose(p2.t, p.t, atol=1e-12)


def test_exact_reconstruction_reprojects_exactly(truth):
    cap, views = truth
    rec, names = synthetic_rec(cap, views)
    errs = mapping.image_errors(rec)
    assert len(errs) == 10 and all(n > 20 and e < 1e-9 for e, n in errs.values())
    # and the rig adjustment's view of it: observations in rigdata's convention (-0.5)
    prob, vids, *_ = rig._ba_problem(rec, cap, names, use_rig=True)
    R = np.einsum("cij,cjk->cik", prob.cam_from_rig_R, prob.rig_R[prob.cam_phone])
    t = (
        np.einsum("cij,cj->ci", prob.cam_from_rig_R, prob.rig_t[prob.cam_phone])
        + prob.cam_from_rig_t
    )
    uv = project(
        R[prob.obs_cam], t[prob.obs_cam], prob.intr[prob.obs_cam], prob.points[prob.obs_point]
    )
    assert np.max(np.abs(uv - prob.obs_uv)) < 1e-8
    assert len(set(prob.cam_phone)) == 5  # one pose per phone


def test_scale_to_metric_recovers_the_scale_from_the_rig(truth):
    cap, views = truth
    rec, names = synthetic_rec(cap, views)
    rec.transform(
        pycolmap.Sim3d(0.37, pycolmap.Rotation3d(), np.zeros(3))
    )  # an arbitrary mapping scale
    st = rig.scale_to_metric(rec, cap, names)
    assert (
        st["initial_scale"] == pytest.approx(1 / 0.37, rel=1e-9) and st["initial_scale_phones"] == 5
    )
    assert st["initial_scale_spread"] < 1e-9
    back = convert.views_from_rec(rec, names)
    for vid, (_, p) in views.items():
        dr, dc = _pose_err(back[vid][1], p)
        assert dr < 1e-9 and dc < 1e-9


def test_register_through_rig_poses_a_view_from_its_wide(truth, tmp_path):
    cap, views = truth
    rec, names = synthetic_rec(cap, views)
    tele = cap.phone_view("p1", "tele")
    iid = next(i for i in rec.reg_image_ids() if names[rec.image(i).name] == tele.id)
    rec.deregister_frame(rec.image(iid).frame_id)
    assert rig.posed_through_rig(cap, tele, {names[rec.image(i).name] for i in rec.reg_image_ids()})
    db_path = _database_for(tmp_path, rec)
    added = rig.register_through_rig(rec, cap, names, db_path)
    assert added == [tele.id]
    dr, dc = _pose_err(convert.pose(rec.image(iid).cam_from_world()), views[tele.id][1])
    assert dr < 1e-9 and dc < 1e-12
    # a wide is never posed through the rig: it *is* the rig frame
    assert not rig.posed_through_rig(cap, cap.phone_view("p1", "wide"), set(views))


def _database_for(tmp_path, rec):
    """A COLMAP database in ``tmp_path`` holding ``rec``'s cameras, images and keypoints."""
    path = str(tmp_path / "database.db")
    with pycolmap.Database.open(path) as db:
        for iid in sorted(rec.images):
            im = rec.image(iid)
            db.write_camera(rec.camera(im.camera_id), use_camera_id=True)
            db.write_image(
                pycolmap.Image(image_id=iid, name=im.name, camera_id=im.camera_id),
                use_image_id=True,
            )
            kp = np.array([p.xy for p in im.points2D], np.float32).reshape(-1, 2)
            db.write_keypoints(iid, kp)
    return path


def test_a_view_the_mapper_never_saw_is_added_from_the_database(truth, tmp_path):
    cap, views = truth
    full, names = synthetic_rec(cap, views)
    db_path = _database_for(tmp_path, full)
    tele = cap.phone_view("p3", "tele")
    # the same model without that image at all (as when COLMAP never touched it)
    rec, _ = synthetic_rec(cap, views, skip=tele.id)
    iid = cap.views.index(tele) + 1
    assert not rec.exists_image(iid) and full.image(iid).name == convert.colmap_name(tele)
    added = rig.register_through_rig(rec, cap, names, db_path)
    assert added == [tele.id] and rec.exists_image(iid)
    im = rec.image(iid)
    assert len(im.points2D) == len(full.image(iid).points2D)  # its keypoints came from the database
    dr, dc = _pose_err(convert.pose(im.cam_from_world()), views[tele.id][1])
    assert dr < 1e-9 and dc < 1e-12


def test_prior_adjustment_recovers_a_perturbed_rig(truth):
    cap, views = truth
    rec, names = synthetic_rec(cap, views, n_points=600)
    rng = np.random.default_rng(1)
    for pid in rec.point3D_ids():  # points off by ~1 cm, the phones' poses by ~2 mm
        rec.point3D(pid).xyz = rec.point3D(pid).xyz + rng.normal(0, 0.01, 3)
    centre = cap.phone_view(cap.center_phone, "wide").id
    for i in rec.reg_image_ids():
        v = cap.view(names[rec.image(i).name])
        if v.phone != cap.center_phone:  # the gauge: the centre phone stays
            p = convert.pose(rec.image(i).cam_from_world())
            rec.frame(rec.image(i).frame_id).rig_from_world = convert.rigid(
                type(p)(p.R, p.t + rng.normal(0, 0.002, 3))
            )
    before = max(e for e, _ in mapping.image_errors(rec).values())
    # loose priors: the manifest's prior intrinsics are not the truth, and tight ones would
    # (rightly) hold the solution off it by a hundredth of a pixel
    st = rig.refine_with_priors(
        rec,
        cap,
        _cfg(prior_focal_sigma=1.0, prior_principal_point_sigma_px=400.0),
        names,
        use_rig=True,
        passes=2,
    )
    after = mapping.image_errors(rec)
    assert before > 0.3 and max(e for e, _ in after.values()) < 1e-3, (before, after)
    back = convert.views_from_rec(rec, names)
    for vid, (cam, p) in views.items():
        dr, dc = _pose_err(back[vid][1], p)
        assert dr < 0.01 and dc < 1e-4, (vid, dr, dc)
        # focal length trades against depth with five near-parallel phones: 0.05 % here
        assert abs(back[vid][0].fx / cam.fx - 1) < 2e-3 and abs(back[vid][0].cx - cam.cx) < 0.05
    assert back[centre][1].center == pytest.approx(views[centre][1].center, abs=1e-12)
    assert st["ba_points_dropped"] == 0


def test_initial_pairs_are_wide_views_of_different_phones_best_first(truth, tmp_path):
    cap, _ = truth
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 10, 1, 1
    opts.num_points3D = 200
    opts.match_sparsity = 0.3  # pairs with different numbers of matches
    opts.inlier_match_ratio = 0.8
    db_path = tmp_path / "synthetic.db"
    with pycolmap.Database.open(str(db_path)) as db:
        pycolmap.synthesize_dataset(opts, db)
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        names = {im.name: v.id for im, v in zip(images, cap.views)}
        ids = {names[im.name]: im.image_id for im in images}
        counts = {}
        for a in cap.views:
            for b in cap.views:
                if a.id < b.id:
                    try:
                        counts[(a.id, b.id)] = db.read_two_view_geometry(
                            ids[a.id], ids[b.id]
                        ).inlier_matches.shape[0]
                    except Exception:
                        counts[(a.id, b.id)] = 0
    pairs = database.init_pairs(db_path, cap, names)
    by_id = {i: vid for vid, i in ids.items()}
    got = [(by_id[a], by_id[b]) for a, b in pairs]
    assert got, "no pair"
    for a, b in got:
        va, vb = cap.view(a), cap.view(b)
        assert va.camera == vb.camera == "wide" and va.phone != vb.phone
    n = [counts[tuple(sorted(p))] for p in got]
    assert n == sorted(n, reverse=True) and min(n) > 0
    want = {
        p
        for p, k in counts.items()
        if k > 0
        and cap.view(p[0]).camera == cap.view(p[1]).camera == "wide"
        and cap.view(p[0]).phone != cap.view(p[1]).phone
    }
    assert {tuple(sorted(p)) for p in got} == want
