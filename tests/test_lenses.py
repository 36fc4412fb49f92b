"""Lens distortion end to end (issue 11 of the tracker's "real phone lenses"): the simulator's
phone lenses, MVS on undistorted images, W maps into the distorted images, the audit through
the true lenses, and calibrations from COLMAP models."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rigdata import audit, config
from rigdata.errors import InputError
from rigdata.geometry.camera import LensCamera, camera_from_json
from rigdata.io.images import read_exr
from rigdata.io.jsonio import read_json
from rigdata.io.layout import TruthLayout, WorkLayout
from rigdata.sim import simulate as sim
from rigdata.stages import build_gt, occlusion, rectify, sfm

# the tiny preset at its own size, 48 planes (as the other tiny-capture tests)
OV = ["mvs.width=0", "mvs.height=0", "mvs.num_planes=48", "rectify.width=0", "rectify.height=0"]


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same tiny scene with and without phone lenses, built with the truth calibration."""
    out = tmp_path_factory.mktemp("lenses")
    caps = {
        d: sim.run(out / d, count=1, seed=21, preset="tiny", progress=False, distortion=d)[0]
        for d in ("none", "phone")
    }
    cfg = config.build(None, OV)
    works = {}
    for d, cap in caps.items():
        w = out / f"work-{d}"
        build_gt.run(
            cfg, cap, w, calibration=TruthLayout.of_capture(cap).calibration, progress=False
        )
        rectify.run(cfg["rectify"], w, capture=cap)
        occlusion.run(cfg["occlusion"], w)
        works[d] = w
    return caps, works


def test_phone_lenses_change_only_the_lens(pair):
    caps, _ = pair
    plain, lens = (
        read_json(TruthLayout.of_capture(caps[d]).calibration) for d in ("none", "phone")
    )
    m = read_json(caps["phone"] / "capture.json")
    assert (
        m["metadata"]["distortion"] == "phone"
        and "distortion" not in read_json(caps["none"] / "capture.json")["metadata"]
    )
    for v, d in lens["views"].items():
        cam = camera_from_json(d["intrinsics"])
        assert isinstance(cam, LensCamera) and cam.model == "RADIAL"
        assert cam.pinhole == camera_from_json(plain["views"][v]["intrinsics"])  # same optics
        assert d["cam_from_world"] == plain["views"][v]["cam_from_world"]  # same rig
        k_max = 0.10 if v.endswith("wide") else 0.03
        assert 0 < abs(cam.k1) <= k_max
        prior = camera_from_json(next(x for x in m["views"] if x["id"] == v)["prior_intrinsics"])
        assert prior.model == "RADIAL" and abs(prior.k1 - cam.k1) < 0.03  # a factory estimate
    # the truth depth is on the distorted grid: a wide pixel's true point, projected through
    # the tele's true lens, meets the tele's own truth depth (where it is not hidden)
    tl = TruthLayout.of_capture(caps["phone"])
    cams = {v: (camera_from_json(d["intrinsics"]), d) for v, d in lens["views"].items()}
    from rigdata.geometry.camera import Pose

    cw, pw = cams["p2_wide"][0], Pose.from_json(cams["p2_wide"][1]["cam_from_world"])
    ct, pt = cams["p2_tele"][0], Pose.from_json(cams["p2_tele"][1]["cam_from_world"])
    zw, zt = read_exr(tl.depth("p2_wide")), read_exr(tl.depth("p2_tele"))
    g = cw.pixel_grid()
    X = pw.inverse().apply(cw.unproject(g, zw.astype(np.float64)))
    uv, z = ct.project(pt.apply(X))
    xi, yi = np.rint(uv[..., 0]).astype(int), np.rint(uv[..., 1]).astype(int)
    ok = (zw > 0) & (xi >= 0) & (xi < ct.width) & (yi >= 0) & (yi < ct.height)
    agree = np.abs(zt[yi[ok], xi[ok]] / z[ok] - 1) < 0.01
    assert agree.mean() > 0.8, agree.mean()  # the rest: occlusion and depth edges


def test_mvs_undistorts_and_the_maps_reach_the_distorted_images(pair):
    caps, works = pair
    lay = WorkLayout(works["phone"])
    cams = read_json(lay.mvs_cameras)
    assert all(
        c["model"] == "PINHOLE" and c["undistorted_from"]["model"] == "RADIAL"
        for c in cams.values()
    )
    assert "undistorted_from" not in next(
        iter(read_json(WorkLayout(works["none"]).mvs_cameras).values())
    )
    doc = read_json(lay.rectified("doc"))
    assert doc["right"]["source_intrinsics"]["model"] == "RADIAL"
    # W_r is the undistorted map through the lens: it differs from the homography's map
    lens = camera_from_json(doc["right"]["source_intrinsics"])
    xy = read_exr(lay.rectified("warp_right"))
    H = np.asarray(doc["right"]["rect_to_source_homography"])
    g = np.concatenate(
        [np.indices(xy.shape[:2])[::-1].transpose(1, 2, 0), np.ones(xy.shape[:2] + (1,))], -1
    )
    p = g @ H.T
    pin = p[..., :2] / p[..., 2:]
    np.testing.assert_allclose(xy, lens.distort_pixels(pin), atol=1e-3)
    assert np.abs(xy - pin).max() > 0.5


def test_ground_truth_with_lenses_is_as_good_as_without(pair):
    caps, works = pair
    rows = {}
    for d in ("none", "phone"):
        report = audit.run(works[d], TruthLayout.of_capture(caps[d]).root)
        r = report.sections
        rows[d] = (r["mvs"]["summary"], r["rectified"])
        # the truth calibration: the SfM rows' lens is exact, and the table shows it
        if d == "phone":
            assert r["sfm"]["summary"]["max_distortion_error"] == 0.0
            assert r["sfm"]["summary"]["distortion_within_target"]
            assert "k1 est/true" in audit.format_table(report)
    mvs_n, mvs_p = rows["none"][0], rows["phone"][0]
    rect_n, rect_p = rows["none"][1], rows["phone"][1]
    # the truth calibration: rectification exact through the distorted truth (issue target 0.02)
    assert rect_p["summary"]["vertical_rms_px"] < 0.02, rect_p["summary"]
    # MVS + confidence and the rectified GT within 10 % of the same scene without lenses
    assert abs(mvs_p["coverage"] / mvs_n["coverage"] - 1) < 0.10, (mvs_n, mvs_p)
    assert mvs_p["within_plane"] > mvs_n["within_plane"] - 0.03, (mvs_n, mvs_p)
    cn, cp = rect_n["views"]["right"]["coverage"], rect_p["views"]["right"]["coverage"]
    assert abs(cp / cn - 1) < 0.10, (cn, cp)
    # the dual pixels, left unwarped, still line up with the rectified right image through W_r
    assert rect_p["dual_pixel"]["ncc"] > 0.9 and rect_p["dual_pixel"]["shift_norm_px"] < 0.3


def test_a_colmap_model_is_a_calibration(pair, tmp_path):
    caps, works = pair
    cap = caps["phone"]
    model = WorkLayout(works["phone"]).sfm_model  # written from the truth calibration
    r = sfm.run(config.build(None, OV)["sfm"], tmp_path / "w", capture=cap, calibration=model)
    got = read_json(r.calibration)["views"]
    want = read_json(WorkLayout(works["phone"]).calibration)["views"]
    for v in want:
        assert got[v]["intrinsics"]["model"] == "RADIAL"
        np.testing.assert_allclose(
            got[v]["intrinsics"]["params"], want[v]["intrinsics"]["params"], atol=1e-6
        )
        for k in ("rotation", "translation"):
            np.testing.assert_allclose(
                got[v]["cam_from_world"][k], want[v]["cam_from_world"][k], atol=1e-6
            )
    assert r.stats["colmap_model"]["scale"] == pytest.approx(1.0, abs=1e-9)
    # the text format too, and a model at another scale is made metric by the rig prior
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    rec.transform(pycolmap.Sim3d(3.0, pycolmap.Rotation3d(), np.zeros(3)))
    txt = tmp_path / "txt"
    txt.mkdir()
    rec.write_text(str(txt))
    r2 = sfm.run(config.build(None, OV)["sfm"], tmp_path / "w2", capture=cap, calibration=txt)
    assert r2.stats["colmap_model"]["scale"] == pytest.approx(1 / 3, rel=1e-9)
    got2 = read_json(r2.calibration)["views"]
    for v in want:
        np.testing.assert_allclose(
            got2[v]["cam_from_world"]["translation"],
            want[v]["cam_from_world"]["translation"],
            atol=1e-6,
        )


def test_colmap_models_that_cannot_be_a_calibration_are_refused(pair, tmp_path):
    caps, works = pair
    model = WorkLayout(works["phone"]).sfm_model
    cfg = config.build(None, OV)["sfm"]
    with pytest.raises(InputError, match="not a COLMAP sparse model"):
        sfm.run(cfg, tmp_path / "a", capture=caps["phone"], calibration=tmp_path)
    # a capture whose manifest has no rig prior: the model's scale cannot be made metric
    cap = tmp_path / "noprior" / caps["phone"].name
    shutil.copytree(caps["phone"], cap)
    m = json.loads((cap / "capture.json").read_text())
    for p in m["rig"]["phones"]:
        p.pop("cam_from_rig", None)
    (cap / "capture.json").write_text(json.dumps(m))
    with pytest.raises(InputError, match="non-metric|scale is arbitrary"):
        sfm.run(cfg, tmp_path / "b", capture=cap, calibration=model)
    # a view the model lacks is named
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    iid = next(i for i in rec.reg_image_ids() if rec.image(i).name.startswith("p4/tele"))
    rec.deregister_frame(rec.image(iid).frame_id)
    part = tmp_path / "part"
    part.mkdir()
    rec.write(str(part))
    with pytest.raises(InputError, match="p4_tele"):
        sfm.run(cfg, tmp_path / "c", capture=caps["phone"], calibration=part)
