from __future__ import annotations

import numpy as np
import pytest

from rigdata.errors import InputError
from rigdata.io.images import read_exr, read_png, write_exr, write_png


def test_png_roundtrip(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (5, 7, 3), dtype=np.uint8)
    g16 = np.random.default_rng(1).integers(0, 65535, (5, 7), dtype=np.uint16)
    write_png(tmp_path / "a.png", rgb)
    write_png(tmp_path / "b.png", g16)
    assert np.array_equal(read_png(tmp_path / "a.png"), rgb)
    assert np.array_equal(read_png(tmp_path / "b.png"), g16)


def test_exr_roundtrip_and_determinism(tmp_path):
    d = np.random.default_rng(0).random((6, 9)).astype(np.float32)
    w = np.random.default_rng(1).random((6, 9, 2)).astype(np.float32)
    write_exr(tmp_path / "d.exr", d)
    write_exr(tmp_path / "d2.exr", d)
    write_exr(tmp_path / "w.exr", w)
    assert np.array_equal(read_exr(tmp_path / "d.exr"), d)
    assert np.array_equal(read_exr(tmp_path / "w.exr"), w)
    assert (tmp_path / "d.exr").read_bytes() == (tmp_path / "d2.exr").read_bytes()


def test_corrupt_files_name_the_file(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(b"not a png")
    with pytest.raises(InputError, match="x.png"):
        read_png(p)
    e = tmp_path / "x.exr"
    e.write_bytes(b"garbage")
    with pytest.raises(InputError, match="corrupt EXR"):
        read_exr(e)
    with pytest.raises(InputError, match="file not found"):
        read_png(tmp_path / "missing.png")
