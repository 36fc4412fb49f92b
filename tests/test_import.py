# ruff: noqa: E501 - test tables read better one case a line
"""``rigdata import``: raw phone output into captures (the simulator's ``--layout phones``),
camera2's conventions, NV21 and PGM, synchronisation, and every class of bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rigdata.cli import main
from rigdata.geometry.camera import Pose
from rigdata.io.capture import check_capture
from rigdata.io.images import read_png
from rigdata.io.jsonio import read_json
from rigdata.io.raw import (
    camera2_camera,
    camera2_pose,
    camera_to_camera2,
    nv21_to_rgb,
    pose_to_camera2,
    read_pgm16,
    write_pgm16,
)
from rigdata.sim import phones, simulate


def cli(*args):
    r = CliRunner().invoke(main, ["-q", *map(str, args)])
    assert "Traceback" not in r.output and "internal error" not in r.output, r.output
    return r


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> tuple[Path, Path, Path]:
    """Two tiny captures (seed 5) as the phones' output, and the same captures direct."""
    root = tmp_path_factory.mktemp("raw")
    r, t = phones.run(root / "ph", 2, 5, "tiny", sync_jitter_ms=0.2)
    direct = simulate.run(root / "direct", count=2, seed=5, preset="tiny", progress=False)
    return r, t, direct[0].parent


def copy_raw(raw, tmp_path) -> Path:
    dst = tmp_path / raw.name
    shutil.copytree(raw, dst)
    return dst


def first(raw: Path, phone: str, role: str, suffix: str) -> Path:
    return sorted((raw / phone / role).glob(f"*{suffix}"))[0]


def test_nv21_conversion_is_bt601_full_range():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (8, 12, 3), np.uint8)
    rgb = np.repeat(np.repeat(rgb[::2, ::2], 2, 0), 2, 1)  # constant over 2x2: no chroma loss
    buf = np.frombuffer(phones.rgb_to_nv21(rgb), np.uint8)
    got = nv21_to_rgb(buf, 12, 8)
    from PIL import Image  # Pillow's YCbCr -> RGB is JFIF (BT.601 full range)

    y = buf[:96].reshape(8, 12)
    vu = buf[96:].reshape(4, 6, 2)
    cb = np.repeat(np.repeat(vu[..., 1], 2, 0), 2, 1)
    cr = np.repeat(np.repeat(vu[..., 0], 2, 0), 2, 1)
    pil = np.asarray(Image.fromarray(np.stack([y, cb, cr], -1), "YCbCr").convert("RGB"))
    assert np.max(np.abs(got.astype(int) - pil.astype(int))) <= 1
    # OpenCV's NV21 conversion is BT.601 video range: the same after mapping the range
    lim = buf.astype(np.float64).copy()
    lim[:96] = 16 + lim[:96] * 219 / 255
    lim[96:] = 128 + (lim[96:] - 128) * 224 / 255
    ocv = cv2.cvtColor(np.rint(lim).astype(np.uint8).reshape(12, 12), cv2.COLOR_YUV2RGB_NV21)
    assert np.max(np.abs(got.astype(int) - ocv.astype(int))) <= 3
    assert np.max(np.abs(got.astype(int) - rgb.astype(int))) <= 2  # and it inverts the writer


def test_pgm_round_trip_and_refusals(tmp_path):
    img = (np.arange(12, dtype=np.uint16) * 5000).reshape(3, 4)
    write_pgm16(tmp_path / "a.pgm", img)
    assert np.array_equal(read_pgm16(tmp_path / "a.pgm"), img)
    (tmp_path / "b.pgm").write_bytes(b"P5\n4 3\n255\n" + bytes(12))
    with pytest.raises(Exception, match="16-bit"):
        read_pgm16(tmp_path / "b.pgm")
    (tmp_path / "c.pgm").write_bytes(b"P5\n4 3\n65535\n" + bytes(10))
    with pytest.raises(Exception, match="needs 24"):
        read_pgm16(tmp_path / "c.pgm")


def test_camera2_conversions_invert(tmp_path):
    for intr in (
        {"model": "PINHOLE", "width": 160, "height": 120, "params": [200.0, 201.0, 79.3, 59.6]},
        {
            "model": "RADIAL",
            "width": 160,
            "height": 120,
            "params": [200.0, 79.3, 59.6, -0.05, 0.01],
        },
        {
            "model": "OPENCV",
            "width": 160,
            "height": 120,
            "params": [200.0, 201.0, 79.3, 59.6, -0.05, 0.01, 1e-3, -2e-3],
        },
    ):
        got = camera2_camera(camera_to_camera2(intr), 160, 120, tmp_path)
        assert got["model"] == intr["model"] and np.allclose(got["params"], intr["params"])
    # camera2's pixel centres are at half-integers: its principal point is rigdata's + 0.5
    assert camera_to_camera2(
        {"model": "PINHOLE", "width": 10, "height": 10, "params": [1, 1, 4.5, 4.5]}
    )["android.lens.intrinsicCalibration"][2:4] == [5.0, 5.0]
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    pose = Pose(Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix(), rng.normal(0, 0.02, 3))
    ref, back = camera2_pose(pose_to_camera2(pose), tmp_path)
    assert ref == "PRIMARY_CAMERA" and np.allclose(back.R, pose.R) and np.allclose(back.t, pose.t)


def test_import_gives_the_direct_captures_priors_and_pixels(raw, tmp_path):
    r, truth, direct = raw
    out = tmp_path / "caps"
    res = cli("import", r, "-o", out)
    assert res.exit_code == 0, res.output
    caps = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(caps) == 2
    for imp, d in zip(caps, sorted(direct.iterdir())):
        cap, problems = check_capture(imp)
        assert cap is not None and not [p for p in problems if p.severity == "error"], problems
        mi, md = read_json(imp / "capture.json"), read_json(d / "capture.json")
        assert (truth / imp.name / "calibration.json").is_file()
        for vi, vd in zip(
            sorted(mi["views"], key=lambda v: v["id"]), sorted(md["views"], key=lambda v: v["id"])
        ):
            assert vi["prior_intrinsics"]["model"] == vd["prior_intrinsics"]["model"]
            assert np.allclose(
                vi["prior_intrinsics"]["params"], vd["prior_intrinsics"]["params"], atol=1e-9
            )
            assert vi["image"].endswith(".jpg")
            if "dual_pixel" in vd:
                a_i, a_d = (
                    read_png(imp / vi["dual_pixel"]["a"]),
                    read_png(d / vd["dual_pixel"]["a"]),
                )
                assert np.max(np.abs(a_i.astype(int) - a_d.astype(int))) <= 2  # black level removed
                assert vi["dual_pixel"]["to_image"] == vd["dual_pixel"]["to_image"]
        for pi, pd in zip(mi["rig"]["phones"], md["rig"]["phones"]):
            ti, td = pi["cam_from_rig"]["tele"], pd["cam_from_rig"]["tele"]
            assert np.allclose(ti["translation"], td["translation"], atol=1e-12)
            assert np.allclose(np.abs(ti["rotation"]), np.abs(td["rotation"]), atol=1e-9)
        assert mi["metadata"]["sync"]["spread_ms"] <= 0.2
        assert set(mi["metadata"]["frames"]["p0_wide"]) >= {
            "timestamp_ns",
            "exposure_time_ns",
            "iso",
            "rolling_shutter_skew_ns",
        }
    # the JPEG bytes are the phone's, unchanged
    jpg = first(r, "p0", "wide", ".jpg")
    assert (caps[0] / "images/p0_wide.jpg").read_bytes() == jpg.read_bytes()


@pytest.mark.parametrize("jitter,ok", [(5.0, False), (0.5, True)])
def test_sync_spread(tmp_path, jitter, ok):
    r, _ = phones.run(tmp_path / "ph", 1, 8, "tiny", sync_jitter_ms=jitter)
    res = cli("import", r, "-o", tmp_path / "caps", "--max-sync-ms", "1")
    doc = read_json(tmp_path / "caps" / "import.json")
    if ok:
        assert res.exit_code == 0 and len(doc["imported"]) == 1 and not doc["refused"]
    else:
        assert res.exit_code == 2 and "spreads over" in res.output, res.output
        assert doc["imported"] == [] and doc["refused"][0]["spread_ms"] > 1
        assert "phone" in doc["refused"][0]
        assert not [p for p in (tmp_path / "caps").iterdir() if p.is_dir()]


def test_the_phones_state_the_times_a_realistic_capture_was_rendered_with(tmp_path):
    """--layout phones --realism motion,rolling: each phone's trigger offset in the scene is in
    its timestamps, so import sees the spread; the readouts are each camera's."""
    from rigdata.sim import shutter

    r, _ = phones.run(tmp_path / "ph", 1, 8, "tiny", sync_jitter_ms=0.0, realism="motion,rolling")
    refused = cli("import", r, "-o", tmp_path / "a", "--max-sync-ms", "1")
    assert refused.exit_code == 2 and "spreads over" in refused.output, refused.output
    ok = cli("import", r, "-o", tmp_path / "b", "--max-sync-ms", "20")
    assert ok.exit_code == 0, ok.output
    (cap,) = [p for p in (tmp_path / "b").iterdir() if (p / "capture.json").is_file()]
    md = read_json(cap / "capture.json")["metadata"]
    assert 1 < md["sync"]["spread_ms"] <= 6
    for v, f in md["frames"].items():
        role = v.split("_")[1]
        assert f["rolling_shutter_skew_ns"] == shutter.READOUT_MS[role] * 1e6


def test_the_phones_layout_takes_the_shake_and_the_trigger_offsets(tmp_path):
    """simulate --layout phones passes --shake-deg-s and --trigger-ms on (they were dropped: the
    raw output always had the default shake)."""
    speeds, spreads = [], []
    for k, (shake, trig) in enumerate([(3.0, 3.0), (15.0, 30.0)]):
        out = tmp_path / str(k)
        r = cli(
            *("simulate", "-n", "1", "-s", "8", "-p", "tiny", "--layout", "phones"),
            *("--realism", "motion,rolling", "--shake-deg-s", str(shake)),
            *("--trigger-ms", str(trig), str(out)),
        )
        assert r.exit_code == 0, r.output
        (optics,) = (out / "sim-tiny-s8-truth").glob("*/optics.json")
        doc = read_json(optics)
        speeds.append(doc["rolling_shutter"]["angular_speed_deg_s"])
        spreads.append([abs(v["trigger_offset_ms"]) for v in doc["views"].values()])
    assert speeds[1] == pytest.approx(5 * speeds[0], rel=1e-6)
    assert max(spreads[1]) > 3.0 >= max(spreads[0])


def test_clock_offsets_undo_a_known_skew(tmp_path):
    r, _ = phones.run(tmp_path / "ph", 1, 9, "tiny", sync_jitter_ms=0.0)
    # phone p4's clock runs 7 ms ahead: its files are named 7 ms late
    for f in sorted((r / "p4").rglob("*")):
        if f.is_file():
            ts, rest = f.name.split(".", 1) if "_" not in f.name else f.name.split("_", 1)
            sep = "." if "_" not in f.name else "_"
            new = f.with_name(f"{int(ts) + 7_000_000}{sep}{rest}")
            if f.suffix == ".json":
                m = json.loads(f.read_text())
                m["android.sensor.timestamp"] += 7_000_000
                f.write_text(json.dumps(m))
            f.rename(new)
    assert cli("import", r, "-o", tmp_path / "a").exit_code == 2
    (tmp_path / "off.json").write_text(json.dumps({"p4": 7_000_000}))
    res = cli("import", r, "-o", tmp_path / "b", "--clock-offsets", tmp_path / "off.json")
    assert res.exit_code == 0, res.output


def test_nv21_frames_import(tmp_path):
    r, _ = phones.run(tmp_path / "ph", 1, 10, "tiny", image_format="nv21")
    res = cli("import", r, "-o", tmp_path / "caps")
    assert res.exit_code == 0, res.output
    cap = next(p for p in (tmp_path / "caps").iterdir() if p.is_dir())
    assert (cap / "images/p2_wide.png").is_file() and check_capture(cap)[0] is not None


def _exif_jpeg(path: Path, f35: int) -> None:
    from PIL import Image

    img = Image.open(path)
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = f35
    img.save(path, exif=exif, quality=95)


def _bad(kind: str, r: Path) -> str:
    """Break ``r`` as ``kind`` says; returns a fragment the message must contain."""
    if kind == "a phone's camera missing":
        shutil.rmtree(r / "p3" / "tele")
        return "no tele camera folder"
    if kind == "a frame missing in one group":
        for f in (r / "p1" / "wide").glob(f"{first(r, 'p1', 'wide', '.jpg').stem}*"):
            f.unlink()
        return "missing from that group"
    if kind == "sizes that disagree with the metadata (NV21)":
        return "not used"
    if kind == "a PGM of the wrong bit depth":
        p = first(r, "p2", "wide", "_left.pgm")
        img = read_pgm16(p)
        p.write_bytes(f"P5\n{img.shape[1]} {img.shape[0]}\n255\n".encode() + bytes(img.size))
        return "16-bit"
    if kind == "a PGM of the wrong size":
        p = first(r, "p2", "wide", "_right.pgm")
        write_pgm16(p, read_pgm16(p)[:-2])
        return "differ in size"
    if kind == "unparsable metadata":
        first(r, "p0", "tele", ".json").write_text("{not json")
        return "unparsable camera metadata"
    if kind == "duplicate timestamps":
        j = first(r, "p0", "wide", ".jpg")
        shutil.copy(j, j.with_suffix(".png"))
        return "two frames with timestamp"
    if kind == "a metadata focal 10x off the EXIF one":
        j = first(r, "p1", "tele", ".jpg")
        w = cv2.imread(str(j)).shape[1]
        m = json.loads(j.with_suffix(".json").read_text())
        f = m["android.lens.intrinsicCalibration"][0]
        _exif_jpeg(j, int(round(f * 10 / w * 36)))  # an EXIF focal 10x the metadata's
        return "the EXIF one"
    if kind == "an image size that disagrees with the metadata":
        p = first(r, "p4", "wide", ".json")
        m = json.loads(p.read_text())
        m["android.sensor.info.preCorrectionActiveArraySize"] = [
            0,
            0,
            4000,
            2000,
        ]  # 2:1, the image is 4:3
        p.write_text(json.dumps(m))
        return "their sizes disagree"
    if kind == "a JPEG whose header says 60000x60000":
        j = first(r, "p0", "wide", ".jpg")
        data = bytearray(j.read_bytes())
        i = 2
        while data[i + 1] not in (0xC0, 0xC2):  # to the start-of-frame marker
            i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
        data[i + 5 : i + 9] = (60000).to_bytes(2, "big") * 2
        j.write_bytes(bytes(data))
        return "megapixels"
    if kind == "metadata nested 50,000 deep":
        first(r, "p1", "tele", ".json").write_text("[" * 50000 + "]" * 50000)
        return "nested deeper"
    if kind == "a metadata timestamp that is not the file's":
        p = first(r, "p3", "wide", ".json")
        m = json.loads(p.read_text())
        m["android.sensor.timestamp"] += 1
        p.write_text(json.dumps(m))
        return "SENSOR_TIMESTAMP"
    if kind == "an unknown mask of the wrong size":
        j = first(r, "p2", "wide", ".jpg")
        cv2.imwrite(str(j.with_name(j.stem + "_unknown.png")), np.zeros((7, 9), np.uint8))
        return "expected"
    if kind == "an unknown mask in colour":
        j = first(r, "p2", "tele", ".jpg")
        h, w = cv2.imread(str(j)).shape[:2]
        cv2.imwrite(str(j.with_name(j.stem + "_unknown.png")), np.zeros((h, w, 3), np.uint8))
        return "single-channel"
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind",
    [
        "an unknown mask of the wrong size",
        "an unknown mask in colour",
        "a phone's camera missing",
        "a frame missing in one group",
        "a PGM of the wrong bit depth",
        "a PGM of the wrong size",
        "unparsable metadata",
        "duplicate timestamps",
        "a metadata focal 10x off the EXIF one",
        "a metadata timestamp that is not the file's",
        "an image size that disagrees with the metadata",
        "a JPEG whose header says 60000x60000",
        "metadata nested 50,000 deep",
    ],
)
def test_bad_input_is_refused_before_anything_is_written(raw, tmp_path, kind):
    r = copy_raw(raw[0], tmp_path)
    says = _bad(kind, r)
    out = tmp_path / "caps"
    res = cli("import", r, "-o", out)
    assert res.exit_code == 2 and says in res.output, res.output
    assert str(r) in res.output  # the message names the file or folder
    assert not out.exists() or not [p for p in out.iterdir() if p.is_dir()]


def test_nv21_of_the_wrong_size(tmp_path):
    r, _ = phones.run(tmp_path / "ph", 1, 11, "tiny", image_format="nv21")
    y = first(r, "p2", "tele", ".yuv")
    y.write_bytes(y.read_bytes()[:-10])
    res = cli("import", r, "-o", tmp_path / "caps")
    assert res.exit_code == 2 and "NV21 frame has" in res.output and y.name in res.output


def test_without_metadata_the_exif_focal_is_the_prior(raw, tmp_path, caplog):
    r = copy_raw(raw[0], tmp_path)
    j = first(r, "p0", "tele", ".jpg")
    f = json.loads(j.with_suffix(".json").read_text())["android.lens.intrinsicCalibration"][0]
    w = cv2.imread(str(j)).shape[1]
    _exif_jpeg(j, int(round(f / w * 36)))
    j.with_suffix(".json").unlink()
    res = cli("import", r, "-o", tmp_path / "caps")
    assert res.exit_code == 0, res.output
    cap = sorted(p for p in (tmp_path / "caps").iterdir() if p.is_dir())[0]
    v = next(v for v in read_json(cap / "capture.json")["views"] if v["id"] == "p0_tele")
    assert v["prior_intrinsics"]["params"][0] == pytest.approx(
        f, rel=0.03
    )  # the 35 mm focal is an integer


def test_a_frames_unknown_mask_becomes_its_views(raw, tmp_path):
    """``<ts>_unknown.png`` beside a frame: copied as the view's ``masks/<view>.png`` and named
    as its ``unknown_mask``; the other views have none."""
    r = copy_raw(raw[0], tmp_path)
    j = first(r, "p2", "wide", ".jpg")
    h, w = cv2.imread(str(j)).shape[:2]
    m = np.zeros((h, w), np.uint8)
    m[: h // 2] = 255
    src = j.with_name(j.stem + "_unknown.png")
    cv2.imwrite(str(src), m)
    res = cli("import", r, "-o", tmp_path / "caps")
    assert res.exit_code == 0, res.output
    caps = sorted(p for p in (tmp_path / "caps").iterdir() if p.is_dir())
    views = {v["id"]: v for v in read_json(caps[0] / "capture.json")["views"]}
    assert views["p2_wide"]["unknown_mask"] == "masks/p2_wide.png"
    assert (caps[0] / "masks/p2_wide.png").read_bytes() == src.read_bytes()
    assert all("unknown_mask" not in v for k, v in views.items() if k != "p2_wide")
    assert all("unknown_mask" not in v for v in read_json(caps[1] / "capture.json")["views"])
    cap, problems = check_capture(caps[0])
    assert cap.view("p2_wide").unknown_mask is not None and not problems, problems


def test_unknown_masks_go_through_the_phones_layout_unchanged(tmp_path):
    """`simulate --layout phones --unknown-masks`: each frame's <ts>_unknown.png; imported, the
    views' masks are the direct capture's, byte for byte."""
    kw = dict(realism="mirror,transparent", unknown_masks=("transparent", "mirror"))
    r, _ = phones.run(tmp_path / "ph", 1, 6, "tiny", sync_jitter_ms=0.2, **kw)
    (direct,) = simulate.run(tmp_path / "d", count=1, seed=6, preset="tiny", progress=False, **kw)
    assert len(list(r.glob("*/*/*_unknown.png"))) == 10
    res = cli("import", r, "-o", tmp_path / "caps")
    assert res.exit_code == 0, res.output
    (imp,) = [p for p in (tmp_path / "caps").iterdir() if p.is_dir()]
    dv = {v["id"]: v for v in read_json(direct / "capture.json")["views"]}
    for v in read_json(imp / "capture.json")["views"]:
        got = (imp / v["unknown_mask"]).read_bytes()
        assert got == (direct / dv[v["id"]]["unknown_mask"]).read_bytes(), v["id"]
