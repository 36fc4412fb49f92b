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


def _with_mask(cap, view: str, mask: np.ndarray, rel: str = "masks/unknown.png") -> None:
    """Name ``rel`` (written from ``mask``) as ``view``'s unknown mask in the manifest."""
    (cap / rel).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(cap / rel), mask)
    doc = json.loads((cap / "capture.json").read_text())
    next(v for v in doc["views"] if v["id"] == view)["unknown_mask"] = rel
    (cap / "capture.json").write_text(json.dumps(doc))


def test_unknown_masks_are_checked(tiny_copy):
    """A view's unknown mask: read, and each way it can be wrong named with its file (a
    three-channel, a wrong-sized, a missing one, one outside the capture; one covering the
    whole view is a warning)."""
    from rigdata.io.capture import load_capture

    m = np.zeros((120, 160), np.uint8)
    m[:, :40] = 255
    _with_mask(tiny_copy, "p0_wide", m)
    rep = validate(tiny_copy)
    assert rep.ok, rep.problems
    assert load_capture(tiny_copy).view("p0_wide").unknown_mask == tiny_copy / "masks/unknown.png"
    assert load_capture(tiny_copy).view("p1_wide").unknown_mask is None
    bad = {
        "three channels": (np.zeros((120, 160, 3), np.uint8), "single-channel"),
        "wrong size": (np.zeros((60, 80), np.uint8), "80x60"),
        "16-bit": (np.zeros((120, 160), np.uint16), "must be 8-bit"),
    }
    for what, (img, want) in bad.items():
        _with_mask(tiny_copy, "p0_wide", img)
        errs = [e for e in validate(tiny_copy).errors if e.path.endswith("unknown.png")]
        assert errs and want in errs[0].message, (what, errs)
    _with_mask(tiny_copy, "p0_wide", np.full((120, 160), 255, np.uint8))
    rep = validate(tiny_copy)
    assert rep.ok and any("covers every pixel" in w.message for w in rep.problems)
    (tiny_copy / "masks/unknown.png").unlink()
    assert any("declared but missing" in e.message for e in validate(tiny_copy).errors)
    outside = tiny_copy.parent / "outside.png"  # a link out of the capture ('..' is a schema error)
    cv2.imwrite(str(outside), m)
    (tiny_copy / "masks/unknown.png").symlink_to(outside)
    rep = validate(tiny_copy)
    assert any("outside the capture" in e.message for e in rep.errors), rep.errors
    r = _cli(tiny_copy)
    assert r.exit_code == 2 and "Traceback" not in r.output
