"""``simulate --realism motion``: a moving object and unsynchronised triggers. The truth stays
exact per view, the masks mark what moved, and without motion nothing changes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from rigdata.io.images import read_exr, read_png
from rigdata.sim import motion
from rigdata.sim import simulate as sim
from rigdata.sim.scene import box


@pytest.fixture(scope="module")
def caps(tmp_path_factory):
    out = tmp_path_factory.mktemp("motion")
    kw = dict(count=1, seed=5, preset="tiny", progress=False)
    clean = sim.run(out / "clean", **kw)[0]
    still = sim.run(out / "still", realism="motion", trigger_ms=0, **kw)[0]
    moving = sim.run(out / "moving", realism="motion", trigger_ms=10, **kw)[0]
    return clean, still, moving


def test_scene_at_moves_only_the_moving_object():
    from rigdata.sim.scene import Scene

    objs = [
        box([0, 0, 2], [0.2, 0.2, 0.2], 0.0, 0.05, 0, "box0"),
        box([1, 0, 4], [0.2, 0.2, 0.2], 0.0, 0.05, 0, "box1"),
    ]
    scene = Scene(objects=objs, atlas=np.zeros((1, 8, 8, 3), np.float32))
    plan = motion.MotionPlan("box1", (1.0, 0.0, 0.0), {"p0": 0.01})
    moved = motion.scene_at(scene, plan, 0.01)
    np.testing.assert_array_equal(moved.objects[0].vertices, objs[0].vertices)
    np.testing.assert_allclose(
        moved.objects[1].vertices - objs[1].vertices, [[0.01, 0, 0]] * len(objs[1].vertices)
    )
    np.testing.assert_allclose(plan.displacement_m("p0"), [0.01, 0, 0])
    # the draw is seeded, prefers near objects and gives every phone an offset within the bound
    a = motion.draw(np.random.default_rng(1), scene, ["p0", "p1"], 3.0)
    assert a == motion.draw(np.random.default_rng(1), scene, ["p0", "p1"], 3.0)
    assert a.object_name in ("box0", "box1")
    assert all(abs(t) <= 0.003 for t in a.trigger_offset_s.values())
    assert 0.2 <= np.linalg.norm(a.velocity_mps) <= 2.0


def test_without_an_offset_the_images_and_truth_are_the_clean_captures(caps):
    clean, still, _ = caps
    seen = 0
    for v in json.loads((clean / "truth/calibration.json").read_text())["views"]:
        assert np.array_equal(
            read_png(clean / f"images/{v}.png"), read_png(still / f"images/{v}.png")
        )
        z = read_exr(clean / f"truth/depth/{v}.exr")
        assert np.array_equal(z, read_exr(still / f"truth/depth/{v}.exr"))
        # the mask is the object where it stands: pixels with truth, a part of the view
        mask = read_png(still / f"truth/masks/moving_{v}.png") > 0
        assert (z[mask] > 0).all() and mask.mean() < 0.9
        seen += bool(mask.any())
    assert seen >= 2


def test_a_moving_object_changes_each_view_only_where_its_mask_says(caps):
    clean, _, moving = caps
    optics = json.loads((moving / "truth/optics.json").read_text())
    plan = optics["motion"]
    assert set(plan["trigger_offset_ms"]) == {"p0", "p1", "p2", "p3", "p4"}
    assert all(abs(t) <= 10 for t in plan["trigger_offset_ms"].values())
    assert json.loads((moving / "capture.json").read_text())["metadata"]["realism"] == ["motion"]
    changed_views = 0
    for v in json.loads((moving / "truth/calibration.json").read_text())["views"]:
        mask = read_png(moving / f"truth/masks/moving_{v}.png") > 0
        near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        za, zb = read_exr(clean / f"truth/depth/{v}.exr"), read_exr(moving / f"truth/depth/{v}.exr")
        ia = read_png(clean / f"images/{v}.png").astype(int)
        ib = read_png(moving / f"images/{v}.png").astype(int)
        dz = za != zb
        di = np.abs(ia - ib).max(-1) > 0
        assert not (dz & ~mask).any(), v  # the truth changed only on the mask
        assert not (di & ~near).any(), v  # the image too (a pixel's rays may straddle its edge)
        assert optics["views"][v]["trigger_offset_ms"] == plan["trigger_offset_ms"][v[:2]]
        changed_views += bool(dz.any())
    assert changed_views >= 2  # the object moved where it is seen


def test_bench_gt_reports_the_moving_pixels(tmp_path):
    from rigdata.bench.gt import bench_gt

    res = bench_gt(
        tmp_path / "b",
        (5,),
        "tiny",
        None,
        "truth",
        1,
        "noise",
        ("mvs.num_planes=32", "mvs.width=0", "mvs.height=0", "rectify.width=0", "rectify.height=0"),
        echo=lambda m: None,
        realism="motion",
        trigger_ms=10,
    )
    m = res["mean"]
    assert res["trigger_ms"] == 10 and res["realism"] == ["motion"]
    assert m["mask_moving_all_pixels"] > 0
    assert 0 <= m["mask_moving_all_coverage"] <= 1
    assert 0 <= m["mask_moving_right_coverage"] <= 1
    # the occlusion masks' precision/recall curve: recall falls as the threshold rises
    r = [m[f"occlusion_recall_at_{t:g}"] for t in (0.1, 0.25, 0.5, 0.75, 0.9)]
    assert all(a >= b for a, b in zip(r, r[1:]))


def test_glossy_surfaces_change_colour_not_depth(tmp_path):
    """--realism specular: the truth is the clean capture's, the images differ on the glossy
    objects only, and the masks mark where the highlight is visible."""
    from rigdata.sim import materials

    kw = dict(count=1, seed=5, preset="tiny", progress=False)
    clean = sim.run(tmp_path / "clean", **kw)[0]
    gl = sim.run(tmp_path / "gloss", realism="specular", **kw)[0]
    optics = json.loads((gl / "truth/optics.json").read_text())
    assert optics["specular"] and all(
        0.3 <= g["weight"] <= 1 and 5 <= g["shininess"] <= 100 for g in optics["specular"].values()
    )
    lit = 0
    for v in json.loads((clean / "truth/calibration.json").read_text())["views"]:
        assert np.array_equal(
            read_exr(clean / f"truth/depth/{v}.exr"), read_exr(gl / f"truth/depth/{v}.exr")
        )
        mask = read_png(gl / f"truth/masks/specular_{v}.png") > 0
        diff = np.abs(
            read_png(clean / f"images/{v}.png").astype(int) - read_png(gl / f"images/{v}.png")
        ).max(-1)
        # a highlight only brightens: where the mask is set the image is brighter
        assert (diff[mask] > 0).mean() > 0.9 if mask.any() else True
        lit += int(mask.sum())
    assert lit > 0
    # the lobe itself: a sphere facing the light's mirror direction shows it, a matte one not
    from rigdata.sim.scene import Scene, sphere

    s = sphere([0, 0, 2], 0.3, 0.05, 0, "sphere0")
    atlas = np.full((1, 8, 8, 3), 0.5, np.float32)
    d = np.array([[0.0, 0.0, 1.0]])
    for ks, want in ((0.0, 0.0), (0.8, materials.MASK_RADIANCE)):
        sc = materials.glossy_scene(
            Scene(objects=[s], atlas=atlas, light_dir=np.array([0, 0, -1.0])),
            {"sphere0": (ks, 20.0)} if ks else {},
        )
        h = np.zeros(1, np.float32)
        sc.trace(np.zeros((1, 3)), d, specular_out=h)
        assert (h[0] > want) if ks else h[0] == 0


def test_motion_blur_mixes_the_exposure_only_where_the_object_passed(caps, tmp_path):
    """--realism motion,blur: each phone's exposure time, the blurred mask, truth at the middle
    of the exposure; a pixel the object never reaches renders as in the clean capture."""
    from rigdata.errors import InputError

    clean, _, _ = caps
    blur = sim.run(
        tmp_path,
        count=1,
        seed=5,
        preset="tiny",
        progress=False,
        realism="motion,blur",
        trigger_ms=0,
    )[0]
    optics = json.loads((blur / "truth/optics.json").read_text())
    exp = optics["motion"]["exposure_time_ms"]
    assert set(exp) == {"p0", "p1", "p2", "p3", "p4"}
    assert all(motion.EXPOSURE_MS[0] <= t <= motion.EXPOSURE_MS[1] for t in exp.values())
    blurred_views = 0
    for v in json.loads((clean / "truth/calibration.json").read_text())["views"]:
        b = read_png(blur / f"truth/masks/blurred_{v}.png") > 0
        m = read_png(blur / f"truth/masks/moving_{v}.png") > 0
        assert not (b & ~m).any()  # what the exposure touched is part of what moved
        near = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        ia = read_png(clean / f"images/{v}.png").astype(int)
        ib = read_png(blur / f"images/{v}.png").astype(int)
        assert not ((np.abs(ia - ib).max(-1) > 0) & ~near).any(), v
        za, zb = read_exr(clean / f"truth/depth/{v}.exr"), read_exr(blur / f"truth/depth/{v}.exr")
        assert not ((za != zb) & ~m).any(), v
        samples = optics["views"][v]["blur_samples"]
        assert samples == (motion.BLUR_SAMPLES if b.any() else 1)
        blurred_views += samples > 1
    assert blurred_views >= 2
    assert motion.subframe_times(0.002, 0.01, 5)[2] == pytest.approx(0.007)  # the truth's instant
    with pytest.raises(InputError, match="needs motion"):
        sim.run(tmp_path / "x", count=1, seed=5, preset="tiny", progress=False, realism="blur")


def test_a_mirror_shows_what_it_reflects_and_keeps_its_surface_depth(tmp_path):
    """--realism mirror: one object reflects the scene; the truth is the clean capture's, the
    images differ only on (and at the edge of) the mirror's mask."""
    from rigdata.sim import materials
    from rigdata.sim.scene import Scene, box, sphere

    kw = dict(count=1, seed=5, preset="tiny", progress=False)
    clean = sim.run(tmp_path / "clean", **kw)[0]
    mi = sim.run(tmp_path / "mirror", realism="mirror", **kw)[0]
    m = json.loads((mi / "truth/optics.json").read_text())["mirror"]
    assert m["object"].startswith(("box", "sphere"))
    assert materials.MIRROR_REFLECTANCE[0] <= m["reflectance"] <= materials.MIRROR_REFLECTANCE[1]
    seen = 0
    for v in json.loads((clean / "truth/calibration.json").read_text())["views"]:
        za, zb = read_exr(clean / f"truth/depth/{v}.exr"), read_exr(mi / f"truth/depth/{v}.exr")
        assert np.array_equal(za, zb)
        mask = read_png(mi / f"truth/masks/mirror_{v}.png") > 0
        near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        diff = np.abs(
            read_png(clean / f"images/{v}.png").astype(int) - read_png(mi / f"images/{v}.png")
        ).max(-1)
        assert not ((diff > 0) & ~near).any(), v
        seen += int(mask.sum())
    assert seen > 0
    # the reflection itself: a mirror facing the camera shows the object behind the camera
    atlas = np.stack([np.full((8, 8, 3), 0.2, np.float32), np.full((8, 8, 3), 0.9, np.float32)])
    wall = box([0, 0, 2], [2.0, 2.0, 0.1], 0.0, 0.05, 0, "box0")  # dark, in front
    behind = sphere([0, 0, -3], 1.0, 0.05, 1, "sphere1")  # bright, behind the camera
    d = np.array([[0.0, 0.0, 1.0]])
    for refl in (0.0, 0.9):
        sc = Scene(objects=[wall, behind], atlas=atlas, light_dir=np.array([0, 0, -1.0]))
        if refl:
            sc = materials.mirror_scene(sc, "box0", refl)
        t, rgb = sc.trace(np.zeros((1, 3)), d)
        assert t[0] == pytest.approx(1.95, abs=1e-3)  # the surface's depth either way
        assert rgb[0, 0] > 0.5 if refl else rgb[0, 0] < 0.3


def test_glass_shows_what_is_behind_it_and_keeps_its_surface_depth(tmp_path):
    """--realism transparent: one object (not the mirror) is thin glass; the truth is the clean
    capture's, the images differ only on (and at the edge of) the glass's mask."""
    from rigdata.sim import materials
    from rigdata.sim.scene import Scene, box, sphere

    kw = dict(count=1, seed=5, preset="tiny", progress=False)
    clean = sim.run(tmp_path / "clean", **kw)[0]
    gl = sim.run(tmp_path / "glass", realism="transparent", **kw)[0]
    g = json.loads((gl / "truth/optics.json").read_text())["transparent"]
    assert g["object"].startswith(("box", "sphere"))
    assert materials.TRANSPARENCY[0] <= g["transparency"] <= materials.TRANSPARENCY[1]
    seen = 0
    for v in json.loads((clean / "truth/calibration.json").read_text())["views"]:
        za, zb = read_exr(clean / f"truth/depth/{v}.exr"), read_exr(gl / f"truth/depth/{v}.exr")
        assert np.array_equal(za, zb)
        mask = read_png(gl / f"truth/masks/transparent_{v}.png") > 0
        near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        diff = np.abs(
            read_png(clean / f"images/{v}.png").astype(int) - read_png(gl / f"images/{v}.png")
        ).max(-1)
        assert not ((diff > 0) & ~near).any(), v
        seen += int(mask.sum())
    assert seen > 0
    # both on: the glass is never the mirror
    both = sim.run(tmp_path / "both", realism="mirror,transparent", **kw)[0]
    o = json.loads((both / "truth/optics.json").read_text())
    assert o["mirror"]["object"] != o["transparent"]["object"]
    # the glass itself: a dark glass box in front of a bright sphere lets the sphere through,
    # through both of its faces, and keeps its own depth
    atlas = np.stack([np.full((8, 8, 3), 0.2, np.float32), np.full((8, 8, 3), 0.9, np.float32)])
    pane = box([0, 0, 2], [2.0, 2.0, 0.1], 0.0, 0.05, 0, "box0")
    behind = sphere([0, 0, 5], 1.0, 0.05, 1, "sphere1")
    d = np.array([[0.0, 0.0, 1.0]])
    out = {}
    for tau in (0.0, 0.8):
        sc = Scene(objects=[pane, behind], atlas=atlas, light_dir=np.array([0, 0, -1.0]))
        if tau:
            sc = materials.transparent_scene(sc, "box0", tau)
        t, rgb = sc.trace(np.zeros((1, 3)), d)
        assert t[0] == pytest.approx(1.95, abs=1e-3)  # the glass's depth either way
        out[tau] = rgb[0, 0]
    # two faces of transparency 0.8: 0.64 of the sphere's radiance comes through
    assert out[0.0] < 0.3 and out[0.8] == pytest.approx(0.2 * 0.36 + 0.9 * 0.64, abs=0.05)
