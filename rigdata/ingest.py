"""``rigdata import RAW -o CAPTURES``: raw phone output becomes validated captures.

``RAW/<phone>/<camera>/`` (see :mod:`rigdata.io.raw` for the files and camera2's conventions)
holds the frames of every phone's wide and tele camera, named by sensor timestamp (ns). The
frames are grouped into captures by time: one capture per frame of the centre phone's wide
camera (the leader; ``--center-phone``, by default the middle one of the sorted phone ids),
with every other camera's frame nearest to it after the per-phone clock offsets
(``--clock-offsets FILE``: JSON ``{phone: offset_ns}``, subtracted from that phone's
timestamps). Per group:

- a camera with no frame within 50 ms (or 10 x ``--max-sync-ms``) of the leader is a frame
  missing from the group: bad input, nothing is written;
- the spread (latest minus earliest frame) above ``--max-sync-ms`` refuses the group: it is
  recorded in ``CAPTURES/import.json`` (the phone farthest from the median, by how much) and
  the command exits 2; the other groups are imported;
- the spread, each frame's offset, exposure, ISO and rolling-shutter skew are written into the
  capture's ``metadata``.

The manifest's priors come from the metadata (:func:`rigdata.io.raw.camera2_camera`,
:func:`~rigdata.io.raw.camera2_pose`): each view's intrinsics with their lens model, each
tele's ``cam_from_rig`` relative to its phone's wide. Without intrinsics, the EXIF 35 mm focal
gives the focal prior (with a warning). RGB views are kept as they came: JPEG or PNG bytes are
copied, never re-encoded; an NV21 frame is converted (BT.601 full range) and written as PNG.
Dual-pixel halves are made linear (black level removed, white level to 65535) and written as
16-bit PNG; their grid's ``to_image`` comes from ``rigdata.dualPixel.toImage`` ({scale,
offset}) in the metadata, else the grid is taken to span the image (with a warning).

Everything is read and checked before anything is written (bad input is exit 2 naming the
file, with nothing written); each capture is written into a temporary folder, validated, and
renamed into place, so an interrupted import leaves no capture that looks complete.

Layer: with ``audit``, ``report`` and ``export`` (it uses ``io``).
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.io.atomic import claim_output_dir, clean_leftovers, tmp_path
from rigdata.io.capture import check_capture
from rigdata.io.images import check_pixels, image_size, read_png, write_png
from rigdata.io.jsonio import read_json, schema_errors, write_json
from rigdata.io.ownership import check_name, child
from rigdata.io.raw import (
    FRAME,
    camera2_camera,
    camera2_pose,
    exif_focal_px,
    linear_dual_pixel,
    meta_value,
    read_metadata,
    read_nv21,
    read_pgm16,
)

__all__ = ["ImportResult", "run", "MISSING_FRAME_NS"]

log = logging.getLogger(__name__)
ROLES = ("wide", "tele")
#: a camera's frame farther than this from the group's leader is missing from the group
MISSING_FRAME_NS = 50_000_000
#: a metadata focal more than this factor from the EXIF one is refused
EXIF_FOCAL_RATIO = 3.0


@dataclass
class Frame:
    ts: int  # sensor timestamp, ns (as named)
    image: Path | None = None
    meta: Path | None = None
    dp: dict = field(default_factory=dict)  # "left"/"right" -> PGM
    unknown: Path | None = None  # <ts>_unknown.png: the pixels to leave without ground truth


@dataclass
class ImportResult:
    out: Path
    captures: list[Path]
    refused: list[dict]


def _scan(raw: Path) -> dict[tuple[str, str], list[Frame]]:
    """Every camera's frames, by timestamp; bad layout is :class:`InputError`."""
    if not raw.is_dir():
        raise InputError("not a folder of phone output (RAW/<phone>/<camera>/)", raw)
    phones = sorted(p.name for p in raw.iterdir() if p.is_dir() and not p.name.startswith("."))
    if len(phones) < 2:
        raise InputError(f"{len(phones)} phone folder(s): a rig needs at least 2", raw)
    out = {}
    for ph in phones:
        check_name(ph, "the phone folder", raw / ph)
        for role in ROLES:
            d = raw / ph / role
            if not d.is_dir():
                raise InputError(f"phone {ph} has no {role} camera folder", d)
            frames: dict[int, Frame] = {}
            for f in sorted(d.iterdir()):
                if f.name.endswith(".yuv.txt"):
                    continue
                m = FRAME.match(f.name)
                if not m:
                    log.warning("import: %s: not a frame file, ignored", f)
                    continue
                ts, kind = int(m["ts"]), m["kind"]
                fr = frames.setdefault(ts, Frame(ts))
                if kind == ".json":
                    fr.meta = f
                elif kind == "_unknown.png":
                    fr.unknown = f
                elif kind.endswith(".pgm"):
                    fr.dp[kind[1:].removesuffix(".pgm")] = f
                elif fr.image is not None:
                    raise InputError(
                        f"two frames with timestamp {ts} ({fr.image.name}, {f.name})", f
                    )
                else:
                    fr.image = f
            for fr in frames.values():
                if fr.image is None:
                    raise InputError(f"frame {fr.ts} has no image", d)
                if fr.meta is None and fr.dp:
                    raise InputError(
                        f"frame {fr.ts} has dual-pixel halves but no metadata (.json) with their "
                        "black and white levels",
                        d,
                    )
            if not frames:
                raise InputError(f"phone {ph}'s {role} camera has no frames", d)
            out[(ph, role)] = sorted(frames.values(), key=lambda f: f.ts)
    return out


def _offsets(path: Path | None, phones: list[str]) -> dict[str, int]:
    if path is None:
        return dict.fromkeys(phones, 0)
    doc = read_json(path)  # bounded in size and depth, regular files only
    if not isinstance(doc, dict) or not all(isinstance(v, int) for v in doc.values()):
        raise InputError("clock offsets must be a JSON object of integer nanoseconds", path)
    unknown = sorted(set(doc) - set(phones))
    if unknown:
        raise InputError(f"clock offsets for phones not in RAW: {', '.join(unknown)}", path)
    return {p: int(doc.get(p, 0)) for p in phones}


def _group(frames, centre: str, offsets: dict[str, int], max_sync_ns: int) -> tuple[list, list]:
    """``(groups, refused)``: each group maps (phone, role) -> Frame around a leader frame."""
    tol = max(MISSING_FRAME_NS, 10 * max_sync_ns)
    corrected = {
        cam: np.array([f.ts - offsets[cam[0]] for f in fs], np.int64) for cam, fs in frames.items()
    }
    groups, refused = [], []
    for lead in frames[(centre, "wide")]:
        t0 = lead.ts - offsets[centre]
        g = {}
        for cam, fs in frames.items():
            i = int(np.argmin(np.abs(corrected[cam] - t0)))
            if abs(int(corrected[cam][i]) - t0) > tol:
                raise InputError(
                    f"no {cam[1]} frame of phone {cam[0]} within {tol / 1e6:.0f} ms of the leader's "
                    f"frame {lead.ts}: a frame is missing from that group",
                    lead.image,
                )
            g[cam] = fs[i]
        times = {cam: g[cam].ts - offsets[cam[0]] for cam in g}
        spread = max(times.values()) - min(times.values())
        if spread > max_sync_ns:
            med = float(np.median(list(times.values())))
            worst = max(times, key=lambda c: abs(times[c] - med))
            refused.append(
                {
                    "leader_timestamp_ns": lead.ts,
                    "spread_ms": spread / 1e6,
                    "phone": worst[0],
                    "camera": worst[1],
                    "off_median_ms": (times[worst] - med) / 1e6,
                }
            )
            log.error(
                "import: the group of leader frame %d spreads over %.3f ms (> %.3f ms): phone %s "
                "is %.3f ms off the median; refused",
                lead.ts,
                spread / 1e6,
                max_sync_ns / 1e6,
                worst[0],
                (times[worst] - med) / 1e6,
            )
            continue
        groups.append((lead, g, times, spread))
    return groups, refused


def _view(cam, fr: Frame, meta: dict) -> tuple[dict, int, int]:
    """The manifest view of one frame (without its dual-pixel pair) and its image size."""
    ph, role = cam
    if fr.image.suffix == ".yuv":
        rgb, _ = read_nv21(fr.image)
        h, w = rgb.shape[:2]
        name = f"images/{ph}_{role}.png"
    else:
        w, h = image_size(fr.image)
        check_pixels(w, h, fr.image)  # from the header: an oversized frame is never decoded
        name = f"images/{ph}_{role}{'.jpg' if fr.image.suffix in ('.jpg', '.jpeg') else '.png'}"
    if fr.meta is None:
        log.warning("import: frame %s has no camera metadata", fr.image)
    st = meta_value(meta, "SENSOR_TIMESTAMP", fr.meta)
    if st is not None and int(st) != fr.ts:
        raise InputError(f"SENSOR_TIMESTAMP {st} differs from the file name's {fr.ts}", fr.meta)
    prior = camera2_camera(meta, w, h, fr.meta)
    exif = exif_focal_px(fr.image, w) if fr.image.suffix in (".jpg", ".jpeg") else None
    if prior is None and exif:
        log.warning(
            "import: %s: no LENS_INTRINSIC_CALIBRATION; the EXIF focal is the prior", fr.meta
        )
        prior = {
            "model": "PINHOLE",
            "width": w,
            "height": h,
            "params": [exif, exif, (w - 1) / 2, (h - 1) / 2],
        }
    if prior is not None and exif:
        f = prior["params"][0]
        if not 1 / EXIF_FOCAL_RATIO <= f / exif <= EXIF_FOCAL_RATIO:
            raise InputError(
                f"the metadata focal length {f:.0f} px is {f / exif:.1f}x the EXIF one ({exif:.0f} px)",
                fr.meta,
            )
    view = {
        "id": f"{ph}_{role}",
        "phone": ph,
        "camera": role,
        "image": name,
        "width": w,
        "height": h,
        "bit_depth": 8,
    }
    if prior is not None:
        view["prior_intrinsics"] = prior
    return view, w, h


def _dual_pixel(cam, fr: Frame, meta: dict, w: int, h: int) -> tuple[dict, dict] | None:
    """The view's dual-pixel block and its two linear halves, or None without PGMs."""
    if not fr.dp:
        return None
    if set(fr.dp) != {"left", "right"}:
        raise InputError(f"frame {fr.ts} has one dual-pixel half only", fr.image)
    halves = {k: linear_dual_pixel(read_pgm16(p), meta, p) for k, p in fr.dp.items()}
    if halves["left"].shape != halves["right"].shape:
        raise InputError(
            f"the dual-pixel halves differ in size ({halves['left'].shape} vs {halves['right'].shape})",
            fr.dp["right"],
        )
    hd, wd = halves["left"].shape
    ti = meta.get("rigdata.dualPixel.toImage")
    if isinstance(ti, dict) and "scale" in ti and "offset" in ti:
        to_image = {
            "scale": [float(v) for v in ti["scale"]],
            "offset": [float(v) for v in ti["offset"]],
        }
    else:
        sx, sy = w / wd, h / hd
        log.warning(
            "import: %s: no rigdata.dualPixel.toImage; the dual-pixel grid is taken to span the image",
            fr.meta,
        )
        to_image = {"scale": [sx, sy], "offset": [(sx - 1) / 2, (sy - 1) / 2]}
    ph, role = cam
    block = {
        "a": f"dp/{ph}_{role}_a.png",
        "b": f"dp/{ph}_{role}_b.png",
        "split_axis": str(meta.get("rigdata.dualPixel.splitAxis", "y")),
        "width": wd,
        "height": hd,
        "bit_depth": 16,
        "to_image": to_image,
    }
    return block, {"a": halves["left"], "b": halves["right"]}


def _unknown_mask(path: Path, w: int, h: int) -> Path:
    """A frame's ``<ts>_unknown.png``, checked before anything is written: a single-channel
    8-bit PNG of the frame's size (its bytes are copied as they are)."""
    mask = read_png(path, expect=(w, h))
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise InputError(
            f"an unknown mask must be a single-channel 8-bit PNG, not {mask.dtype} with shape "
            f"{mask.shape}",
            path,
        )
    return path


def _plan(prefix: str, centre: str, lead: Frame, g: dict, times: dict, spread: int) -> dict:
    """Everything one capture needs, read and checked: manifest, files to copy or write."""
    cid = check_name(f"{prefix}-{lead.ts // 1_000_000}", "the capture id")
    views, files, frames_md, poses = [], {}, {}, {}
    for cam in sorted(g):
        fr = g[cam]
        meta = read_metadata(fr.meta) if fr.meta is not None else {}
        view, w, h = _view(cam, fr, meta)
        files[view["image"]] = fr.image
        dp = _dual_pixel(cam, fr, meta, w, h)
        if dp is not None:
            view["dual_pixel"], halves = dp
            files[view["dual_pixel"]["a"]], files[view["dual_pixel"]["b"]] = (
                halves["a"],
                halves["b"],
            )
        if fr.unknown is not None:
            view["unknown_mask"] = f"masks/{view['id']}.png"
            files[view["unknown_mask"]] = _unknown_mask(fr.unknown, w, h)
        views.append(view)
        pose = camera2_pose(meta, fr.meta)
        if pose is not None:
            poses[cam] = pose
        frames_md[view["id"]] = {
            "timestamp_ns": fr.ts,
            "offset_ms": (times[cam] - times[(centre, "wide")]) / 1e6,  # after the clock offsets
            "exposure_time_ns": meta_value(meta, "SENSOR_EXPOSURE_TIME", fr.meta),
            "iso": meta_value(meta, "SENSOR_SENSITIVITY", fr.meta),
            "rolling_shutter_skew_ns": meta_value(meta, "SENSOR_ROLLING_SHUTTER_SKEW", fr.meta),
        }
    phones = []
    for ph in sorted({c[0] for c in g}):
        entry = {"id": ph}
        w, t = poses.get((ph, "wide")), poses.get((ph, "tele"))
        if w and t:
            if w[0] != t[0]:
                raise InputError(
                    f"phone {ph}'s cameras name different pose references ({w[0]}, {t[0]})",
                    g[(ph, "tele")].meta,
                )
            tele_from_wide = t[1] @ w[1].inverse()
            entry["cam_from_rig"] = {
                "wide": {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]},
                "tele": tele_from_wide.to_json(),
            }
        phones.append(entry)
    manifest = {
        "schema_version": "1.0",
        "capture_id": cid,
        "views": views,
        "rig": {"center_phone": centre, "phones": phones},
        "metadata": {
            "source": "rig",
            "device": "five-phone rig (rigdata import)",
            "sync": {"spread_ms": spread / 1e6, "leader": f"{centre}_wide"},
            "frames": frames_md,
        },
    }
    errs = schema_errors(manifest, "capture")
    if errs:  # before anything is written
        raise InputError(f"the capture of this frame would not validate: {errs[0]}", lead.image)
    return {"id": cid, "manifest": manifest, "files": files}


def _write(out: Path, plan: dict) -> Path:
    """One capture into a temporary folder, validated, renamed into place."""
    final = child(out, plan["id"], "the capture id")
    if final.exists():
        raise InputError("a capture of this id exists already: import into another folder", final)
    clean_leftovers(final)
    tmp = tmp_path(final)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        for rel, src in plan["files"].items():
            dst = tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(src, np.ndarray):
                write_png(dst, src)
            elif src.suffix == ".yuv":
                write_png(dst, read_nv21(src)[0])
            else:
                shutil.copyfile(src, dst)  # the bytes as the phone wrote them: no re-encode
        write_json(tmp / "capture.json", plan["manifest"])
        _, problems = check_capture(tmp)
        errors = [p for p in problems if p.severity == "error"]
        if errors:
            raise InputError(
                "the imported capture does not validate: " + "; ".join(str(p) for p in errors[:3]),
                final,
            )
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def run(
    raw: str | Path,
    out: str | Path,
    max_sync_ms: float = 1.0,
    clock_offsets: str | Path | None = None,
    center_phone: str | None = None,
    prefix: str | None = None,
) -> ImportResult:
    """Import ``raw`` into ``out`` (see the module doc). Returns the captures written and the
    groups refused for their spread."""
    raw, out = Path(raw), Path(out)
    if not 0 < max_sync_ms <= 1000:
        raise InputError(f"--max-sync-ms {max_sync_ms}: must be within 0..1000")
    frames = _scan(raw)
    phones = sorted({c[0] for c in frames})
    centre = center_phone or phones[len(phones) // 2]
    if centre not in phones:
        raise InputError(
            f"--center-phone {centre}: not a phone folder of RAW ({', '.join(phones)})", raw
        )
    offsets = _offsets(Path(clock_offsets) if clock_offsets else None, phones)
    groups, refused = _group(frames, centre, offsets, int(round(max_sync_ms * 1e6)))
    prefix = check_name(prefix or raw.name, "the capture id prefix (--prefix)")
    plans = [_plan(prefix, centre, *grp) for grp in groups]  # every frame read and checked
    ids = [p["id"] for p in plans]
    if len(set(ids)) != len(ids):
        raise InputError("two groups in one millisecond: their capture ids would collide", raw)
    claim_output_dir(out, "captures", "the capture folder (import -o)")
    written = [_write(out, p) for p in plans]
    write_json(
        out / "import.json",
        {
            "created_by": "rigdata import",
            "raw": str(raw),
            "max_sync_ms": max_sync_ms,
            "imported": ids,
            "refused": refused,
        },
    )
    return ImportResult(out, written, refused)
