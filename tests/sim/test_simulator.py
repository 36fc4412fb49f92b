"""The simulator must be right: every later stage is measured against its truth."""

from __future__ import annotations

import filecmp
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigdata.geometry.camera import PinholeCamera, Pose
from rigdata.io.images import read_exr, read_png
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.sim import simulate as sim
from rigdata.sim.render import half_aperture_samples, render_pinhole, render_thin_lens
from rigdata.sim.scene import Scene, quad
from rigdata.sim.textures import TextureKind, make_atlas


def _calib(cap: Path):
    doc = read_json(cap / "truth/calibration.json")
    return {
        v: (PinholeCamera.from_json(d["intrinsics"]), Pose.from_json(d["cam_from_world"]))
        for v, d in doc["views"].items()
    }


@pytest.mark.parametrize(
    "src,dst", [("p2_wide", "p0_wide"), ("p2_wide", "p2_tele"), ("p1_tele", "p3_wide")]
)
def test_truth_depth_reprojects_consistently(small_capture, src, dst):
    """Truth depth of one view, re-projected into another, agrees with that view's truth
    wherever the point is visible there, and never lies in front of what that view sees."""
    cams = _calib(small_capture)
    (ka, pa), (kb, pb) = cams[src], cams[dst]
    da = read_exr(small_capture / f"truth/depth/{src}.exr")
    db = read_exr(small_capture / f"truth/depth/{dst}.exr")
    X = ka.unproject(ka.pixel_grid(), da)[da > 0]
    Xw = pa.inverse().apply(X)
    uv, z = kb.project(pb.apply(Xw))
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (z > 0) & (u >= 0) & (v >= 0) & (u < kb.width) & (v < kb.height)
    assert inside.mean() > 0.15, "views should overlap (a tele sees about a quarter of a wide)"
    z, zb = z[inside], db[v[inside], u[inside]]
    rel = (z - zb) / zb
    visible = np.abs(rel) < 0.005
    # most in-view points are visible and agree exactly (up to pixel rounding)
    assert visible.mean() > 0.6, f"only {visible.mean():.2%} agree"
    assert np.median(np.abs(rel[visible])) < 1e-3
    # a point can be hidden (behind), never in front of the surface the other view sees,
    # except within a pixel of depth edges
    in_front = rel < -0.02
    assert in_front.mean() < 0.02, (
        f"{in_front.mean():.2%} of points lie in front of the visible surface"
    )


def test_dual_pixel_sum_is_the_wide_image(tiny_capture):
    """a + b equals the (defocused) wide image, up to noise and quantisation."""
    man = read_json(tiny_capture / "capture.json")
    optics = read_json(tiny_capture / "truth/optics.json")
    for v in (v for v in man["views"] if "dual_pixel" in v):
        o = optics["views"][v["id"]]
        dp = v["dual_pixel"]
        a = read_png(tiny_capture / dp["a"]).astype(np.float64)
        b = read_png(tiny_capture / dp["b"]).astype(np.float64)
        assert a.dtype == np.float64 and a.shape == (dp["height"], dp["width"])
        s = int(dp["to_image"]["scale"][0])
        x0 = int(round(dp["to_image"]["offset"][0] - (s - 1) / 2))
        y0 = int(round(dp["to_image"]["offset"][1] - (s - 1) / 2))
        g = read_png(tiny_capture / v["image"])[..., 1].astype(np.float64) / 255
        lin = g ** optics["gamma"] / (o["exposure"] * o["white_balance"][1])
        lin = lin[y0 : y0 + dp["height"] * s, x0 : x0 + dp["width"] * s]
        lin = lin.reshape(dp["height"], s, dp["width"], s).mean(axis=(1, 3))
        dpsum = (a + b) / optics["dp_full_scale"] / (o["dp_gain"] * o["exposure"])
        ok = lin > 0.05
        rel = np.abs(dpsum[ok] - lin[ok]) / lin[ok]
        assert np.median(rel) < 0.03, (
            f"{v['id']}: median |a+b - wide| / wide = {np.median(rel):.3f}"
        )
        assert np.corrcoef(dpsum[ok], lin[ok])[0, 1] > 0.98
        # the halves really differ (they are not two copies of one image)
        assert np.abs(a - b).mean() > 0


def _dp_shift(a: np.ndarray, b: np.ndarray) -> float:
    """Vertical shift of b relative to a (pixels), by phase correlation."""
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64), win)
    return dy


def test_dual_pixel_disparity_changes_sign_at_focus():
    """Points nearer than the focus distance shift one way between a and b, farther ones
    the other way, and in-focus points do not shift (paper section 3)."""
    rng = np.random.default_rng(0)
    atlas = make_atlas([TextureKind.NOISE], 256, rng)
    cam = PinholeCamera(240, 240, 600.0, 600.0, 119.5, 119.5)
    focus, aperture = 1.0, 0.006
    shifts = {}
    for z in (0.4, 1.0, 6.0):
        w = z * 0.6
        scene = Scene(
            [quad([-w, -w, z], [2 * w, 0, 0], [0, 2 * w, 0], texel_m=w / 3, tile=0, name="plane")],
            atlas,
        )
        r = render_thin_lens(
            scene, cam, Pose.identity(), aperture, focus, 8, "y", np.random.default_rng(1)
        )
        shifts[z] = _dp_shift(r.a[..., 1], r.b[..., 1])
    # thin lens: the two half-aperture centroids are 8r/(3 pi) apart, r = aperture/2
    expect = {z: 600 * aperture * (8 / (3 * np.pi)) / 2 * (1 / z - 1 / focus) for z in shifts}
    assert abs(shifts[1.0]) < 0.1
    assert np.sign(shifts[0.4]) == -np.sign(shifts[6.0]) != 0
    for z in (0.4, 6.0):
        assert abs(abs(shifts[z]) - abs(expect[z])) < 0.35 * abs(expect[z]), (
            z,
            shifts[z],
            expect[z],
        )


@pytest.mark.parametrize("n", [2, 3, 4, 5, 8])
def test_aperture_samples_are_centred(n):
    a, b = half_aperture_samples(n, 1.5e-3, "y")
    assert a.shape == b.shape == (n, 2)
    assert np.all(a[:, 1] < 0) and np.all(b[:, 1] > 0)  # halves split along y
    assert np.all(np.hypot(a[:, 0], a[:, 1]) <= 1.5e-3)
    assert np.allclose(np.concatenate([a, b]).mean(0), 0, atol=1e-12)


def test_defocused_full_image_is_centred_on_the_lens():
    """a + b of a defocused plane has the pinhole image's centre of projection: an
    off-centre aperture would shift it by f * dx * (1/z - 1/focus), which is a baseline
    error for SfM (it was 0.47 px here with 4 samples a half before the fix)."""
    rng = np.random.default_rng(0)
    atlas = make_atlas([TextureKind.NOISE], 256, rng)
    cam = PinholeCamera(240, 240, 600.0, 600.0, 119.5, 119.5)
    z, focus, aperture = 0.4, 1.0, 0.006
    w = z * 0.6
    scene = Scene(
        [quad([-w, -w, z], [2 * w, 0, 0], [0, 2 * w, 0], texel_m=w / 3, tile=0, name="plane")],
        atlas,
    )
    pin, _ = render_pinhole(scene, cam, Pose.identity(), 8, np.random.default_rng(1))
    for n in (3, 4):
        r = render_thin_lens(
            scene, cam, Pose.identity(), aperture, focus, n, "y", np.random.default_rng(1)
        )
        dx, dy = _centroid_shift(pin[..., 1], r.full[..., 1])
        assert abs(dx) < 0.05 and abs(dy) < 0.05, (n, dx, dy)


def _centroid_shift(ref: np.ndarray, img: np.ndarray) -> tuple[float, float]:
    """Global shift (px) of ``img`` relative to ``ref``: Lucas-Kanade on both images blurred
    enough that a few-point defocus kernel acts by its centroid."""
    a = cv2.GaussianBlur(ref.astype(np.float64), (0, 0), 4.0)
    b = cv2.GaussianBlur(img.astype(np.float64), (0, 0), 4.0)
    a, b = a / a.mean(), b / b.mean()
    gy, gx = np.gradient(a)
    m = (slice(20, -20), slice(20, -20))
    A = np.array(
        [[np.sum(gx[m] ** 2), np.sum(gx[m] * gy[m])], [np.sum(gx[m] * gy[m]), np.sum(gy[m] ** 2)]]
    )
    d = np.linalg.solve(A, [np.sum(gx[m] * (a - b)[m]), np.sum(gy[m] * (a - b)[m])])
    return float(d[0]), float(d[1])


def test_same_seed_is_byte_identical(tmp_path):
    a = sim.run(tmp_path / "a", count=1, seed=11, preset="tiny", progress=False)[0]
    b = sim.run(tmp_path / "b", count=1, seed=11, preset="tiny", progress=False)[0]
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 30
    _, mismatch, errors = filecmp.cmpfiles(a, b, [str(f) for f in files_a], shallow=False)
    assert not mismatch and not errors
    c = sim.run(tmp_path / "c", count=1, seed=12, preset="tiny", progress=False)[0]
    assert (a / "images/p2_wide.png").read_bytes() != (c / "images/p2_wide.png").read_bytes()


def test_outputs_follow_the_contract(tiny_capture):
    man = json.loads((tiny_capture / "capture.json").read_text())
    assert schema_errors(man, "capture") == []
    assert schema_errors(read_json(tiny_capture / "truth/calibration.json"), "calibration") == []
    assert len(man["views"]) == 10
    assert sum("dual_pixel" in v for v in man["views"]) == 5
    for v in man["views"]:
        d = read_exr(tiny_capture / f"truth/depth/{v['id']}.exr")
        assert d.shape == (v["height"], v["width"]) and d.dtype == np.float32 and (d > 0).all()
    optics = read_json(tiny_capture / "truth/optics.json")
    assert 0.3 <= optics["views"]["p2_wide"]["focus_distance_m"] <= 5
    assert (tiny_capture / "truth/preview.png").is_file()


def test_rig_geometry_is_plausible(tiny_capture):
    cams = _calib(tiny_capture)
    centres = {v: p.center for v, (_, p) in cams.items()}
    for ph in ("p0", "p1", "p2", "p3", "p4"):
        b = np.linalg.norm(centres[f"{ph}_wide"] - centres[f"{ph}_tele"])
        assert 0.01 <= b <= 0.02
        ratio = cams[f"{ph}_tele"][0].fx / cams[f"{ph}_wide"][0].fx
        assert 1.8 < ratio < 2.2
    for ph in ("p0", "p1", "p3", "p4"):
        d = np.linalg.norm(centres[f"{ph}_wide"] - centres["p2_wide"])
        assert 0.09 <= d <= 0.17


def test_paper_preset_sizes():
    cfg = sim.PRESETS[sim.Preset.PAPER]
    assert cfg.width >= 1008 and cfg.height >= 756
    assert (cfg.dp_width, cfg.dp_height) == (1250, 1000)


def test_scene_depth_range():
    """Depths span 0.3 m .. >= 50 m across seeds."""
    rng = np.random.default_rng(5)
    from rigdata.sim.scene import random_scene

    sc = random_scene(rng, 64, np.radians(33), 6)
    zs = np.concatenate([o.vertices[:, 2] for o in sc.objects])
    assert zs.min() <= 0.45 and zs.max() >= 50
    kinds = {o.kind for o in sc.objects}
    assert {"cylinder", "plane"} <= kinds


def test_simulate_cli(tmp_path):
    from click.testing import CliRunner

    from rigdata.cli import main

    r = CliRunner().invoke(
        main,
        ["-q", "simulate", str(tmp_path / "o"), "--count", "2", "--seed", "1", "--preset", "tiny"],
    )
    assert r.exit_code == 0, r.output
    dirs = sorted((tmp_path / "o").iterdir())
    assert [d.name for d in dirs] == ["sim-tiny-s1-0000", "sim-tiny-s1-0001"]
    assert not list((tmp_path / "o").glob(".*tmp"))
    r = CliRunner().invoke(main, ["simulate", str(tmp_path / "o"), "--preset", "huge"])
    assert r.exit_code == 2 and "huge" in r.output


def test_natural_textures_render_photographs_and_keep_the_special_surfaces(tmp_path):
    from rigdata.sim import textures as tx

    if not tx.available_photos():
        pytest.skip(f"opencv-doc sample photographs not found in {tx.PHOTO_DIR}")
    nat = sim.run(
        tmp_path / "n", count=1, seed=11, preset="tiny", progress=False, textures="natural"
    )[0]
    noise = sim.run(tmp_path / "p", count=1, seed=11, preset="tiny", progress=False)[0]
    assert nat.name == "sim-tiny-natural-s11-0000" and noise.name == "sim-tiny-s11-0000"
    man = json.loads((nat / "capture.json").read_text())
    assert schema_errors(man, "capture") == [] and man["metadata"]["textures"] == "natural"
    assert "textures" not in json.loads((noise / "capture.json").read_text())["metadata"]
    # the same geometry (same seed): only the textures differ
    for v in ("p2_wide", "p0_tele"):
        assert np.array_equal(
            read_exr(nat / f"truth/depth/{v}.exr"), read_exr(noise / f"truth/depth/{v}.exr")
        )
    assert (nat / "images/p2_wide.png").read_bytes() != (noise / "images/p2_wide.png").read_bytes()
    # a photo tile is a photograph: natural images' gradients are heavy-tailed, unlike smooth noise
    rng = np.random.default_rng(0)
    tile = tx.photo_tile(tx.available_photos()[0], 128, rng)
    assert (
        tile.shape == (128, 128, 3)
        and tile.dtype == np.float32
        and 0 <= tile.min()
        and tile.max() <= 1
    )
    kinds = [tx.TextureKind.PHOTO] * 6 + [tx.TextureKind.CHECKER, tx.TextureKind.FLAT]
    atlas = tx.make_atlas(kinds, 64, np.random.default_rng(1))
    assert (
        atlas.shape == (8, 64, 64, 3) and np.ptp(atlas[-1].reshape(-1, 3), axis=0).max() == 0
    )  # flat stays flat
    assert len({atlas[i].tobytes() for i in range(6)}) == 6  # six different photographs


def test_texture_masks_mark_the_surfaces_of_each_texture_kind(tiny_capture, tmp_path):
    """--texture-masks: truth masks of the repeated, stripe and textureless surfaces, disjoint,
    each a part of the pixels with truth; nothing else of the capture changes."""
    from rigdata.sim.simulate import TEXTURE_MASKS

    cap = sim.run(tmp_path, count=1, seed=7, preset="tiny", progress=False, texture_masks=True)[0]
    for f in tiny_capture.rglob("*"):  # the same seed as the fixture: the same bytes
        if f.is_file():
            assert filecmp.cmp(f, cap / f.relative_to(tiny_capture), shallow=False), f
    seen = dict.fromkeys(TEXTURE_MASKS, 0)
    for v in read_json(cap / "truth/calibration.json")["views"]:
        z = read_exr(cap / f"truth/depth/{v}.exr")
        masks = {k: read_png(cap / f"truth/masks/{k}_{v}.png") > 0 for k in TEXTURE_MASKS}
        total = sum(m.astype(int) for m in masks.values())
        assert total.max() <= 1  # one texture per surface
        for k, m in masks.items():
            assert (z[m] > 0).all()  # a surface, never the sky
            seen[k] += int(m.sum())
    assert all(n > 0 for n in seen.values()), seen


def test_unknown_masks_are_the_union_of_the_named_truth_masks(tmp_path):
    """--unknown-masks transparent,mirror: each view's masks/unknown_<view>.png is the union of
    its glass and mirror truth masks, named in the manifest (which validates); the images and
    the truth are those of the same seed without it; a kind whose effect is off is refused."""
    from rigdata.errors import InputError
    from rigdata.io.capture import validate

    kw = dict(count=1, seed=11, preset="tiny", progress=False, realism="mirror,transparent")
    plain = sim.run(tmp_path / "a", **kw)[0]
    cap = sim.run(tmp_path / "b", unknown_masks=("transparent", "mirror"), **kw)[0]
    assert validate(cap).ok
    for f in plain.rglob("*"):
        if f.is_file() and f.name != "capture.json":
            assert filecmp.cmp(f, cap / f.relative_to(plain), shallow=False), f
    doc = read_json(cap / "capture.json")
    marked = 0
    for v in doc["views"]:
        assert v["unknown_mask"] == f"masks/unknown_{v['id']}.png"
        want = (read_png(cap / f"truth/masks/transparent_{v['id']}.png") > 0) | (
            read_png(cap / f"truth/masks/mirror_{v['id']}.png") > 0
        )
        got = read_png(cap / v["unknown_mask"]) > 0
        assert np.array_equal(got, want)
        marked += int(got.sum())
    assert marked > 0
    with pytest.raises(InputError, match="needs --realism with motion"):
        sim.run(tmp_path / "c", unknown_masks=("moving",), **kw)
    with pytest.raises(InputError, match="unknown mask kind 'glass'"):
        sim.run(tmp_path / "c", unknown_masks=("glass",), **kw)
