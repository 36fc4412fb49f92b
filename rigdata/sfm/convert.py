"""Conversions between rigdata and COLMAP: pixel coordinates (the +-0.5 of :func:`colmap_pixel`,
the one place it happens), cameras, poses, names; the model writer."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from rigdata.geometry.camera import Camera, Pose, camera_from_json
from rigdata.io.capture import Capture, View

log = logging.getLogger(__name__)


def colmap_name(v: View) -> str:
    """COLMAP image name of a view: ``<phone>/<role>/frame.png``."""
    return f"{v.phone}/{v.camera}/frame.png"


def rigid(p: Pose):
    import pycolmap

    return pycolmap.Rigid3d(pycolmap.Rotation3d(p.R), np.asarray(p.t, float))


def pose(r) -> Pose:
    return Pose(np.asarray(r.rotation.matrix()), np.asarray(r.translation, float))


#: where each camera model keeps its principal point among COLMAP's parameters
_PP_INDEX = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 1, "RADIAL": 1, "OPENCV": 2}


#: COLMAP's coordinate of rigdata's pixel centre 0: COLMAP puts the top-left pixel's corner at 0
_HALF = 0.5


def colmap_pixel(x, *, to_colmap: bool):
    """A pixel coordinate (a float or an array of them, x or y) converted between rigdata's
    convention (pixel centres at integers) and COLMAP's (the top-left corner at 0): ``+0.5``
    into COLMAP, ``-0.5`` out of it. The one place this conversion happens: principal points,
    keypoints and observations all pass through it."""
    return x + _HALF if to_colmap else x - _HALF


def _colmap_params(model: str, intr: np.ndarray, prob, i: int) -> list[float]:
    """COLMAP parameters of camera ``i`` after the adjustment: ``intr`` (f, cx, cy, k1, k2) in
    rigdata's convention, the held aspect ratio and tangential terms from ``prob``."""
    f, cx, cy, k1, k2 = (float(v) for v in intr)
    fy = f * float(prob.aspect[i])
    p1, p2 = (float(v) for v in prob.tangential[i])
    cx, cy = colmap_pixel(cx, to_colmap=True), colmap_pixel(cy, to_colmap=True)
    return {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [f, fy, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, k1],
        "RADIAL": [f, cx, cy, k1, k2],
        "OPENCV": [f, fy, cx, cy, k1, k2, p1, p2],
    }[model]


def camera_from_colmap(c) -> Camera:
    """A pycolmap camera (``SIMPLE_PINHOLE``, ``PINHOLE``, ``SIMPLE_RADIAL``, ``RADIAL``,
    ``OPENCV``) in rigdata's convention: the principal point through :func:`colmap_pixel`, the rest as COLMAP's."""
    if c.model_name not in _PP_INDEX:
        raise ValueError(f"camera model {c.model_name} is not supported ({', '.join(_PP_INDEX)})")
    p = [float(v) for v in c.params]
    i = _PP_INDEX[c.model_name]
    p[i], p[i + 1] = colmap_pixel(p[i], to_colmap=False), colmap_pixel(p[i + 1], to_colmap=False)
    return camera_from_json(
        {"model": c.model_name, "width": int(c.width), "height": int(c.height), "params": p}
    )


def camera_to_colmap(cam: Camera, camera_id: int):
    """A pycolmap camera of rigdata camera ``cam`` (the principal point through :func:`colmap_pixel`)."""
    import pycolmap

    d = cam.to_json()
    p = list(d["params"])
    i = _PP_INDEX[d["model"]]
    p[i], p[i + 1] = colmap_pixel(p[i], to_colmap=True), colmap_pixel(p[i + 1], to_colmap=True)
    c = pycolmap.Camera.create_from_model_name(camera_id, d["model"], p[0], d["width"], d["height"])
    c.params = p
    return c


def views_from_rec(rec, names: dict[str, str]) -> dict[str, tuple[Camera, Pose]]:
    """``{view id: (camera, cam_from_world)}`` of every registered image."""
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        out[names[im.name]] = (
            camera_from_colmap(rec.camera(im.camera_id)),
            pose(im.cam_from_world()),
        )
    return out


def write_model_from_calibration(
    cap: Capture, views: dict[str, tuple[Camera, Pose]], out: Path
) -> None:
    """A COLMAP model (cameras + posed images, no points) for a given calibration."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i, v in enumerate(cap.views, start=1):
        cam, p = views[v.id]
        rec.add_camera_with_trivial_rig(camera_to_colmap(cam, i))
        im = pycolmap.Image(image_id=i, name=colmap_name(v), camera_id=i)
        rec.add_image_with_trivial_frame(im, rigid(p))
    out.mkdir(parents=True, exist_ok=True)
    rec.write(str(out))
