"""``calibration.json`` (schema ``calibration``): reading with plausibility checks, and writing.

Written by ``rigdata sfm`` (``WORK/sfm/calibration.json``) and by the simulator
(``truth/calibration.json``); accepted by ``--calibration`` and ``sfm.calibration_file``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import Camera, Pose, camera_from_json
from rigdata.io.capture import Capture
from rigdata.io.jsonio import read_json, validate_or_raise

__all__ = [
    "load_calibration",
    "calibration_doc",
    "check_baselines",
    "check_calibration_views",
    "MIN_BASELINE_M",
]

# a calibration whose cameras are all closer together than this cannot triangulate anything:
# every depth looks consistent (a calibration with every camera at one pose gave 98.5 %
# "confident" pixels at 0.2 m). A phone's own wide<->tele offset is 1-2 cm.
MIN_BASELINE_M = 0.005


def check_baselines(
    views: dict[str, tuple[Camera, Pose]], min_baseline_m: float = MIN_BASELINE_M
) -> str | None:
    """Why the camera centres cannot support multi-view stereo (all pairwise baselines below
    ``min_baseline_m``), or None."""
    if len(views) < 2 or min_baseline_m <= 0:
        return None
    c = np.array([p.center for _, p in views.values()])
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    longest = float(d.max())
    if not np.isfinite(longest) or longest < min_baseline_m:
        return (
            f"every camera centre is within {1000 * longest:.3g} mm of the others (< {1000 * min_baseline_m:.3g} mm): "
            "no baseline to triangulate with"
        )
    return None


def load_calibration(
    path: str | Path,
    cap: Capture | None = None,
    check_capture_id: bool = True,
    min_baseline_m: float = MIN_BASELINE_M,
) -> dict[str, tuple[Camera, Pose]]:
    """Read and check a calibration file; returns ``{view_id: (camera, cam_from_world)}``.

    Raises :class:`InputError` on schema violations, NaNs, non-unit quaternions, non-positive
    focal lengths, coincident cameras (every baseline below ``min_baseline_m``; 0 = no check),
    and, with ``cap``: views it lacks, image sizes that differ, and (``check_capture_id``) a
    ``capture_id`` other than the capture's.
    """
    path = Path(path)
    doc = read_json(path)
    validate_or_raise(doc, "calibration", path)
    out = {}
    for vid, d in doc["views"].items():
        q = np.asarray(d["cam_from_world"]["rotation"], float)
        if abs(np.linalg.norm(q) - 1) > 1e-3:
            raise InputError(
                f"view {vid}: rotation quaternion has norm {np.linalg.norm(q):.4f}", path
            )
        try:
            cam = camera_from_json(d["intrinsics"])
        except ValueError as e:
            raise InputError(f"view {vid}: {e}", path) from None
        if cam.pinhole.fx <= 0 or cam.pinhole.fy <= 0:
            raise InputError(f"view {vid}: focal length must be positive", path)
        out[vid] = (cam, Pose.from_json(d["cam_from_world"]))
    if cap is not None:
        other = doc.get("capture_id")
        if check_capture_id and other is not None and other != cap.capture_id:
            raise InputError(
                f"this calibration is of capture {other!r}, not {cap.capture_id!r}; if the rig is the same "
                "and was not moved, set sfm.calibration_any_capture = true",
                path,
            )
    return check_calibration_views(out, cap, path, min_baseline_m)


def check_calibration_views(
    views: dict[str, tuple[Camera, Pose]],
    cap: Capture | None,
    path: Path,
    min_baseline_m: float = MIN_BASELINE_M,
) -> dict[str, tuple[Camera, Pose]]:
    """The checks every calibration passes, whatever its file format: with ``cap``, a camera
    for every view at the image's size (returned in the capture's view order); and a baseline
    to triangulate with. Raises :class:`InputError` naming ``path``."""
    if cap is not None:
        missing = [v.id for v in cap.views if v.id not in views]
        if missing:
            raise InputError(f"no calibration for views {', '.join(missing)}", path)
        for v in cap.views:
            c = views[v.id][0]
            if (c.width, c.height) != (v.width, v.height):
                raise InputError(
                    f"view {v.id}: calibration is for {c.width}x{c.height}, the image is {v.width}x{v.height}",
                    path,
                )
        views = {v.id: views[v.id] for v in cap.views}
    why = check_baselines(views, min_baseline_m)
    if why:
        raise InputError(why, path)
    return views


def calibration_doc(
    cap: Capture,
    views: dict[str, tuple[Camera, Pose]],
    source: str,
    stats: dict | None = None,
) -> dict:
    """The ``calibration.json`` document of ``views`` (``source``: sfm | user | simulator)."""
    cfr: dict[str, dict] = {}
    for phone in sorted({v.phone for v in cap.views}):
        wide = cap.phone_view(phone, "wide")
        for role in ("wide", "tele"):
            v = cap.phone_view(phone, role)
            if v is None or v.id not in views:
                continue
            if wide is not None and wide.id in views:
                rel = views[v.id][1] @ views[wide.id][1].inverse()
            else:
                rel = Pose.identity()
            cfr.setdefault(phone, {})[role] = rel.to_json()
    doc = {
        "schema_version": "1.0",
        "capture_id": cap.capture_id,
        "source": source,
        "views": {
            v.id: {
                "phone": v.phone,
                "camera": v.camera,
                "intrinsics": views[v.id][0].to_json(),
                "cam_from_world": views[v.id][1].to_json(),
            }
            for v in cap.views
            if v.id in views
        },
        "rig": {"cam_from_rig": cfr},
    }
    if stats:
        doc["stats"] = stats
    return doc
