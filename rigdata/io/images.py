"""PNG and OpenEXR reading/writing.

Float maps are single- or multi-channel OpenEXR (float32, ZIP compression,
deterministic bytes); images are PNG (8 or 16 bit). Every reader raises
:class:`~rigdata.errors.InputError` naming the file on a missing or corrupt file.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

from rigdata.errors import InputError
from rigdata.io.atomic import tmp_path
from rigdata.io.files import IMAGE_LIMIT, open_regular, read_limited

__all__ = [
    "read_png",
    "read_image",
    "image_size",
    "write_png",
    "read_exr",
    "write_exr",
    "png_size",
    "exr_size",
    "MAX_PIXELS",
    "check_pixels",
]

#: the most pixels an image or map rigdata decodes may have (a 64-megapixel sensor; the paper's
#: views have 1.35): a larger one is refused from its header, before any decoding (a
#: decompression bomb never reaches the decoder)
MAX_PIXELS = 64_000_000


def check_pixels(width: int, height: int, path: str | Path) -> None:
    """Refuse (:class:`InputError`) a size of zero or of more than :data:`MAX_PIXELS` pixels."""
    if width <= 0 or height <= 0 or width * height > MAX_PIXELS:
        raise InputError(
            f"image header says {width}x{height} pixels (W x H): more than rigdata's limit of "
            f"{MAX_PIXELS / 1e6:.0f} megapixels or empty; refused before decoding",
            path,
        )


def _atomic_target(path: Path) -> Path:
    """``.rigdata-tmp-<name>-<pid>.<ext>``: the extension stays last, OpenCV picks the format by it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f"{tmp_path(path).name}{path.suffix}")


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write uint8/uint16 image (H, W) or (H, W, 3) RGB. Written atomically."""
    path = Path(path)
    if img.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG needs uint8 or uint16, got {img.dtype}")
    out = img[..., ::-1] if img.ndim == 3 else img
    tmp = _atomic_target(path)
    try:
        ok = cv2.imwrite(str(tmp), np.ascontiguousarray(out), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    except cv2.error as e:
        ok, why = False, str(e).strip().splitlines()[-1]
    else:
        why = "is the disk full or the folder read-only?"
    if not ok:
        Path(tmp).unlink(missing_ok=True)
        raise InputError(f"cannot write the PNG ({why})", path)
    os.replace(tmp, path)


def read_png(path: str | Path, expect: tuple[int, int] | None = None) -> np.ndarray:
    """Read a PNG as RGB (H, W, 3) or gray (H, W), keeping its bit depth. The header's size is
    checked before decoding: at most :data:`MAX_PIXELS`, and ``expect`` (W, H) when given."""
    path = Path(path)
    raw = read_limited(path, IMAGE_LIMIT, "the PNG file")
    data = np.frombuffer(raw, dtype=np.uint8)
    if data.size < 8 or bytes(data[:8]) != b"\x89PNG\r\n\x1a\n":
        raise InputError("not a PNG file (bad signature)", path)
    w, h = _png_header_size(raw, path)
    check_pixels(w, h, path)
    if expect is not None and (w, h) != tuple(expect):
        raise InputError(f"is {w}x{h} (W x H), expected {expect[0]}x{expect[1]}", path)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("corrupt PNG (cannot decode)", path)
    if not _png_complete(data):
        raise InputError("corrupt PNG (truncated: no IEND chunk)", path)
    if img.ndim == 3:
        img = img[..., 2::-1] if img.shape[2] >= 3 else img[..., 0]
    return np.ascontiguousarray(img)


def _png_complete(data: np.ndarray) -> bool:
    return bytes(data[-12:])[4:8] == b"IEND"


def _png_header_size(head: bytes, path) -> tuple[int, int]:
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise InputError("not a PNG file (bad signature or no IHDR header)", path)
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from the PNG header, without decoding (regular files only)."""
    with open_regular(path) as f:
        head = f.read(24)
    return _png_header_size(head, path)


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_header_size(data: bytes, path) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame marker, without decoding."""
    if data[:2] != b"\xff\xd8":
        raise InputError("not a JPEG file (bad signature)", path)
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise InputError("corrupt JPEG (no marker where one was expected)", path)
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                break
            h = int.from_bytes(data[i + 5 : i + 7], "big")
            w = int.from_bytes(data[i + 7 : i + 9], "big")
            return w, h
        if marker == 0xDA or seg < 2:
            break
        i += 2 + seg
    raise InputError("corrupt JPEG (no frame header)", path)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG from its header, without decoding."""
    with open_regular(path) as f:
        head = f.read(1 << 16)
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return _png_header_size(head, path)
    if head[:2] == b"\xff\xd8":
        return _jpeg_header_size(head, path)
    raise InputError("neither a PNG nor a JPEG file (bad signature)", path)


def read_image(path: str | Path, expect: tuple[int, int] | None = None) -> np.ndarray:
    """An RGB view as the capture holds it: PNG (8 or 16 bit, :func:`read_png`) or JPEG (8 bit,
    as phones save it; decoded, never re-encoded). RGB (H, W, 3) or gray (H, W). The header's
    size is checked before decoding, as :func:`read_png` does."""
    path = Path(path)
    raw = read_limited(path, IMAGE_LIMIT, "the image file")
    if raw[:8] == b"\x89PNG\r\n\x1a\n":
        return read_png(path, expect)
    w, h = _jpeg_header_size(raw, path)
    check_pixels(w, h, path)
    if expect is not None and (w, h) != tuple(expect):
        raise InputError(f"is {w}x{h} (W x H), expected {expect[0]}x{expect[1]}", path)
    img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("corrupt JPEG (cannot decode)", path)
    return np.ascontiguousarray(img[..., ::-1])


def exr_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from an OpenEXR header, without decoding the pixels."""
    with open_regular(path):
        pass  # a device or FIFO is refused before OpenEXR opens it
    try:
        (x0, y0), (x1, y1) = OpenEXR.File(str(path), header_only=True).header()["dataWindow"]
    except Exception as e:
        raise InputError(f"corrupt EXR ({e})", path) from None
    return int(x1 - x0 + 1), int(y1 - y0 + 1)


_HEADER = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}


def write_exr(path: str | Path, arr: np.ndarray, channels: tuple[str, ...] | None = None) -> None:
    """Write float32 map (H, W) [channel 'Z'] or (H, W, C) [channels given, default X, Y, ...].
    A map with an infinite or NaN value is refused (:class:`InputError` naming the file): every
    rigdata map says "unknown" with a finite code (0 for depth, outside the image for a warp),
    so a non-finite value is a computation gone wrong, never written, packed or reported."""
    path = Path(path)
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf: refused below
        arr = np.asarray(arr, dtype=np.float32)
    bad = int(np.count_nonzero(~np.isfinite(arr)))
    if bad:
        raise InputError(
            f"refused to write a map with {bad} infinite or NaN values (of {arr.size}): the inputs "
            "give no finite result (check the manifest's and the calibration's numbers)",
            path,
        )
    if arr.ndim == 2:
        chans = {(channels or ("Z",))[0]: np.ascontiguousarray(arr)}
    else:
        names = channels or ("X", "Y", "Z", "W")[: arr.shape[2]]
        chans = {n: np.ascontiguousarray(arr[..., i]) for i, n in enumerate(names)}
    tmp = _atomic_target(path)
    try:
        OpenEXR.File(dict(_HEADER), chans).write(str(tmp))
    except OSError:
        Path(tmp).unlink(missing_ok=True)
        raise
    except Exception as e:  # OpenEXR reports a failed write as a RuntimeError
        Path(tmp).unlink(missing_ok=True)
        raise InputError(
            f"cannot write the EXR ({str(e).strip()[:200]}; is the disk full or the folder read-only?)",
            path,
        ) from None
    os.replace(tmp, path)


def read_exr(path: str | Path) -> np.ndarray:
    """Read an EXR written by :func:`write_exr`: (H, W) for one channel, else (H, W, C)
    with channels in the order X, Y, Z, W (or alphabetical for other names)."""
    path = Path(path)
    check_pixels(*exr_size(path), path)
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        chans = f.channels()
    except Exception as e:  # OpenEXR raises plain RuntimeError on corrupt files
        raise InputError(f"corrupt EXR ({e})", path) from None
    order = ["X", "Y", "Z", "W"]
    names = sorted(chans, key=lambda n: (order.index(n) if n in order else 9, n))
    if len(names) == 1:
        return np.asarray(chans[names[0]].pixels, dtype=np.float32)
    return np.stack([np.asarray(chans[n].pixels, dtype=np.float32) for n in names], axis=-1)
