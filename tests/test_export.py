"""``rigdata export``: every format read back by readers rigdata did not write (OpenCV for PFM
and PNG, pycolmap for the COLMAP text model), the disparities equal to rigdata's within the
format's quantisation on every known pixel; unknown pixels are unknown there too."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rigdata.cli import main
from rigdata.io.images import read_exr, read_png
from rigdata.io.jsonio import read_json
from rigdata.io.layout import WorkLayout
from rigdata.stages import pack
from tests.test_reliability import calibrated, work  # noqa: F401

MIN_C = 0.5


def export(tmp_path: Path, fmt: str, *sources) -> Path:
    out = tmp_path / fmt
    r = CliRunner().invoke(
        main, ["-q", "export", *map(str, sources), "--format", fmt, "-o", str(out)]
    )
    assert r.exit_code == 0, r.output
    return out


def truth_maps(work: Path):  # noqa: F811
    lay = WorkLayout(work)
    d, c = read_exr(lay.rectified("disp_left")), read_exr(lay.rectified("conf_left"))
    known = (d > 0) & (c >= MIN_C)
    key = read_json(lay.record("rectify"))["capture_id"]
    return lay, d, c, known, key


def read_pfm_cv(p: Path) -> np.ndarray:
    a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert a is not None and a.dtype == np.float32, p
    return a


def test_middlebury_reads_back_exactly(work, tmp_path):  # noqa: F811
    out = export(tmp_path, "middlebury", work)
    lay, d, c, known, key = truth_maps(work)
    scene = out / "Middlebury2014/train" / key
    got = read_pfm_cv(scene / "disp0.pfm")
    assert got.shape == d.shape
    assert np.array_equal(got[known], d[known])  # float32: exact
    assert np.all(np.isinf(got[~known]))  # unknown = inf, as Middlebury writes it
    assert np.allclose(read_pfm_cv(scene / "conf0.pfm"), c)
    im0 = cv2.imread(str(scene / "im0.png"))[..., ::-1]
    assert np.array_equal(im0, read_png(lay.rectified("left")))
    calib = dict(line.split("=", 1) for line in (scene / "calib.txt").read_text().splitlines())
    doc = read_json(lay.rectified("doc"))
    assert float(calib["baseline"]) == pytest.approx(1000 * doc["baseline_m"])
    assert (int(calib["width"]), int(calib["height"])) == (doc["width"], doc["height"])
    assert float(calib["vmax"]) == pytest.approx(float(d[known].max()), abs=1e-5)
    assert int(calib["ndisp"]) >= float(calib["vmax"])


def test_eth3d_reads_back_exactly_with_its_mask(work, tmp_path):  # noqa: F811
    out = export(tmp_path, "eth3d", work)
    lay, d, c, known, key = truth_maps(work)
    got = read_pfm_cv(out / "ETH3D/two_view_training_gt" / key / "disp0GT.pfm")
    assert np.array_equal(got[known], d[known]) and np.all(np.isinf(got[~known]))
    mask = cv2.imread(
        str(out / "ETH3D/two_view_training_gt" / key / "mask0nocc.png"), cv2.IMREAD_UNCHANGED
    )
    occ = read_exr(lay.occlusion("left"))
    assert np.array_equal(mask == 255, known & (occ < 0.5))
    assert (out / "ETH3D/two_view_training" / key / "im1.png").is_file()


def test_kitti_reads_back_within_its_quantisation(work, tmp_path):  # noqa: F811
    out = export(tmp_path, "kitti", work)
    lay, d, c, known, key = truth_maps(work)
    q = cv2.imread(
        str(out / "Kitti2015/training/disp_occ_0" / f"{key}_10.png"), cv2.IMREAD_UNCHANGED
    )
    assert q.dtype == np.uint16
    got = q.astype(np.float64) / 256.0
    assert np.max(np.abs(got[known] - d[known])) <= 0.5 / 256 + 1e-9  # 1/256 px quantisation
    assert np.all(q[~known] == 0)  # 0 = invalid
    assert (out / "Kitti2015/training/image_3" / f"{key}_10.png").is_file()


def test_depth_png_reads_back_within_a_millimetre_and_its_cameras_with_pycolmap(work, tmp_path):  # noqa: F811
    pycolmap = pytest.importorskip("pycolmap")
    out = export(tmp_path, "depth-png", work)
    lay, *_, key = truth_maps(work)
    cams = read_json(lay.mvs_cameras)
    for view in cams:
        z, c = read_exr(lay.depth(view)), read_exr(lay.conf(view))
        deep = z * 1000 > 65535  # beyond 65.535 m: not representable, exported as unknown
        known = (z > 0) & (c >= MIN_C) & ~deep
        mm = cv2.imread(str(out / key / "depth" / f"{view}.png"), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16
        assert np.max(np.abs(mm[known] / 1000.0 - z[known])) <= 0.0005 + 1e-7
        assert np.all(mm[~known] == 0)
        conf = cv2.imread(str(out / key / "conf" / f"{view}.png"), cv2.IMREAD_UNCHANGED)
        assert np.max(np.abs(conf / 255.0 - c)) <= 0.5 / 255 + 1e-7
    rec = pycolmap.Reconstruction(str(out / key / "sparse"))
    calib = read_json(lay.calibration)["views"]
    assert sorted(im.name for im in rec.images.values()) == sorted(f"{v}.png" for v in cams)
    for im in rec.images.values():
        view = im.name.removesuffix(".png")
        cam = rec.cameras[im.camera_id]
        assert (
            cam.params[2] == pytest.approx(cams[view]["cx"] + 0.5) if "cx" in cams[view] else True
        )
        t = np.asarray(im.cam_from_world().translation)
        assert np.allclose(t, calib[view]["cam_from_world"]["translation"], atol=1e-9)


def test_export_from_shards_equals_export_from_the_work_folder(work, tmp_path):  # noqa: F811
    shards = tmp_path / "s"
    pack.run(pack.PackConfig(test_fraction=0.0), [work], shards, progress=False)
    a = export(tmp_path / "a", "middlebury", work)
    b = export(tmp_path / "b", "middlebury", shards)
    key = truth_maps(work)[-1]
    for f in ("disp0.pfm", "disp1.pfm", "conf0.pfm", "im0.png", "im1.png", "calib.txt"):
        fa = a / "Middlebury2014/train" / key / f
        fb = b / "Middlebury2014/train" / key / f
        assert fa.read_bytes() == fb.read_bytes(), f
    r = CliRunner().invoke(
        main, ["-q", "export", str(shards), "--format", "depth-png", "-o", str(tmp_path / "d")]
    )
    assert r.exit_code == 2 and "work folders" in r.output


def test_export_refuses_a_user_folder_and_a_stale_work_folder(work, tmp_path):  # noqa: F811
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    r = CliRunner().invoke(
        main, ["-q", "export", str(work), "--format", "kitti", "-o", str(tmp_path / "mine")]
    )
    assert r.exit_code == 2 and "not a rigdata export folder" in r.output
    w = tmp_path / "w"
    shutil.copytree(work, w)
    (w / "rectify" / "disp_left.exr").write_bytes(b"changed")
    r = CliRunner().invoke(
        main, ["-q", "export", str(w), "--format", "kitti", "-o", str(tmp_path / "k")]
    )
    assert r.exit_code == 2 and "cannot export" in r.output, r.output
    assert not (tmp_path / "k").exists()
