"""What phones write, read: frames named by sensor timestamp, NV21 buffers, dual-pixel PGMs,
camera2 metadata, EXIF; and the one place where camera2's conventions become rigdata's.

A phone's folder (``RAW/<phone>/<camera>/``, camera ``wide`` or ``tele``) holds, per frame,
``<ts>.jpg`` (or ``.png``, or ``<ts>.yuv`` NV21 with ``<ts>.yuv.txt``: ``width=``, ``height=``,
``format=NV21``), ``<ts>.json`` (camera2 metadata, keys as Android names them, e.g.
``android.lens.intrinsicCalibration``, or their ``CaptureResult`` constant names, e.g.
``LENS_INTRINSIC_CALIBRATION``) and, for a wide camera with dual pixels, ``<ts>_left.pgm`` and
``<ts>_right.pgm`` (16-bit big-endian binary PGM). ``<ts>`` is the sensor timestamp in ns.
An optional ``<ts>_unknown.png`` (single-channel 8-bit, the image's size; a person or a
segmentation model wrote it) marks the frame's pixels that get no ground truth (glass,
mirrors, screens): it becomes the view's ``unknown_mask``.

camera2 conventions, converted by :func:`camera2_camera` and :func:`camera2_pose`:

- ``LENS_INTRINSIC_CALIBRATION`` = [f_x, f_y, c_x, c_y, s] in pixels of the calibrated array
  with pixel centres at half-integers (Android's metadata convention): rigdata's principal
  point is ``c - 0.5`` (pixel centres at integers); scaled to the image when
  ``SENSOR_INFO_PRE_CORRECTION_ACTIVE_ARRAY_SIZE`` gives another size. A skew ``s`` other
  than 0 is refused.
- ``LENS_DISTORTION`` = [kappa_1, kappa_2, kappa_3, kappa_4, kappa_5]: radial on r^2, r^4, r^6
  and tangential, on normalised coordinates: COLMAP's ``RADIAL`` (k1, k2) when fx = fy and there
  is no tangential term, else ``OPENCV`` (k1, k2, p1 = kappa_4, p2 = kappa_5). A kappa_3 over
  1e-6 is refused (no rigdata lens model holds an r^6 term).
- ``LENS_POSE_ROTATION`` (x, y, z, w) rotates the reference frame (``LENS_POSE_REFERENCE``)
  into the camera's, ``LENS_POSE_TRANSLATION`` is the camera's optical centre in the reference
  frame: ``X_cam = R (X_ref - t)``. Only the wide<->tele pose of a phone is used, so the
  reference frame's own axes cancel out; both cameras of a phone must name the same reference.

Layer: ``io``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import Pose, quat_to_rotmat, rotmat_to_quat
from rigdata.io.files import IMAGE_LIMIT, read_limited
from rigdata.io.jsonio import read_json

__all__ = [
    "FRAME",
    "read_pgm16",
    "write_pgm16",
    "nv21_to_rgb",
    "read_nv21",
    "read_metadata",
    "meta_value",
    "camera2_camera",
    "camera2_pose",
    "linear_dual_pixel",
    "exif_focal_px",
]

#: a frame's file name: the sensor timestamp in ns, then what it is
FRAME = re.compile(
    r"^(?P<ts>\d{1,20})(?P<kind>\.jpg|\.jpeg|\.png|\.yuv|\.json|_left\.pgm|_right\.pgm"
    r"|_unknown\.png)$"
)


def read_pgm16(path: Path) -> np.ndarray:
    """A 16-bit binary PGM (``P5``, maxval 256..65535, big-endian samples) as (H, W) uint16."""
    data = read_limited(path, IMAGE_LIMIT, "the PGM file")
    m = re.match(rb"P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(\d+)\s+(\d+)\s", data)
    if not m:
        raise InputError("not a binary PGM (P5) file", path)
    w, h, maxval = (int(x) for x in m.groups())
    if not 256 <= maxval <= 65535:
        raise InputError(f"a {maxval}-maxval PGM: dual-pixel halves must be 16-bit", path)
    body = data[m.end() :]
    if len(body) != 2 * w * h:
        raise InputError(
            f"holds {len(body)} bytes of samples, a {w}x{h} 16-bit PGM needs {2 * w * h}", path
        )
    return np.frombuffer(body, ">u2").reshape(h, w).astype(np.uint16)


def write_pgm16(path: Path, img: np.ndarray, maxval: int = 65535) -> None:
    """(H, W) uint16 as a 16-bit big-endian binary PGM."""
    h, w = img.shape
    Path(path).write_bytes(f"P5\n{w} {h}\n{maxval}\n".encode() + img.astype(">u2").tobytes())


def nv21_to_rgb(buf: np.ndarray, width: int, height: int) -> np.ndarray:
    """An NV21 frame (Y plane, then interleaved V, U at half resolution) as (H, W, 3) uint8 RGB,
    by the BT.601 full-range (JFIF) conversion: R = Y + 1.402 (V - 128), G = Y - 0.344136
    (U - 128) - 0.714136 (V - 128), B = Y + 1.772 (U - 128)."""
    if width % 2 or height % 2:
        raise ValueError("NV21 needs an even width and height")
    n = width * height
    y = buf[:n].reshape(height, width).astype(np.float32)
    vu = buf[n : n + n // 2].reshape(height // 2, width // 2, 2).astype(np.float32) - 128.0
    v = np.repeat(np.repeat(vu[..., 0], 2, 0), 2, 1)
    u = np.repeat(np.repeat(vu[..., 1], 2, 0), 2, 1)
    rgb = np.stack([y + 1.402 * v, y - 0.344136 * u - 0.714136 * v, y + 1.772 * u], -1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def read_nv21(path: Path) -> tuple[np.ndarray, bytes]:
    """An NV21 ``.yuv`` frame and its ``.yuv.txt`` (``width=``, ``height=``, ``format=NV21``):
    the RGB image and the buffer's bytes."""
    meta_path = path.with_name(path.name + ".txt")
    try:
        text = read_limited(meta_path, 4096, "the NV21 metadata").decode("ascii")
        kv = dict(line.split("=", 1) for line in text.split() if "=" in line)
        w, h, fmt = int(kv["width"]), int(kv["height"]), kv.get("format", "").upper()
    except (InputError, ValueError, KeyError, UnicodeDecodeError) as e:
        raise InputError(
            f"unreadable NV21 metadata ({e}): width=, height=, format=NV21", meta_path
        ) from None
    if fmt != "NV21":
        raise InputError(f"format {fmt!r}: only NV21 is read", meta_path)
    raw = read_limited(path, IMAGE_LIMIT, "the NV21 frame")
    if len(raw) != w * h * 3 // 2 or w % 2 or h % 2:
        raise InputError(f"holds {len(raw)} bytes, a {w}x{h} NV21 frame has {w * h * 3 // 2}", path)
    return nv21_to_rgb(np.frombuffer(raw, np.uint8), w, h), raw


def read_metadata(path: Path) -> dict:
    """A frame's camera2 metadata JSON (an object)."""
    try:
        doc = read_json(path)  # bounded in size and depth, regular files only
    except InputError as e:
        raise InputError(
            f"unparsable camera metadata ({str(e).removeprefix(f'{path}: ')})", path
        ) from None
    if not isinstance(doc, dict):
        raise InputError("camera metadata must be a JSON object", path)
    return doc


_ALIASES = {
    "LENS_INTRINSIC_CALIBRATION": "android.lens.intrinsicCalibration",
    "LENS_DISTORTION": "android.lens.distortion",
    "LENS_POSE_ROTATION": "android.lens.poseRotation",
    "LENS_POSE_TRANSLATION": "android.lens.poseTranslation",
    "LENS_POSE_REFERENCE": "android.lens.poseReference",
    "SENSOR_TIMESTAMP": "android.sensor.timestamp",
    "SENSOR_ROLLING_SHUTTER_SKEW": "android.sensor.rollingShutterSkew",
    "SENSOR_EXPOSURE_TIME": "android.sensor.exposureTime",
    "SENSOR_SENSITIVITY": "android.sensor.sensitivity",
    "SENSOR_BLACK_LEVEL_PATTERN": "android.sensor.blackLevelPattern",
    "SENSOR_INFO_WHITE_LEVEL": "android.sensor.info.whiteLevel",
    "SENSOR_INFO_PRE_CORRECTION_ACTIVE_ARRAY_SIZE": "android.sensor.info.preCorrectionActiveArraySize",
}


def meta_value(meta: dict, key: str, path: Path, required: bool = False):
    """A camera2 value by its constant name or its ``android.*`` name; None when absent."""
    for k in (key, _ALIASES.get(key, key)):
        if k in meta:
            return meta[k]
    if required:
        raise InputError(f"the camera metadata lacks {key}", path)
    return None


def _numbers(v, n: int, key: str, path: Path) -> list[float]:
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, int | float) for x in v):
        raise InputError(f"{key} must be {n} numbers, not {v!r}", path)
    out = [float(x) for x in v]
    if not all(math.isfinite(x) for x in out):
        raise InputError(f"{key} holds a non-finite number", path)
    return out


def camera2_camera(meta: dict, width: int, height: int, path: Path) -> dict | None:
    """The manifest's prior intrinsics (rigdata's pixel convention, COLMAP's lens model) of a
    frame of ``width`` x ``height`` from its camera2 metadata; None without
    ``LENS_INTRINSIC_CALIBRATION``."""
    ic = meta_value(meta, "LENS_INTRINSIC_CALIBRATION", path)
    if ic is None:
        return None
    fx, fy, cx, cy, s = _numbers(ic, 5, "LENS_INTRINSIC_CALIBRATION", path)
    if abs(s) > 1e-6:
        raise InputError(f"LENS_INTRINSIC_CALIBRATION has a skew of {s}: not supported", path)
    if fx <= 0 or fy <= 0:
        raise InputError("LENS_INTRINSIC_CALIBRATION: focal lengths must be positive", path)
    arr = meta_value(meta, "SENSOR_INFO_PRE_CORRECTION_ACTIVE_ARRAY_SIZE", path)
    sx = sy = 1.0
    if arr is not None:  # [left, top, right, bottom] of the calibrated array
        left, top, right, bottom = _numbers(
            arr, 4, "SENSOR_INFO_PRE_CORRECTION_ACTIVE_ARRAY_SIZE", path
        )
        if right <= left or bottom <= top:
            raise InputError("SENSOR_INFO_PRE_CORRECTION_ACTIVE_ARRAY_SIZE is empty", path)
        sx, sy = width / (right - left), height / (bottom - top)
        if abs(sx / sy - 1) > 0.01:  # the image is not a scaled copy of the calibrated array
            raise InputError(
                f"the image is {width}x{height}, the calibrated array "
                f"{right - left:g}x{bottom - top:g}: their sizes disagree (not one scale)",
                path,
            )
    # half-integer pixel centres (camera2) -> integer ones (rigdata), through the scaling
    fx, fy = fx * sx, fy * sy
    cx, cy = cx * sx - 0.5, cy * sy - 0.5
    dist = meta_value(meta, "LENS_DISTORTION", path)
    k1 = k2 = k3 = p1 = p2 = 0.0
    if dist is not None:
        k1, k2, k3, p1, p2 = _numbers(dist, 5, "LENS_DISTORTION", path)
    if abs(k3) > 1e-6:
        raise InputError(
            f"LENS_DISTORTION kappa_3 = {k3}: no rigdata lens model has an r^6 term", path
        )
    size = {"width": width, "height": height}
    if k1 == k2 == p1 == p2 == 0.0:
        return {"model": "PINHOLE", **size, "params": [fx, fy, cx, cy]}
    if p1 == p2 == 0.0 and abs(fx - fy) <= 1e-9 * fx:
        return {"model": "RADIAL", **size, "params": [fx, cx, cy, k1, k2]}
    return {"model": "OPENCV", **size, "params": [fx, fy, cx, cy, k1, k2, p1, p2]}


def camera2_pose(meta: dict, path: Path) -> tuple[str, Pose] | None:
    """``(reference, camera_from_reference)`` from ``LENS_POSE_*`` (see the module doc), or
    None without them."""
    rot = meta_value(meta, "LENS_POSE_ROTATION", path)
    tr = meta_value(meta, "LENS_POSE_TRANSLATION", path)
    if rot is None or tr is None:
        return None
    x, y, z, w = _numbers(rot, 4, "LENS_POSE_ROTATION", path)
    c = np.array(_numbers(tr, 3, "LENS_POSE_TRANSLATION", path))
    q = np.array([w, x, y, z])
    n = float(np.linalg.norm(q))
    if abs(n - 1) > 1e-3:
        raise InputError(f"LENS_POSE_ROTATION has norm {n:.4f}, not 1", path)
    R = quat_to_rotmat(q / n)
    ref = str(meta_value(meta, "LENS_POSE_REFERENCE", path) or "PRIMARY_CAMERA")
    return ref, Pose(R, -R @ c)


def pose_to_camera2(cam_from_ref: Pose) -> dict:
    """The camera2 keys of a pose (inverse of :func:`camera2_pose`), for the simulator."""
    w, x, y, z = (float(v) for v in rotmat_to_quat(cam_from_ref.R))
    return {
        "android.lens.poseRotation": [x, y, z, w],
        "android.lens.poseTranslation": [float(v) for v in cam_from_ref.center],
        "android.lens.poseReference": "PRIMARY_CAMERA",
    }


def camera_to_camera2(intr: dict) -> dict:
    """The camera2 keys of a manifest's prior intrinsics (inverse of :func:`camera2_camera`)."""
    m, p = intr["model"], intr["params"]
    if m == "PINHOLE":
        fx, fy, cx, cy, k1, k2, p1, p2 = *p, 0.0, 0.0, 0.0, 0.0
    elif m == "RADIAL":
        fx, cx, cy, k1, k2 = p
        fy, p1, p2 = fx, 0.0, 0.0
    elif m == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
    else:
        raise ValueError(f"no camera2 form of a {m} camera")
    return {
        "android.lens.intrinsicCalibration": [fx, fy, cx + 0.5, cy + 0.5, 0.0],
        "android.lens.distortion": [k1, k2, 0.0, p1, p2],
    }


def linear_dual_pixel(raw: np.ndarray, meta: dict, path: Path) -> np.ndarray:
    """A dual-pixel half as linear 16-bit values: ``SENSOR_BLACK_LEVEL_PATTERN`` (their mean)
    removed and ``SENSOR_INFO_WHITE_LEVEL`` mapped to 65535."""
    bl = meta_value(meta, "SENSOR_BLACK_LEVEL_PATTERN", path, required=True)
    wl = meta_value(meta, "SENSOR_INFO_WHITE_LEVEL", path, required=True)
    black = float(
        np.mean(
            _numbers(bl, len(bl) if isinstance(bl, list) else 0, "SENSOR_BLACK_LEVEL_PATTERN", path)
        )
    )
    (white,) = _numbers([wl], 1, "SENSOR_INFO_WHITE_LEVEL", path)
    if not 0 <= black < white <= 65535:
        raise InputError(
            f"black level {black} and white level {white} are not 0 <= black < white <= 65535", path
        )
    lin = (raw.astype(np.float64) - black) / (white - black) * 65535.0
    return np.clip(np.rint(lin), 0, 65535).astype(np.uint16)


def exif_focal_px(path: Path, width: int) -> float | None:
    """The focal length in pixels from a JPEG's EXIF (Pillow): the 35 mm equivalent focal over
    the 36 mm frame width, times the image width; None without it."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            exif = im.getexif().get_ifd(0x8769)  # the Exif IFD
    except Exception:
        return None
    f35 = exif.get(0xA405)  # FocalLengthIn35mmFilm
    if not f35:
        return None
    return float(f35) / 36.0 * width
