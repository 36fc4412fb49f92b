"""`rigdata validate` catches each class of bad input, lists them all, never a traceback."""

from __future__ import annotations

import json

import cv2
import numpy as np
from click.testing import CliRunner

from rigdata.cli import main
from rigdata.io.capture import validate


def _cli(*args):
    return CliRunner().invoke(main, ["-q", "validate", *map(str, args)])


def test_valid_capture_exits_0(tiny_capture):
    rep = validate(tiny_capture)
    assert rep.ok and not rep.errors
    r = _cli(tiny_capture)
    assert r.exit_code == 0, r.output
    assert "ok:" in r.output


def test_missing_file(tiny_copy):
    (tiny_copy / "images/p3_tele.png").unlink()
    rep = validate(tiny_copy)
    assert not rep.ok
    assert any("p3_tele.png" in p.path and "not found" in p.message for p in rep.errors)
    r = _cli(tiny_copy)
    assert r.exit_code == 2 and "p3_tele.png" in r.output and "Traceback" not in r.output


def test_missing_dual_pixel_half(tiny_copy):
    (tiny_copy / "dp/p1_wide_b.png").unlink()
    rep = validate(tiny_copy)
    assert any(
        "p1_wide_b.png" in p.path and "declared but missing" in p.message for p in rep.errors
    )


def test_corrupt_png(tiny_copy):
    p = tiny_copy / "images/p0_wide.png"
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])  # truncated
    rep = validate(tiny_copy)
    assert any(e.path.endswith("p0_wide.png") and "corrupt" in e.message for e in rep.errors)


def test_wrong_image_size(tiny_copy):
    p = tiny_copy / "images/p4_wide.png"
    img = cv2.imread(str(p))
    cv2.imwrite(str(p), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))
    rep = validate(tiny_copy)
    msgs = [e.message for e in rep.errors if e.path.endswith("p4_wide.png")]
    assert msgs and "80x60" in msgs[0] and "160x120" in msgs[0]


def test_wrong_bit_depth_of_dual_pixels(tiny_copy):
    p = tiny_copy / "dp/p2_wide_a.png"
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), (img // 256).astype(np.uint8))
    rep = validate(tiny_copy)
    assert any(e.path.endswith("p2_wide_a.png") and "16-bit" in e.message for e in rep.errors)


def test_bad_json(tiny_copy):
    (tiny_copy / "capture.json").write_text('{"schema_version": "1.0", "views": [')
    rep = validate(tiny_copy)
    assert not rep.ok and "invalid JSON" in rep.errors[0].message
    r = _cli(tiny_copy)
    assert r.exit_code == 2 and "capture.json" in r.output and "Traceback" not in r.output


def test_schema_violations_are_all_listed(tiny_copy):
    m = json.loads((tiny_copy / "capture.json").read_text())
    m["views"][0]["camera"] = "fisheye"
    m["views"][3]["width"] = -4
    del m["metadata"]
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    rep = validate(tiny_copy)
    where = " ".join(p.message for p in rep.errors)
    assert "views/0/camera" in where and "views/3/width" in where and "metadata" in where
    assert len(rep.errors) >= 3


def test_several_problems_reported_together(tiny_copy):
    (tiny_copy / "images/p0_tele.png").unlink()
    (tiny_copy / "dp/p4_wide_a.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    m = json.loads((tiny_copy / "capture.json").read_text())
    m["views"][1]["phone"] = "p9"
    (tiny_copy / "capture.json").write_text(json.dumps(m))
    rep = validate(tiny_copy)
    paths = " ".join(f"{p.path} {p.message}" for p in rep.errors)
    assert "p0_tele.png" in paths and "p4_wide_a.png" in paths and "'p9'" in paths


def test_not_a_directory(tmp_path):
    r = _cli(tmp_path / "nothing")
    assert r.exit_code == 2 and "not a directory" in r.output
