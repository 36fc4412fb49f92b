"""Per-phone image processing (``simulate --realism``): each effect does what it says, the truth and
geometry stay the clean capture's, and the clean capture is unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from rigdata.cli import main
from rigdata.io.images import read_exr, read_png
from rigdata.sim import isp
from rigdata.sim import simulate as sim


def test_parse_realism():
    assert isp.parse_realism(None) == () and isp.parse_realism("none") == ()
    assert isp.parse_realism("isp") == isp.EFFECTS
    assert (
        isp.parse_realism("phone")
        == isp.ALL_EFFECTS
        == isp.EFFECTS + ("motion", "specular", "blur", "mirror", "rolling", "transparent")
    )
    assert isp.parse_realism("motion,jpeg") == ("jpeg", "motion")
    assert isp.parse_realism("jpeg, white_balance") == ("white_balance", "jpeg")
    with pytest.raises(ValueError, match="unknown realism effect 'glare'"):
        isp.parse_realism("tone,glare")


def _apply(lin, effects, role="wide", **kw):
    p = isp.PhoneISP(
        wb=(1.2, 1.0, 0.8),
        exposure=2.0,
        contrast=1.3,
        sharpen=1.0,
        jpeg_quality=80,
        vignette={"wide": 0.4, "tele": 0.4},
        tele_sigma_px=0.9,
    )
    return isp.apply(lin, role, p, effects, np.ones(3, np.float32), 2.2, lambda x: x).astype(float)


def test_each_effect_does_what_it_says():
    rng = np.random.default_rng(0)
    flat = np.full((60, 80, 3), 0.2, np.float32)
    tex = rng.uniform(0.1, 0.4, (60, 80, 3)).astype(np.float32)
    clean = _apply(flat, ())
    assert np.allclose(clean, np.round(0.2 ** (1 / 2.2) * 255))  # nothing on: gamma only
    # exposure: one stop up doubles the linear signal
    assert np.allclose(_apply(flat, ("exposure",)), np.round(0.4 ** (1 / 2.2) * 255))
    # white balance: R up, B down, G kept
    wb = _apply(flat, ("white_balance",))[0, 0]
    assert wb[0] > clean[0, 0, 0] and wb[2] < clean[0, 0, 2] and wb[1] == clean[0, 0, 1]
    # vignetting: the corners darker than the centre by about v (in linear light)
    v = _apply(flat, ("vignette",))
    assert v[30, 40, 1] == pytest.approx(clean[0, 0, 1], abs=1)
    corner = (v[0, 0, 1] / 255) ** 2.2 / 0.2
    assert corner == pytest.approx(0.6, abs=0.03)
    # tone: more contrast around mid-grey
    t, c = _apply(tex, ("tone",)), _apply(tex, ())
    assert t.std() > 1.1 * c.std()
    # sharpening raises, the tele's softness lowers the high frequencies; softness is the tele's only
    grad = lambda x: np.abs(np.diff(x, axis=1)).mean()
    assert grad(_apply(tex, ("sharpen",))) > 1.3 * grad(c)
    assert grad(_apply(tex, ("tele_soft",), role="tele")) < 0.7 * grad(c)
    assert np.array_equal(_apply(tex, ("tele_soft",), role="wide"), c)
    # JPEG: a lossy round trip, close to the input on an image with image-like (smooth) content
    import cv2

    smooth = cv2.GaussianBlur(tex, (0, 0), 2.0)
    j, cs = _apply(smooth, ("jpeg",)), _apply(smooth, ())
    assert 0 < np.abs(j - cs).mean() < 3


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("isp")
    clean = sim.run(out / "clean", count=1, seed=4, preset="tiny", progress=False)[0]
    real = sim.run(out / "real", count=1, seed=4, preset="tiny", progress=False, realism="isp")[0]
    only = sim.run(out / "jpeg", count=1, seed=4, preset="tiny", progress=False, realism="jpeg")[0]
    return clean, real, only


def test_a_realistic_capture_keeps_the_clean_truth(pair):
    clean, real, only = pair
    assert real.name == "sim-tiny-real-s4-0000"
    man = json.loads((real / "capture.json").read_text())
    assert man["metadata"]["realism"] == list(isp.EFFECTS)
    assert "realism" not in json.loads((clean / "capture.json").read_text())["metadata"]
    for v in ("p0_wide", "p2_tele"):
        assert np.array_equal(
            read_exr(clean / f"truth/depth/{v}.exr"), read_exr(real / f"truth/depth/{v}.exr")
        )
        a, b = read_png(clean / f"images/{v}.png"), read_png(real / f"images/{v}.png")
        assert a.shape == b.shape and np.abs(a.astype(int) - b).mean() > 3
    # the dual-pixel halves are raw sensor data: no ISP
    assert np.array_equal(read_png(clean / "dp/p0_wide_a.png"), read_png(real / "dp/p0_wide_a.png"))
    # every phone's parameters are recorded; switching effects never redraws them
    o_real = json.loads((real / "truth/optics.json").read_text())
    o_only = json.loads((only / "truth/optics.json").read_text())
    assert set(o_real["isp"]) == {"p0", "p1", "p2", "p3", "p4"} and o_real["isp"] == o_only["isp"]
    assert o_real["views"]["p0_wide"]["realism"] == list(isp.EFFECTS)
    # the phones differ from each other
    assert len({tuple(p["wb"]) for p in o_real["isp"].values()}) == 5


def test_the_cli_names_an_unknown_effect(tmp_path):
    r = CliRunner().invoke(
        main, ["simulate", str(tmp_path / "o"), "-p", "tiny", "--realism", "glare"]
    )
    assert r.exit_code == 2 and "unknown realism effect 'glare'" in r.output
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_bench_gt_refuses_an_unknown_effect_before_any_work(tmp_path):
    r = CliRunner().invoke(
        main,
        [
            "-q",
            "bench",
            "gt",
            "--out",
            str(tmp_path / "b"),
            "-p",
            "tiny",
            "--seeds",
            "1",
            "--realism",
            "glare",
        ],
    )
    assert r.exit_code == 2 and "glare" in r.output and not (tmp_path / "b").exists()


def test_bench_gt_renders_the_same_seed_with_the_effects(tmp_path):
    from rigdata.bench.gt import simulate_once

    clean = simulate_once(tmp_path, "tiny", 3, "noise")
    real = simulate_once(tmp_path, "tiny", 3, "noise", realism="jpeg,tone")
    assert clean.parent != real.parent and "real-tone+jpeg" in real.parent.name
    assert json.loads((real / "capture.json").read_text())["metadata"]["realism"] == [
        "tone",
        "jpeg",
    ]
    assert simulate_once(tmp_path, "tiny", 3, "noise", realism="tone,jpeg") == real  # reused
