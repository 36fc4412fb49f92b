"""Capture directories: the manifest (``capture.json``) and its files.

See ``schemas/capture.schema.json`` for the manifest. :func:`load_capture`
gives a typed :class:`Capture`; :func:`check_capture` lists every problem of a
capture directory (used by ``rigdata validate`` and by every stage before it
starts).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import Camera, Pose, camera_from_json
from rigdata.io.images import image_size, png_size, read_image, read_png
from rigdata.io.jsonio import read_json, schema_errors

__all__ = [
    "ValidationReport",
    "validate",
    "DualPixel",
    "View",
    "Capture",
    "Problem",
    "load_capture",
    "check_capture",
    "capture_inputs",
    "frame_number",
    "MANIFEST",
]

MANIFEST = "capture.json"


def frame_number(metadata: dict, view_id: str, key: str) -> float | None:
    """``metadata.frames.<view_id>.<key>`` (a view's recorded timing: ``offset_ms``,
    ``exposure_time_ns``, ``rolling_shutter_skew_ns``, as ``rigdata import`` and ``rigdata
    simulate --realism`` write them) as a float where it is a finite number (not a bool), else
    None: whatever a manifest holds there, never an exception."""
    frames = metadata.get("frames") if isinstance(metadata, dict) else None
    f = frames.get(view_id) if isinstance(frames, dict) else None
    x = f.get(key) if isinstance(f, dict) else None
    ok = isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    return float(x) if ok else None


@dataclass(frozen=True)
class DualPixel:
    """Dual-pixel half images of a wide view on their own grid.

    ``image_xy = scale * dp_xy + offset`` maps DP pixel-centre coordinates to
    the wide image's pixel-centre coordinates.
    """

    a: Path
    b: Path
    split_axis: str
    width: int
    height: int
    scale: tuple[float, float]
    offset: tuple[float, float]

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """DP coords (..., 2) -> wide image coords (..., 2)."""
        return xy * np.asarray(self.scale) + np.asarray(self.offset)

    def from_image(self, xy: np.ndarray) -> np.ndarray:
        """Wide image coords (..., 2) -> DP coords (..., 2)."""
        return (xy - np.asarray(self.offset)) / np.asarray(self.scale)


@dataclass(frozen=True)
class View:
    id: str
    phone: str
    camera: str  # "wide" | "tele"
    image: Path
    width: int
    height: int
    bit_depth: int | None = None
    dual_pixel: DualPixel | None = None
    prior: Camera | None = None
    # a single-channel PNG of the image's size whose non-zero pixels the ground truth must
    # leave unknown (glass, mirrors, screens: what the confidence cannot catch; issue 26)
    unknown_mask: Path | None = None


@dataclass(frozen=True)
class Capture:
    root: Path
    capture_id: str
    views: tuple[View, ...]
    center_phone: str
    cam_from_rig: dict[str, dict[str, Pose]] = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    # views whose image is blank (near-constant): left out of every stage
    blank: tuple[str, ...] = ()

    def usable(self) -> Capture:
        """The capture without its blank views (what SfM and MVS work on)."""
        if not self.blank:
            return self
        return dataclasses.replace(
            self, views=tuple(v for v in self.views if v.id not in self.blank)
        )

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def view(self, view_id: str) -> View:
        for v in self.views:
            if v.id == view_id:
                return v
        raise KeyError(view_id)

    def phone_view(self, phone: str, role: str) -> View | None:
        return next((v for v in self.views if v.phone == phone and v.camera == role), None)


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a capture: the file and what is wrong."""

    path: str
    message: str
    severity: str = "error"  # "error" | "warning"

    def __str__(self) -> str:
        return f"{self.severity}: {self.path}: {self.message}"


def _parse(root: Path, doc: dict) -> Capture:
    views = []
    for v in doc["views"]:
        dp = None
        if "dual_pixel" in v:
            d = v["dual_pixel"]
            dp = DualPixel(
                a=root / d["a"],
                b=root / d["b"],
                split_axis=d["split_axis"],
                width=d["width"],
                height=d["height"],
                scale=tuple(d["to_image"]["scale"]),
                offset=tuple(d["to_image"]["offset"]),
            )
        prior = camera_from_json(v["prior_intrinsics"]) if "prior_intrinsics" in v else None
        views.append(
            View(
                v["id"],
                v["phone"],
                v["camera"],
                root / v["image"],
                v["width"],
                v["height"],
                v.get("bit_depth"),
                dp,
                prior,
                root / v["unknown_mask"] if "unknown_mask" in v else None,
            )
        )
    cfr = {
        p["id"]: {role: Pose.from_json(pose) for role, pose in p.get("cam_from_rig", {}).items()}
        for p in doc["rig"]["phones"]
    }
    return Capture(
        root,
        doc["capture_id"],
        tuple(views),
        doc["rig"]["center_phone"],
        cfr,
        doc.get("metadata", {}),
    )


_ID = re.compile(r"[A-Za-z0-9_-]+")
# a view whose grey levels vary less than this (8-bit units, standard deviation) is blank: an
# all-black frame from a failed exposure halved every other view's coverage (57.9 % -> 28.5 %)
BLANK_STD = 1.0


def _structure_problems(root: Path, doc: dict) -> list[Problem]:
    """Cross-field checks the schema cannot express: ids, the files the manifest names, each
    view against the rig, the rig itself."""
    m = str(root / MANIFEST)
    phones = [p["id"] for p in doc["rig"]["phones"]]
    return (
        _id_problems(m, doc)
        + _file_ref_problems(root, doc)
        + _view_problems(m, doc, phones)
        + _rig_problems(m, doc, phones)
    )


def _id_problems(m: str, doc: dict) -> list[Problem]:
    """Ids that are not plain names, and duplicate views or roles."""
    out: list[Problem] = []
    # JSON Schema's "^...$" lets a trailing newline through under Python's re: check whole ids here
    if not _ID.fullmatch(doc["capture_id"]):
        out.append(
            Problem(
                m,
                f"capture_id {doc['capture_id']!r}: only letters, digits, '_' and '-' (it names tar members)",
            )
        )
    for what, idv in [("view id", v["id"]) for v in doc["views"]] + [
        ("phone id", p["id"]) for p in doc["rig"]["phones"]
    ]:
        if not _ID.fullmatch(idv):
            out.append(Problem(m, f"{what} {idv!r}: only letters, digits, '_' and '-'"))
    ids = [v["id"] for v in doc["views"]]
    for dup in sorted({i for i in ids if ids.count(i) > 1}):
        out.append(Problem(m, f"view id {dup!r} is listed more than once"))
    roles = [(v["phone"], v["camera"]) for v in doc["views"]]
    for phone, role in sorted({r for r in roles if roles.count(r) > 1}):
        out.append(
            Problem(
                m,
                f"phone {phone!r} has more than one {role} view (one wide and one tele per phone)",
            )
        )
    return out


def _file_ref_problems(root: Path, doc: dict) -> list[Problem]:
    """Files named by the manifest that lie outside the capture, or that two entries share."""
    out: list[Problem] = []
    files: dict[str, str] = {}
    for v in doc["views"]:
        refs = [(v["image"], f"the image of view {v['id']!r}")]
        if "dual_pixel" in v:
            refs += [
                (v["dual_pixel"]["a"], f"dual-pixel half a of view {v['id']!r}"),
                (v["dual_pixel"]["b"], f"dual-pixel half b of view {v['id']!r}"),
            ]
        if "unknown_mask" in v:
            refs.append((v["unknown_mask"], f"the unknown mask of view {v['id']!r}"))
        for rel, what in refs:
            p = root / rel
            try:
                real = p.resolve()
            except (OSError, RuntimeError):
                out.append(Problem(str(p), f"{what}: cannot resolve the path (a link loop?)"))
                continue
            if Path(rel).is_absolute() or root.resolve() not in real.parents:
                out.append(
                    Problem(
                        str(p),
                        f"{what} lies outside the capture folder (an absolute path, '..' or a link out)",
                    )
                )
            key = str(real)
            if key in files:
                out.append(Problem(str(p), f"{what} is the same file as {files[key]}"))
            else:
                files[key] = what
    return out


def _view_problems(m: str, doc: dict, phones: list[str]) -> list[Problem]:
    """Each view against the rig: its phone listed, its prior intrinsics' size and focal, its
    dual-pixel pair."""
    out: list[Problem] = []
    for v in doc["views"]:
        if v["phone"] not in phones:
            out.append(
                Problem(
                    m,
                    f"view {v['id']!r} names phone {v['phone']!r}, which rig.phones does not list",
                )
            )
        pr = v.get("prior_intrinsics")
        if pr and (pr["width"], pr["height"]) != (v["width"], v["height"]):
            out.append(
                Problem(
                    m,
                    f"view {v['id']!r}: prior_intrinsics are for {pr['width']}x{pr['height']}, "
                    f"the image is {v['width']}x{v['height']}",
                )
            )
        if pr and pr["params"][0] <= 0:
            out.append(Problem(m, f"view {v['id']!r}: prior focal length must be positive"))
        if "dual_pixel" in v:
            out += _dual_pixel_problems(m, v)
    return out


def _dual_pixel_problems(m: str, v: dict) -> list[Problem]:
    """A view's dual-pixel declaration: on a wide camera, with a grid that maps inside the image."""
    out: list[Problem] = []
    d = v["dual_pixel"]
    if v["camera"] != "wide":
        out.append(
            Problem(
                m,
                f"view {v['id']!r}: dual pixels are declared on a {v['camera']} camera",
                "warning",
            )
        )
    sx, sy = d["to_image"]["scale"]
    ox, oy = d["to_image"]["offset"]
    if sx <= 0 or sy <= 0:
        out.append(Problem(m, f"view {v['id']!r}: dual_pixel.to_image.scale must be positive"))
    else:
        x1, y1 = sx * (d["width"] - 1) + ox, sy * (d["height"] - 1) + oy
        if ox < -0.5 or oy < -0.5 or x1 > v["width"] - 0.5 or y1 > v["height"] - 0.5:
            out.append(
                Problem(
                    m,
                    f"view {v['id']!r}: the dual-pixel grid maps outside the "
                    f"{v['width']}x{v['height']} image ({ox:.1f},{oy:.1f})..({x1:.1f},{y1:.1f})",
                )
            )
    return out


def _rig_problems(m: str, doc: dict, phones: list[str]) -> list[Problem]:
    """The rig: its centre phone listed with a wide and a tele view, unit rotation quaternions."""
    out: list[Problem] = []
    if doc["rig"]["center_phone"] not in phones:
        out.append(
            Problem(m, f"rig.center_phone {doc['rig']['center_phone']!r} is not in rig.phones")
        )
    else:
        roles = {v["camera"] for v in doc["views"] if v["phone"] == doc["rig"]["center_phone"]}
        if roles != {"wide", "tele"}:
            out.append(
                Problem(
                    m,
                    "the centre phone lacks a wide and a tele view: `rigdata rectify` will not run",
                    "warning",
                )
            )
    for p in doc["rig"]["phones"]:
        for role, pose in p.get("cam_from_rig", {}).items():
            n = float(np.linalg.norm(pose["rotation"]))
            if abs(n - 1) > 1e-3:
                out.append(
                    Problem(
                        m,
                        f"rig phone {p['id']!r} cam_from_rig.{role}: rotation quaternion has norm {n:.4f}, not 1",
                    )
                )
    return out


#: the most views a capture may have (schemas/capture.schema.json says the same)
MAX_VIEWS = 64


def _is_blank(img: np.ndarray) -> bool:
    """Near-constant content: grey standard deviation below :data:`BLANK_STD` (8-bit units)."""
    g = img.astype(np.float32)
    if img.dtype == np.uint16:
        g /= 257.0
    if g.ndim == 3:
        g = g.mean(axis=2)
    return float(g[::2, ::2].std()) < BLANK_STD


def _file_problems(cap: Capture, blank: list[str]) -> list[Problem]:
    out: list[Problem] = []

    def check_png(path: Path, w: int, h: int, what: str, bits: int | None, gray: bool | None):
        rgb = gray is False  # an RGB view: PNG or JPEG; dual-pixel halves: 16-bit PNG
        try:  # the size from the header first: a mis-sized or oversized image is never decoded
            hw, hh = image_size(path) if rgb else png_size(path)
            if (hw, hh) != (w, h):
                out.append(Problem(str(path), f"{what} is {hw}x{hh}, the manifest says {w}x{h}"))
                return None
            img = read_image(path, expect=(w, h)) if rgb else read_png(path, expect=(w, h))
        except InputError as e:
            out.append(Problem(str(path), str(e).removeprefix(f"{path}: ")))
            return None
        if bits is not None and img.dtype != (np.uint16 if bits == 16 else np.uint8):
            out.append(
                Problem(
                    str(path), f"{what} is {8 * img.itemsize}-bit, the manifest says {bits}-bit"
                )
            )
        if gray is True and img.ndim != 2:
            out.append(Problem(str(path), f"{what} must be single-channel"))
        if gray is False and img.ndim != 3:
            out.append(Problem(str(path), f"{what} must be RGB"))
        return img

    for v in cap.views:
        img = check_png(v.image, v.width, v.height, f"image of view {v.id}", v.bit_depth, False)
        if img is not None and _is_blank(img):
            blank.append(v.id)
            out.append(
                Problem(
                    str(v.image),
                    f"the image of view {v.id} is blank (near-constant, grey std < {BLANK_STD:g}): "
                    "it is left out of sfm, mvs and confidence",
                    "warning",
                )
            )
        if v.unknown_mask is not None:
            out += _mask_problems(v, check_png)
        if v.dual_pixel:
            dp = v.dual_pixel
            halves = []
            for half, p in (("a", dp.a), ("b", dp.b)):
                if not p.is_file():
                    out.append(
                        Problem(
                            str(p), f"dual-pixel half {half} of view {v.id} is declared but missing"
                        )
                    )
                else:
                    halves.append(
                        check_png(
                            p,
                            dp.width,
                            dp.height,
                            f"dual-pixel half {half} of view {v.id}",
                            16,
                            True,
                        )
                    )
            if (
                len(halves) == 2
                and all(h is not None for h in halves)
                and halves[0].shape == halves[1].shape
                and np.array_equal(halves[0], halves[1])
            ):
                out.append(
                    Problem(
                        str(dp.b),
                        f"dual-pixel halves a and b of view {v.id} are identical: no dual-pixel signal",
                    )
                )
    return out


def _mask_problems(v: View, check_png) -> list[Problem]:
    """A view's unknown mask: present, a single-channel 8-bit PNG of the image's size, not
    covering the whole image (a warning: the view would give no ground truth)."""
    p = v.unknown_mask
    if not p.is_file():
        return [Problem(str(p), f"the unknown mask of view {v.id} is declared but missing")]
    out: list[Problem] = []
    mask = check_png(p, v.width, v.height, f"unknown mask of view {v.id}", None, True)
    if mask is not None and mask.dtype != np.uint8:
        out.append(Problem(str(p), f"the unknown mask of view {v.id} must be 8-bit, not 16-bit"))
    elif mask is not None and mask.ndim == 2 and np.all(mask > 0):
        out.append(
            Problem(
                str(p),
                f"the unknown mask of view {v.id} covers every pixel: the view gets no ground truth",
                "warning",
            )
        )
    return out


def check_capture(
    root: str | Path, check_files: bool = True
) -> tuple[Capture | None, list[Problem]]:
    """Every problem of a capture directory; the parsed capture when the manifest is usable."""
    root = Path(root)
    mpath = root / MANIFEST
    if not root.is_dir():
        return None, [Problem(str(root), "not a directory")]
    try:
        doc = read_json(mpath)
    except InputError as e:
        return None, [Problem(str(mpath), str(e).removeprefix(f"{mpath}: "))]
    views = doc.get("views") if isinstance(doc, dict) else None
    if isinstance(views, list) and len(views) > MAX_VIEWS:  # before the schema walks them all
        return None, [
            Problem(str(mpath), f"{len(views)} views: rigdata takes at most {MAX_VIEWS} a capture")
        ]
    errs = schema_errors(doc, "capture")
    if errs:
        return None, [Problem(str(mpath), f"schema: {e}") for e in errs]
    problems = _structure_problems(root, doc)
    try:
        cap = _parse(root, doc)
    except (ValueError, KeyError) as e:  # e.g. intrinsics the schema let through
        return None, problems + [Problem(str(mpath), f"cannot read the manifest: {e}")]
    if check_files:
        blank: list[str] = []
        problems += _file_problems(cap, blank)
        cap = dataclasses.replace(cap, blank=tuple(blank))
    return cap, problems


def load_capture(root: str | Path, check_files: bool = True) -> Capture:
    """Parse and check a capture; raise :class:`InputError` listing every error."""
    cap, problems = check_capture(root, check_files)
    errors = [p for p in problems if p.severity == "error"]
    if errors or cap is None:
        raise InputError("invalid capture:\n  " + "\n  ".join(str(p) for p in errors), Path(root))
    return cap


def capture_inputs(cap: Capture) -> dict[str, Path]:
    """The capture files a stage depends on (for its record): the manifest, the RGB images and
    the unknown masks."""
    d = {"capture/capture.json": cap.manifest_path}
    for v in cap.views:
        for p in (v.image, v.unknown_mask):
            if p is not None:
                d[f"capture/{p.relative_to(cap.root).as_posix()}"] = p
    return d


@dataclass(frozen=True)
class ValidationReport:
    """What ``rigdata validate`` found in a capture folder: the parsed capture (None when the
    manifest is unusable) and every problem, errors and warnings."""

    capture_dir: Path
    capture: Capture | None
    problems: tuple[Problem, ...]

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def ok(self) -> bool:
        return self.capture is not None and not self.errors


def validate(capture_dir: str | Path) -> ValidationReport:
    """``rigdata validate``: check a capture folder against its contract (the manifest against
    ``schemas/capture.schema.json``, cross-field consistency, every referenced file present and
    decodable, image sizes and bit depths as the manifest says, dual-pixel pairs present).
    Every problem is reported, not only the first; never raises on bad input."""
    cap, problems = check_capture(capture_dir)
    return ValidationReport(Path(capture_dir), cap, tuple(problems))
