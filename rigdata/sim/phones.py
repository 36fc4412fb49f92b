"""``rigdata simulate --layout phones``: what the five phones would give, for ``rigdata import``.

Each simulated capture is rendered as usual, then written the way a synchronised capture app
leaves it on the phones: ``OUT/<raw>/<phone>/<camera>/<ts>.jpg`` (JPEG at ``jpeg_quality``; or
``<ts>.yuv`` NV21 with ``<ts>.yuv.txt``), ``<ts>.json`` (camera2 metadata: the manifest's prior
intrinsics and lens in camera2's parameterisation, the tele's pose relative to its phone's wide,
exposure, ISO, rolling-shutter skew, the black and white levels), and for a wide camera
``<ts>_left.pgm`` / ``<ts>_right.pgm`` (the dual-pixel halves, 16-bit big-endian, with a black
level). ``<ts>`` is the trigger time plus the phone's start offset, uniform in
``[0, sync_jitter_ms]`` (both cameras of a phone start together): a group spreads over at most
``sync_jitter_ms``; with ``--realism motion`` each view's trigger offset in the scene
(``metadata.frames``) is added, and its exposure time (``blur``) and readout (``rolling``:
wide 20 ms, tele 15 ms, stated for every capture) are the ones it was rendered with. Captures
are triggered one second apart. The truth stays as it is, in
``OUT/<raw>-truth/<capture id>/`` with the id ``rigdata import`` gives that group
(``<raw>-<leader timestamp in ms>``).

Layer: ``sim`` (imports ``io``).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from rigdata.geometry.camera import Pose
from rigdata.io.images import read_png
from rigdata.io.jsonio import read_json, write_json
from rigdata.io.raw import camera_to_camera2, pose_to_camera2, write_pgm16
from rigdata.sim.shutter import READOUT_MS

__all__ = ["run", "rgb_to_nv21", "TRIGGER0_NS", "BLACK", "WHITE"]

TRIGGER0_NS = 1_600_000_000_000_000_000  # the first trigger (2020-09-13)
BLACK, WHITE = 4096, 65535  # the dual-pixel PGMs' black and white levels
#: the rolling-shutter skew stated in the metadata, per camera (rigdata.sim.shutter's readout)
READOUT_NS = {role: int(ms * 1_000_000) for role, ms in READOUT_MS.items()}


def rgb_to_nv21(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB as an NV21 buffer (BT.601 full range, chroma averaged over 2x2)."""
    x = rgb.astype(np.float64)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    y = 0.299 * r + 0.587 * g + 0.114 * b
    u = 128 - 0.168736 * r - 0.331264 * g + 0.5 * b
    v = 128 + 0.5 * r - 0.418688 * g - 0.081312 * b
    h, w = y.shape
    sub = lambda c: c.reshape(h // 2, 2, w // 2, 2).mean((1, 3))
    vu = np.stack([sub(v), sub(u)], -1)
    q = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)
    return q(y).tobytes() + q(vu).tobytes()


def _write_view(d: Path, ts: int, img: np.ndarray, image_format: str, quality: int) -> None:
    if image_format == "nv21":
        (d / f"{ts}.yuv").write_bytes(rgb_to_nv21(img))
        (d / f"{ts}.yuv.txt").write_text(
            f"width={img.shape[1]}\nheight={img.shape[0]}\nformat=NV21\n"
        )
    else:
        ok, buf = cv2.imencode(
            ".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
        )
        if not ok:  # pragma: no cover
            raise RuntimeError("JPEG encoding failed")
        (d / f"{ts}.jpg").write_bytes(buf.tobytes())


def _metadata(view: dict, phone: dict, ts: int, rng, frame: dict | None = None) -> dict:
    """A view's camera2 metadata; ``frame``: the capture's record of it (``metadata.frames``,
    with --realism motion, blur or rolling), whose exposure time and readout it then states."""
    frame = frame or {}
    exposure = int(rng.uniform(4e6, 16e6))  # drawn either way: the stream stays the same
    meta = {
        "android.sensor.timestamp": ts,
        "android.sensor.exposureTime": int(frame.get("exposure_time_ns") or exposure),
        "android.sensor.sensitivity": int(rng.choice([50, 100, 200, 400])),
        "android.sensor.rollingShutterSkew": int(
            frame.get("rolling_shutter_skew_ns") or READOUT_NS[view["camera"]]
        ),
        **camera_to_camera2(view["prior_intrinsics"]),
    }
    pose = phone.get("cam_from_rig", {}).get(view["camera"])
    if pose is not None:
        meta |= pose_to_camera2(Pose.from_json(pose))
    if "dual_pixel" in view:
        dp = view["dual_pixel"]
        meta |= {
            "android.sensor.blackLevelPattern": [BLACK] * 4,
            "android.sensor.info.whiteLevel": WHITE,
            "rigdata.dualPixel.toImage": dp["to_image"],
            "rigdata.dualPixel.splitAxis": dp["split_axis"],
        }
    return meta


def _to_phones(
    cap: Path, raw: Path, trigger: int, offsets: dict[str, int], image_format, quality, rng
) -> int:
    """One rendered capture written as the phones' files; returns the leader's timestamp."""
    m = read_json(cap / "capture.json")
    phones = {p["id"]: p for p in m["rig"]["phones"]}
    frames = m["metadata"].get("frames", {})
    for v in m["views"]:
        # the phone's start offset; with --realism motion also its trigger offset in the scene
        frame = frames.get(v["id"], {})
        ts = trigger + offsets[v["phone"]] + int(round(frame.get("offset_ms", 0.0) * 1e6))
        d = raw / v["phone"] / v["camera"]
        d.mkdir(parents=True, exist_ok=True)
        _write_view(d, ts, read_png(cap / v["image"]), image_format, quality)
        (d / f"{ts}.json").write_text(
            json.dumps(_metadata(v, phones[v["phone"]], ts, rng, frame), indent=1)
        )
        if "unknown_mask" in v:  # --unknown-masks: as a segmentation tool beside the frame
            shutil.copyfile(cap / v["unknown_mask"], d / f"{ts}_unknown.png")
        if "dual_pixel" in v:
            for half, side in (("a", "left"), ("b", "right")):
                lin = read_png(cap / v["dual_pixel"][half]).astype(np.float64)
                write_pgm16(
                    d / f"{ts}_{side}.pgm",
                    np.rint(BLACK + lin / 65535 * (WHITE - BLACK)).astype(np.uint16),
                )
    return trigger + offsets[m["rig"]["center_phone"]]


def run(
    out: Path,
    count: int,
    seed: int,
    preset: str,
    textures: str = "noise",
    distortion: str = "none",
    jpeg_quality: int = 95,
    image_format: str = "jpeg",
    sync_jitter_ms: float = 0.2,
    realism: str | None = None,
    trigger_ms: float = 3.0,
    texture_masks: bool = False,
    shake_deg_s: float = 3.0,
    unknown_masks: tuple[str, ...] = (),
) -> tuple[Path, Path]:
    """Simulate ``count`` captures as the phones' raw output. Returns ``(RAW, TRUTH)``: the
    folder to import and the folder of each capture's truth (by the id import gives it).
    ``realism``, ``trigger_ms``, ``texture_masks``, ``shake_deg_s`` and ``unknown_masks`` are
    :func:`rigdata.sim.simulate.run`'s (an unknown mask is written as the frame's
    ``<ts>_unknown.png``)."""
    from rigdata.sim import simulate as sim

    if image_format not in ("jpeg", "nv21"):
        raise ValueError(f"image_format must be jpeg or nv21, not {image_format!r}")
    name = f"sim-{preset}-{'' if textures == 'noise' else textures + '-'}s{seed}"
    raw, truth = Path(out) / name, Path(out) / f"{name}-truth"
    rng = np.random.default_rng([seed, 7])
    with tempfile.TemporaryDirectory(prefix="rigdata-sim-phones-") as tmp:
        caps = sim.run(
            Path(tmp),
            count,
            seed,
            preset,
            progress=False,
            textures=textures,
            distortion=distortion,
            realism=realism,
            trigger_ms=trigger_ms,
            texture_masks=texture_masks,
            shake_deg_s=shake_deg_s,
            unknown_masks=tuple(unknown_masks),
        )
        for i, cap in enumerate(caps):
            phones = [p["id"] for p in read_json(cap / "capture.json")["rig"]["phones"]]
            offsets = {p: int(rng.uniform(0, sync_jitter_ms) * 1e6) for p in phones}
            lead = _to_phones(
                cap, raw, TRIGGER0_NS + i * 1_000_000_000, offsets, image_format, jpeg_quality, rng
            )
            cid = f"{name}-{lead // 1_000_000}"
            dst = truth / cid
            shutil.copytree(cap / "truth", dst)
            cal = read_json(dst / "calibration.json")
            cal["capture_id"] = cid
            write_json(dst / "calibration.json", cal)
    return raw, truth
