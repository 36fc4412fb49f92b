"""``rigdata simulate``: synthetic rig captures with exact truth.

A capture directory is written exactly as a rig would write it
(``capture.json``, ``images/``, ``dp/``) plus ``truth/`` (never read by the
pipeline): per-view z-depth EXR, ``calibration.json`` (the schema the SfM
stage writes), ``optics.json`` (focus distance, aperture, radiometry) and
``preview.png``.

Sizes are written ``width x height`` (pixels) everywhere in this module.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import shutil
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rigdata.errors import InputError
from rigdata.geometry.camera import LensCamera
from rigdata.io.atomic import clean_leftovers, tmp_path
from rigdata.io.capture import MANIFEST
from rigdata.io.images import read_png, write_exr, write_png
from rigdata.io.jsonio import write_json
from rigdata.io.layout import TruthLayout
from rigdata.io.ownership import check_removable, replace_owned_dir
from rigdata.sim import isp, materials, motion, shutter
from rigdata.sim.preview import capture_preview
from rigdata.sim.render import (
    DPRender,
    object_names_at_pixels,
    render_pinhole,
    render_thin_lens,
    specular_at_pixels,
)
from rigdata.sim.rig import VirtualRig, make_rig
from rigdata.sim.scene import random_scene

__all__ = ["Preset", "SimConfig", "PRESETS", "simulate_capture", "run"]

log = logging.getLogger(__name__)


class Preset(StrEnum):
    PAPER = "paper"
    SMALL = "small"
    TINY = "tiny"


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Simulator settings. Image sizes are width x height in pixels.

    The dual-pixel grid maps to the wide image as
    ``image_xy = dp_scale * dp_xy + dp_offset`` (pixel-centre coordinates):
    ``dp_scale`` = 1 is a crop of the sensor, 2 a 2x2-binned readout.
    """

    width: int
    height: int
    dp_width: int
    dp_height: int
    dp_scale: int
    dp_crop: tuple[int, int]  # top-left sensor pixel of the DP readout (x, y)
    samples_per_half: int  # aperture rays per DP half per pixel
    tele_samples: int  # jittered rays per tele pixel
    texture_size: int
    n_objects: int
    wide_hfov_deg: float = 66.0
    tele_ratio: float = 2.0
    aperture_mm: tuple[float, float] = (2.2, 3.2)  # lens aperture diameter range
    focus_m: tuple[float, float] = (0.6, 3.0)  # focus distance range (log-uniform)
    read_noise: float = 0.0015  # std of additive noise, linear [0, 1] units
    shot_noise: float = 0.0004  # variance per unit signal
    prior_focal_sigma: float = 0.002  # relative error of the manifest's prior focal lengths
    prior_pp_sigma: float = 0.001  # error of the prior principal point, fraction of the width

    @property
    def dp_offset(self) -> tuple[float, float]:
        h = (self.dp_scale - 1) / 2
        return (self.dp_crop[0] + h, self.dp_crop[1] + h)


PRESETS: dict[Preset, SimConfig] = {
    # MVS resizes to 1008x756; rectified centre crop 560x448; DP 1250x1000.
    Preset.PAPER: SimConfig(
        width=1344,
        height=1008,
        dp_width=1250,
        dp_height=1000,
        dp_scale=1,
        dp_crop=(47, 4),
        samples_per_half=4,
        tele_samples=2,
        texture_size=512,
        n_objects=14,
    ),
    Preset.SMALL: SimConfig(
        width=448,
        height=336,
        dp_width=224,
        dp_height=168,
        dp_scale=2,
        dp_crop=(0, 0),
        samples_per_half=3,
        tele_samples=2,
        texture_size=256,
        n_objects=10,
    ),
    Preset.TINY: SimConfig(
        width=160,
        height=120,
        dp_width=80,
        dp_height=60,
        dp_scale=2,
        dp_crop=(0, 0),
        samples_per_half=2,
        tele_samples=1,
        texture_size=128,
        n_objects=6,
    ),
}


def _bin_to_dp(img: np.ndarray, cfg: SimConfig) -> np.ndarray:
    """Sensor-resolution half image (H, W) -> DP readout grid (dp_height, dp_width)."""
    s = cfg.dp_scale
    x0, y0 = cfg.dp_crop
    crop = img[y0 : y0 + cfg.dp_height * s, x0 : x0 + cfg.dp_width * s]
    return crop.reshape(cfg.dp_height, s, cfg.dp_width, s).mean(axis=(1, 3))


def _noisy(
    x: np.ndarray, cfg: SimConfig, rng: np.random.Generator, scale: float = 1.0
) -> np.ndarray:
    """Sensor noise on linear values in [0, 1] (``scale``: fraction of full well)."""
    sigma = np.sqrt(cfg.shot_noise * np.maximum(x, 0) / scale + cfg.read_noise**2) * scale
    return x + rng.standard_normal(x.shape).astype(np.float32) * sigma.astype(np.float32)


def _encode_rgb8(
    lin: np.ndarray, gain: np.ndarray, gamma: float, cfg: SimConfig, rng
) -> np.ndarray:
    x = _noisy(lin * gain[None, None, :], cfg, rng)
    return np.round(np.clip(x, 0, 1) ** (1 / gamma) * 255).astype(np.uint8)


def simulate_capture(
    out: Path,
    capture_id: str,
    cfg: SimConfig,
    seed: int,
    preset: str,
    progress: bool = True,
    textures: str = "noise",
    distortion: str = "none",
    realism: tuple[str, ...] = (),
    trigger_ms: float = 3.0,
    texture_masks: bool = False,
    shake_deg_s: float = 3.0,
    unknown_masks: tuple[str, ...] = (),
) -> Path:
    """Render one capture into ``out/capture_id`` (written to a temp dir, then renamed).
    ``realism``: the effects of :mod:`rigdata.sim.isp` applied to the images and ``motion``
    (:mod:`rigdata.sim.motion`: a moving object, the phones' trigger offsets up to
    ``trigger_ms``), none: the clean images, byte for byte as before. ``unknown_masks``:
    truth mask kinds (:data:`UNKNOWN_MASK_EFFECTS`) whose union becomes each view's
    ``masks/unknown_<view>.png``, named in the manifest as its ``unknown_mask`` (what a user
    who marked the glass and mirrors by hand would give)."""
    final = out / capture_id
    if final.exists() and not _is_simulated(final, capture_id):
        raise InputError(
            f"{capture_id}/ exists and is not a capture the simulator wrote: rigdata never replaces what "
            "it did not write; give another OUT",
            final,
        )
    if final.exists():  # a user's file put into the capture (a calibration, notes) is never deleted
        check_removable(final, f"the capture {capture_id}/")
    clean_leftovers(final)
    tmp = tmp_path(final)
    if tmp.exists():
        shutil.rmtree(tmp)
    truth = TruthLayout.of_capture(tmp)
    for d in (tmp / "images", tmp / "dp", truth.depth("x").parent):
        d.mkdir(parents=True)
    ss = np.random.SeedSequence(seed)
    rng_rig, rng_scene, rng_optics, rng_render, rng_noise = (
        np.random.default_rng(s) for s in ss.spawn(5)
    )

    rig: VirtualRig = make_rig(rng_rig, cfg.width, cfg.height, cfg.wide_hfov_deg, cfg.tele_ratio)
    if distortion == "phone":  # its own random stream: the geometry and scene stay the same
        rig = with_phone_lenses(rig, np.random.default_rng(ss.spawn(1)[0]))
    scene = random_scene(
        rng_scene, cfg.texture_size, np.radians(cfg.wide_hfov_deg) / 2, cfg.n_objects, textures
    )
    gamma = 2.2
    optics: dict = {"gamma": gamma, "views": {}, "dp_full_scale": 65535}
    focus_m = float(np.exp(rng_optics.uniform(*np.log(cfg.focus_m))))
    aperture_m = float(rng_optics.uniform(*cfg.aperture_mm)) / 1000
    views_json, depths, images, dps = [], {}, {}, {}
    rng_distortion_prior = np.random.default_rng(ss.spawn(1)[0])
    phones = sorted({c.phone for c in rig.cameras})
    isp_effects = tuple(e for e in realism if e in isp.EFFECTS)
    # one stream per kind of effect, spawned after every earlier stream and whichever effects
    # are on: a clean capture renders as before, and one effect on or off never changes the
    # others' draws
    s_isp, s_motion, s_gloss, s_blur, s_mirror, s_shake, s_glass = (
        ss.spawn(7) if realism else (None,) * 7
    )
    phone_isp = isp.draw(np.random.default_rng(s_isp), phones) if isp_effects else {}
    gloss = materials.draw(np.random.default_rng(s_gloss), scene) if "specular" in realism else {}
    if gloss:
        scene = materials.glossy_scene(scene, gloss)
    mirror = (
        materials.draw_mirror(np.random.default_rng(s_mirror), scene)
        if "mirror" in realism
        else None
    )
    if mirror:
        scene = materials.mirror_scene(scene, *mirror)
    glass = (
        materials.draw_transparent(
            np.random.default_rng(s_glass), scene, (mirror[0],) if mirror else ()
        )
        if "transparent" in realism
        else None
    )
    if glass:
        scene = materials.transparent_scene(scene, *glass)
    plan = (
        motion.draw(np.random.default_rng(s_motion), scene, phones, trigger_ms)
        if "motion" in realism
        else None
    )
    phone_scene = (
        {p: motion.scene_at(scene, plan, plan.trigger_offset_s[p]) for p in phones} if plan else {}
    )
    # motion blur: each phone's exposure time and the scene at BLUR_SAMPLES instants within it
    # (the middle one, the exposure's midpoint, is the view's truth)
    exposures = {}
    if plan and "blur" in realism:
        exposures = motion.draw_exposures(np.random.default_rng(s_blur), phones)
        phone_scene = {
            p: [
                motion.scene_at(scene, plan, t)
                for t in motion.subframe_times(plan.trigger_offset_s[p], exposures[p])
            ]
            for p in phones
        }
    # rolling shutter: the rig's shake about the centre phone's wide camera; every view's rows
    # each at their own instant, its truth calibration at its middle row's (rigdata.sim.shutter)
    shake = (
        shutter.draw(
            np.random.default_rng(s_shake),
            rig.camera(f"{rig.center_phone}_wide").cam_from_world.center,
            shake_deg_s,
        )
        if "rolling" in realism
        else None
    )
    mid_poses: dict = {}
    if plan or gloss or mirror or glass or texture_masks or shake:
        truth.mask("moving", "x").parent.mkdir(parents=True)

    bar = tqdm(
        rig.cameras, desc=f"render {capture_id}", unit="view", disable=not progress, leave=False
    )
    for rc in bar:
        exposure = float(rng_optics.uniform(0.9, 1.05))
        wb = rng_optics.uniform(0.95, 1.05, size=3)
        wb[1] = 1.0
        gain = (exposure * wb).astype(np.float32)
        view = {
            "id": rc.view_id,
            "phone": rc.phone,
            "camera": rc.role,
            "image": f"images/{rc.view_id}.png",
            "width": cfg.width,
            "height": cfg.height,
            "bit_depth": 8,
        }
        vopt: dict = {"exposure": exposure, "white_balance": [float(v) for v in wb]}
        rows_pose = None
        if shake:  # every row from its own pose: rc renders through them
            start = plan.trigger_offset_s[rc.phone] if plan else 0.0
            times = shutter.row_times(cfg.height, rc.role, start, exposures.get(rc.phone, 0.0))
            rows_pose = shutter.row_poses(shake, rc.cam_from_world, times)
            mid_poses[rc.view_id] = shutter.mid_pose(shake, rc.cam_from_world, times)
            rc = dataclasses.replace(rc, cam_from_world=rows_pose)
        vscene = phone_scene.get(rc.phone, scene)  # the scene at this phone's trigger time
        others, blurred = [], None
        if exposures:  # the instants of the exposure: the middle one is the view's own
            subs = vscene
            vscene = subs[len(subs) // 2]
            hits = [
                object_names_at_pixels(sc, rc.cam, rc.cam_from_world) == plan.object_name
                for sc in subs
            ]
            blurred = np.logical_or.reduce(hits)
            if blurred.any():  # else the object is out of view all along: one render
                others = [sc for sc in subs if sc is not vscene]
        if rc.role == "wide":
            lin, depth = _render_wide(
                vscene,
                rc,
                cfg,
                aperture_m,
                focus_m,
                exposure,
                rng_render,
                rng_noise,
                tmp,
                view,
                vopt,
                others,
                blurred,
            )
            dps[rc.view_id] = view.pop("_dp")
        else:
            state = copy.deepcopy(rng_render)  # the other instants are drawn with the same rays
            lin, depth = render_pinhole(
                vscene, rc.cam, rc.cam_from_world, cfg.tele_samples, rng_render
            )
            if others:
                cam, pose, n = rc.cam, rc.cam_from_world, cfg.tele_samples
                rows = _rows_of(blurred, 2)  # a pinhole: a ray's jitter reaches half a pixel
                subs = [
                    render_pinhole(sc, cam, pose, n, copy.deepcopy(state), rows)[0] for sc in others
                ]
                lin = _exposure_mean(lin, subs)
        if plan:
            m = motion.moving_mask(vscene, scene, plan, rc.cam, rc.cam_from_world)
            if blurred is not None:
                m |= blurred
                write_png(truth.mask("blurred", rc.view_id), blurred.astype(np.uint8) * 255)
                vopt["exposure_time_ms"] = 1000 * exposures[rc.phone]
                vopt["blur_samples"] = 1 + len(others)
            write_png(truth.mask("moving", rc.view_id), m.astype(np.uint8) * 255)
            vopt["trigger_offset_ms"] = 1000 * plan.trigger_offset_s[rc.phone]
        if shake:
            rmask, shift = shutter.rolling_mask(rc.cam, rows_pose, mid_poses[rc.view_id], depth)
            write_png(truth.mask("rolling", rc.view_id), rmask.astype(np.uint8) * 255)
            vopt["readout_ms"] = shutter.READOUT_MS[rc.role]
            fin = shift[np.isfinite(shift)]
            vopt["rolling_shift_px"] = {
                "median": float(np.median(fin)) if fin.size else 0.0,
                "max": float(fin.max()) if fin.size else 0.0,
            }
        if texture_masks or mirror or glass:  # one cast for every mask of an object
            names = object_names_at_pixels(vscene, rc.cam, rc.cam_from_world)
            if texture_masks:
                _write_texture_masks(truth, rc, vscene, names)
            for kind, obj in (("mirror", mirror), ("transparent", glass)):
                if obj:
                    write_png(
                        truth.mask(kind, rc.view_id), (names == obj[0]).astype(np.uint8) * 255
                    )
        if gloss:
            h = specular_at_pixels(vscene, rc.cam, rc.cam_from_world)
            write_png(
                truth.mask("specular", rc.view_id),
                (h > materials.MASK_RADIANCE).astype(np.uint8) * 255,
            )
        if unknown_masks:  # the union of the named truth masks, as a user's mask
            mk = np.zeros(depth.shape[:2], bool)
            for kind in unknown_masks:
                if truth.mask(kind, rc.view_id).is_file():
                    mk |= read_png(truth.mask(kind, rc.view_id)) > 0
            view["unknown_mask"] = f"masks/unknown_{rc.view_id}.png"
            (tmp / "masks").mkdir(exist_ok=True)
            write_png(tmp / view["unknown_mask"], mk.astype(np.uint8) * 255)
        if isp_effects:
            img = isp.apply(
                lin,
                rc.role,
                phone_isp[rc.phone],
                isp_effects,
                gain,
                gamma,
                lambda x: _noisy(x, cfg, rng_noise),
            )
        else:
            img = _encode_rgb8(lin, gain, gamma, cfg, rng_noise)
        if realism:
            vopt["realism"] = list(realism)
        write_png(tmp / view["image"], img)
        write_exr(truth.depth(rc.view_id), depth)
        images[rc.view_id], depths[rc.view_id] = img, depth
        view["prior_intrinsics"] = _prior_intrinsics(rc, cfg, rng_optics, rng_distortion_prior)
        views_json.append(view)
        optics["views"][rc.view_id] = vopt

    if shake:  # the truth calibration: every camera where its middle row saw from
        rig = dataclasses.replace(
            rig,
            cameras=tuple(
                dataclasses.replace(c, cam_from_world=mid_poses[c.view_id]) for c in rig.cameras
            ),
        )
    manifest = _manifest(capture_id, views_json, rig, seed, preset, textures, distortion)
    if plan or shake:
        manifest["metadata"].update(_frames_metadata(rig, plan, exposures, bool(shake)))
    if realism:
        manifest["metadata"]["realism"] = list(realism)
        if phone_isp:
            optics["isp"] = {p: v.to_json() for p, v in phone_isp.items()}
        if plan:
            optics["motion"] = plan.to_json()
            if exposures:
                optics["motion"]["exposure_time_ms"] = {p: 1000 * t for p, t in exposures.items()}
                optics["motion"]["truth_instant"] = "the middle of each phone's exposure"
        if mirror:
            optics["mirror"] = {"object": mirror[0], "reflectance": mirror[1]}
        if glass:
            optics["transparent"] = {"object": glass[0], "transparency": glass[1]}
        if shake:
            optics["rolling_shutter"] = shake.to_json() | {
                "truth_calibration": "each camera's pose at its middle row's instant",
                "truth_depth": "z of the point each pixel's own row's ray hits, in that row's frame",
            }
        if gloss:
            optics["specular"] = {
                k: {"weight": w, "shininess": n} for k, (w, n) in sorted(gloss.items())
            }
    write_json(tmp / MANIFEST, manifest)
    write_json(truth.calibration, truth_calibration(rig, capture_id))
    write_json(truth.optics, optics)
    write_json(truth.scene, _scene_doc(scene, depths))
    write_png(truth.preview, capture_preview(capture_id, images, dps, depths, rig.center_phone))
    replace_owned_dir(tmp, final, f"the capture {capture_id}/")
    return final


#: the truth mask kinds ``--unknown-masks`` takes, and the realism effect that makes each
UNKNOWN_MASK_EFFECTS = {
    "mirror": "mirror",
    "transparent": "transparent",
    "moving": "motion",
    "blurred": "blur",
    "specular": "specular",
    "rolling": "rolling",
}


def check_unknown_masks(kinds, effects) -> None:
    """Raise :class:`InputError` unless every kind of ``--unknown-masks`` is one of
    :data:`UNKNOWN_MASK_EFFECTS` whose effect is among ``effects`` (parsed ``--realism``)."""
    for kind in kinds:
        if kind not in UNKNOWN_MASK_EFFECTS:
            raise InputError(
                f"unknown mask kind {kind!r}: one of {', '.join(sorted(UNKNOWN_MASK_EFFECTS))}"
            )
        if UNKNOWN_MASK_EFFECTS[kind] not in effects:
            raise InputError(
                f"an unknown mask of the {kind} pixels needs --realism with "
                f"{UNKNOWN_MASK_EFFECTS[kind]} (phone includes it)"
            )


#: the sensor timestamp of a simulated capture's centre wide view (as a phone writes it), ns
FRAME0_NS = 1_600_000_000_000_000_000


def _frames_metadata(rig: VirtualRig, plan, exposures: dict, rolling: bool) -> dict:
    """``metadata.frames`` and ``metadata.sync`` as a synchronised capture app records them
    (the layout ``rigdata import`` writes): every view's exposure start relative to the centre
    phone's wide view (``offset_ms``, from its sensor timestamp), its exposure time with
    ``--realism blur`` and its rolling-shutter skew with ``rolling``; ``sync.spread_ms`` the
    latest start minus the earliest."""
    offs = {c.phone: (plan.trigger_offset_s[c.phone] if plan else 0.0) for c in rig.cameras}
    ref = offs[rig.center_phone]
    frames = {}
    for c in rig.cameras:
        off_ms = 1000 * (offs[c.phone] - ref)
        frames[c.view_id] = {
            "timestamp_ns": FRAME0_NS + int(round(off_ms * 1e6)),
            "offset_ms": off_ms,
            "exposure_time_ns": int(round(exposures[c.phone] * 1e9)) if exposures else None,
            "iso": None,
            "rolling_shutter_skew_ns": int(round(shutter.READOUT_MS[c.role] * 1e6))
            if rolling
            else None,
        }
    spread = max(f["offset_ms"] for f in frames.values()) - min(
        f["offset_ms"] for f in frames.values()
    )
    return {"sync": {"spread_ms": spread, "leader": f"{rig.center_phone}_wide"}, "frames": frames}


#: truth/masks/<name>_<view>.png of --texture-masks: the texture kinds each marks
TEXTURE_MASKS = {
    "repeated": ("checker", "dots"),
    "stripes": ("hstripes", "vstripes"),
    "textureless": ("flat",),
}


def _write_texture_masks(truth: TruthLayout, rc, scene, names: np.ndarray) -> None:
    """``truth/masks/{repeated,stripes,textureless}_<view>.png``: the pixels whose visible
    surface wears a repeated (checker, dots), a stripe or no texture (issue 27, item 6);
    ``names`` (H, W) the object each pixel sees (:func:`object_names_at_pixels`)."""
    kind_of = {o.name: scene.tile_kinds[o.tile] for o in scene.objects}
    uniq, inv = np.unique(names, return_inverse=True)  # a lookup per object, not per pixel
    kinds = np.array([kind_of.get(n, "") for n in uniq], dtype=object)[inv.reshape(names.shape)]
    for mask, which in TEXTURE_MASKS.items():
        m = np.isin(kinds, which)
        write_png(truth.mask(mask, rc.view_id), m.astype(np.uint8) * 255)


def _rows_of(mask: np.ndarray, margin: int) -> tuple[int, int]:
    """(r0, r1): the rows of ``mask`` (H, W) bool, widened by ``margin`` on each side."""
    ys = np.flatnonzero(mask.any(axis=1))
    return max(0, int(ys[0]) - margin), min(mask.shape[0], int(ys[-1]) + 1 + margin)


def _exposure_mean(main: np.ndarray, others: list[np.ndarray]) -> np.ndarray:
    """The mean of a view's renders at the instants of its exposure (motion blur): ``main``
    (H, W, 3) at the middle one and ``others`` at the rest, each drawn with the same rays
    (the same jitter), so that a pixel the moving object never reaches renders the same at
    every instant; there ``main`` is kept exactly (the mean of equal floats may differ from
    them by rounding), and a capture with blur differs from one without only where the
    object passed."""
    # rows a sub-frame did not trace (NaN, see render_pinhole's rows) are the main render's
    stack = np.stack([main, *(np.where(np.isnan(o), main, o) for o in others)])
    same = np.all(stack == main[None], axis=(0, -1))
    return np.where(same[..., None], main, stack.mean(axis=0)).astype(np.float32)


def _render_wide(
    scene,
    rc,
    cfg: SimConfig,
    aperture_m,
    focus_m,
    exposure,
    rng_render,
    rng_noise,
    tmp,
    view,
    vopt,
    others=(),
    blurred=None,
):
    """A wide view through the thin lens: its linear image and depth, and its dual-pixel halves
    (binned to the DP grid, noisy, 16 bit) written into ``tmp/dp/``; ``view`` gets its
    ``dual_pixel`` block (and the encoded halves under ``_dp``), ``vopt`` the optics.
    ``others``: the scene at the exposure's other instants (motion blur): the halves are the
    mean over every instant (:func:`_exposure_mean`), the depth ``scene``'s; ``blurred``
    (H, W) bool where the object is at any of them (the rows the other instants render)."""

    def render(sc, rng, rows=None):
        return render_thin_lens(
            sc, rc.cam, rc.cam_from_world, aperture_m, focus_m, cfg.samples_per_half, "y", rng, rows
        )

    state = copy.deepcopy(rng_render)  # the other instants are drawn with the same rays
    r = render(scene, rng_render)
    if others:
        # the other instants only where the object can reach: its rows, widened by the largest
        # circle of confusion of a surface as far as the object or farther (the object's own
        # light and what it hides or reveals behind it spread that far when defocused; a
        # nearer surface only hides it)
        pin = rc.cam.pinhole
        zo = r.depth[blurred & (r.depth > 0)]
        z = r.depth[r.depth >= zo.min()] if zo.size else r.depth[r.depth > 0]
        coc = pin.fx * aperture_m * np.abs(1 / z - 1 / focus_m).max() if z.size else pin.height
        rows = _rows_of(blurred, int(np.ceil(coc)) + 2)
        subs = [render(sc, copy.deepcopy(state), rows) for sc in others]
        r = DPRender(
            _exposure_mean(r.a, [x.a for x in subs]),
            _exposure_mean(r.b, [x.b for x in subs]),
            r.depth,
        )
    dp_gain = 0.9
    dp_a = _bin_to_dp(r.a[..., 1], cfg) * exposure * dp_gain
    dp_b = _bin_to_dp(r.b[..., 1], cfg) * exposure * dp_gain
    enc = [
        np.round(np.clip(_noisy(x, cfg, rng_noise, 0.5), 0, 1) * 65535).astype(np.uint16)
        for x in (dp_a, dp_b)
    ]
    write_png(tmp / f"dp/{rc.view_id}_a.png", enc[0])
    write_png(tmp / f"dp/{rc.view_id}_b.png", enc[1])
    view["_dp"] = enc
    view["dual_pixel"] = {
        "a": f"dp/{rc.view_id}_a.png",
        "b": f"dp/{rc.view_id}_b.png",
        "split_axis": "y",
        "width": cfg.dp_width,
        "height": cfg.dp_height,
        "bit_depth": 16,
        "to_image": {
            "scale": [float(cfg.dp_scale)] * 2,
            "offset": [float(v) for v in cfg.dp_offset],
        },
    }
    vopt.update(
        focus_distance_m=focus_m,
        aperture_diameter_m=aperture_m,
        dp_gain=dp_gain,
        dp_channel="green",
        dp_split_axis="y",
        dp_half_a="aperture half with negative camera-frame y",
    )
    return r.full, r.depth


def _prior_intrinsics(rc, cfg: SimConfig, rng_optics, rng_distortion_prior) -> dict:
    """The manifest's prior intrinsics of a camera, as a per-unit factory calibration gives them:
    focal length within ~0.2 %, principal point within ~0.1 % of the width; a distorted lens's
    k1, k2 within ~0.005."""
    pin = rc.cam.pinhole
    f_prior = pin.fx * (1 + rng_optics.normal(0, cfg.prior_focal_sigma))
    pp_sigma = cfg.prior_pp_sigma * cfg.width
    prior = {
        "model": "PINHOLE",
        "width": cfg.width,
        "height": cfg.height,
        "params": [
            f_prior,
            f_prior,
            pin.cx + rng_optics.normal(0, pp_sigma),
            pin.cy + rng_optics.normal(0, pp_sigma),
        ],
    }
    if not rc.cam.is_distorted:
        return prior
    p = prior["params"]
    return {
        "model": "RADIAL",
        "width": cfg.width,
        "height": cfg.height,
        "params": [
            p[0],
            p[2],
            p[3],
            rc.cam.k1 + rng_distortion_prior.normal(0, 0.005),
            rc.cam.k2 + rng_distortion_prior.normal(0, 0.003),
        ],
    }


def _manifest(capture_id, views_json, rig, seed, preset, textures, distortion) -> dict:
    """The capture's manifest (schema ``capture``): views, the rig's phones with their prior
    wide<->tele ``cam_from_rig``, metadata."""
    phones = []
    for phone in sorted({c.phone for c in rig.cameras}):
        tele = rig.camera(f"{phone}_tele")
        phones.append(
            {
                "id": phone,
                "cam_from_rig": {
                    "wide": {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]},
                    "tele": tele.cam_from_rig.to_json(),
                },
            }
        )
    manifest = {
        "schema_version": "1.0",
        "capture_id": capture_id,
        "views": views_json,
        "rig": {"center_phone": rig.center_phone, "phones": phones},
        "metadata": {
            "source": "simulator",
            "seed": int(seed),
            "preset": preset,
            **({"textures": textures} if textures != "noise" else {}),
            **({"distortion": distortion} if distortion != "none" else {}),
            "device": "rigdata virtual rig",
            "timestamp": time.strftime(
                "%Y-%m-%dT%H:%M:%SZ", time.gmtime(1577836800 + (seed % 10**8))
            ),
        },
    }
    return manifest


def _scene_doc(scene, depths: dict) -> dict:
    """``truth/scene.json``: the scene's objects and the depth range of every view."""
    return {
        "objects": [
            {
                "name": o.name,
                "kind": o.kind,
                "tile": int(o.tile),
                "triangles": int(len(o.triangles)),
            }
            for o in scene.objects
        ],
        "depth_range_m": [
            float(min(d[d > 0].min() for d in depths.values())),
            float(max(d.max() for d in depths.values())),
        ],
    }


def _is_simulated(path: Path, capture_id: str) -> bool:
    """True when ``path`` is a capture this simulator wrote (its manifest and truth say so)."""
    try:
        doc = json.loads((path / MANIFEST).read_text())
        truth = json.loads(TruthLayout.of_capture(path).calibration.read_text())
    except (OSError, ValueError):
        return False
    return doc.get("capture_id") == capture_id and truth.get("source") == "simulator"


def with_phone_lenses(rig: VirtualRig, rng: np.random.Generator) -> VirtualRig:
    """``rig`` with every camera behind a lens with radial distortion (COLMAP's ``RADIAL``),
    of the order of phone lenses and different per camera: the wide (66 deg field) barrel,
    k1 in -0.10..-0.03 and k2 in 0..0.04 (at the corner, r^2 = 0.66, 2-6 % of the radius);
    the tele (half the field) milder, k1 in -0.03..0.03, k2 in -0.01..0.01."""
    cams = []
    for c in rig.cameras:
        if c.role == "wide":
            k1, k2 = rng.uniform(-0.10, -0.03), rng.uniform(0.0, 0.04)
        else:
            k1, k2 = rng.uniform(-0.03, 0.03), rng.uniform(-0.01, 0.01)
        lens = LensCamera(c.cam.pinhole, "RADIAL", float(k1), float(k2))
        cams.append(dataclasses.replace(c, cam=lens))
    return dataclasses.replace(rig, cameras=tuple(cams))


def truth_calibration(rig: VirtualRig, capture_id: str) -> dict:
    """The rig's exact calibration in ``schemas/calibration.schema.json`` form."""
    views, cfr = {}, {}
    for c in rig.cameras:
        views[c.view_id] = {
            "phone": c.phone,
            "camera": c.role,
            "intrinsics": c.cam.to_json(),
            "cam_from_world": c.cam_from_world.to_json(),
        }
        cfr.setdefault(c.phone, {})[c.role] = c.cam_from_rig.to_json()
    return {
        "schema_version": "1.0",
        "capture_id": capture_id,
        "source": "simulator",
        "views": views,
        "rig": {"cam_from_rig": cfr},
    }


def run(
    out: str | Path,
    count: int = 1,
    seed: int = 0,
    preset: str | Preset = Preset.SMALL,
    progress: bool = True,
    textures: str = "noise",
    distortion: str = "none",
    realism: str | None = None,
    trigger_ms: float = 3.0,
    texture_masks: bool = False,
    shake_deg_s: float = 3.0,
    unknown_masks: tuple[str, ...] = (),
) -> list[Path]:
    """Simulate ``count`` captures into ``out``; capture i uses seed ``(seed, i)``.

    ``textures``: ``noise`` (procedural tiles) or ``natural`` (photographs from opencv-doc in
    their place; capture ids ``sim-<preset>-natural-s<seed>-<i>``). ``distortion``: ``none``
    or ``phone`` (every camera behind a lens with radial distortion of the order of phone
    lenses, different per camera: :func:`with_phone_lenses`; ids ``...-phone-s<seed>-<i>``;
    the same geometry and scene as without). ``realism``: ``none``, ``phone``, ``isp`` or a
    comma list of :data:`rigdata.sim.isp.EFFECTS` (per-phone image processing; ids
    ``...-real-s<seed>-<i>``; the same geometry, scene and truth as without), or ``motion``
    (:mod:`rigdata.sim.motion`: a moving object, the phones' trigger offsets uniform in
    +-``trigger_ms``; every view's truth at its own time, ``truth/masks/moving_<view>.png``).
    ``rolling`` (:mod:`rigdata.sim.shutter`): every row of a view at its own instant of the
    readout while the rig shakes at up to ``shake_deg_s`` deg/s; ``truth/masks/rolling_<view>.png``.
    ``texture_masks``: also ``truth/masks/{repeated,stripes,textureless}_<view>.png``, the
    pixels whose surface wears a repeated, a stripe or no texture (the images do not change).
    ``unknown_masks``: the truth masks of these kinds (each needs its effect in ``realism``)
    also written as the views' ``unknown_mask`` (:func:`simulate_capture`); the images and
    the truth do not change. Returns the capture directories. Same seed -> byte-identical files.
    """
    if not 0 <= trigger_ms <= 100:
        raise InputError(f"trigger_ms must be within 0..100 ms, not {trigger_ms!r}")
    if not 0 <= shake_deg_s <= 90:
        raise InputError(f"shake_deg_s must be within 0..90 deg/s, not {shake_deg_s!r}")
    if textures not in ("noise", "natural"):
        raise InputError(f"textures must be noise or natural, not {textures!r}")
    if distortion not in ("none", "phone"):
        raise InputError(f"distortion must be none or phone, not {distortion!r}")
    try:
        effects = isp.parse_realism(realism)
    except ValueError as e:
        raise InputError(str(e)) from None
    if "blur" in effects and "motion" not in effects:
        raise InputError(
            "--realism blur blurs the moving object within each exposure: it needs motion too "
            "(--realism motion,blur, or phone)"
        )
    check_unknown_masks(unknown_masks, effects)
    preset = Preset(preset)
    cfg = PRESETS[preset]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in tqdm(
        range(count), desc="simulate", unit="capture", disable=not progress or count == 1
    ):
        cap_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
        kind = "" if textures == "noise" else f"{textures}-"
        kind += "" if distortion == "none" else f"{distortion}-"
        kind += "real-" if effects else ""
        cid = f"sim-{preset.value}-{kind}s{seed}-{i:04d}"
        t0 = time.perf_counter()
        paths.append(
            simulate_capture(
                out,
                cid,
                cfg,
                cap_seed,
                preset.value,
                progress,
                textures,
                distortion,
                effects,
                trigger_ms,
                texture_masks,
                shake_deg_s,
                tuple(unknown_masks),
            )
        )
        log.info("simulated %s in %.1f s", paths[-1], time.perf_counter() - t0)
    return paths
