"""A COLMAP sparse model given as the calibration (``--calibration MODEL``): its files found and
bounded, its images matched to the capture's views by name, scaled metric by the rig prior."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rigdata.errors import InputError
from rigdata.geometry.camera import Camera, Pose
from rigdata.io.capture import Capture
from rigdata.io.files import open_regular
from rigdata.sfm.convert import camera_from_colmap, colmap_name, pose
from rigdata.sfm.rig import has_rig_prior, rig_scale_ratios

#: the files of a COLMAP sparse model that a calibration needs, binary or text
MODEL_FILES = (("cameras.bin", "images.bin"), ("cameras.txt", "images.txt"))


#: the largest file of a COLMAP model rigdata reads (one capture's model is a few MB)
MODEL_FILE_LIMIT = 1 << 30


def model_files(folder: Path) -> list[Path]:
    """The camera and image files of the COLMAP sparse model in ``folder`` (binary first);
    raises :class:`InputError` when it has neither pair."""
    for pair in MODEL_FILES:
        files = [folder / n for n in pair]
        if all(f.is_file() for f in files):
            for f in files + [
                folder / n for n in ("points3D.bin", "points3D.txt", "rigs.bin", "frames.bin")
            ]:
                if f.exists() or f.is_symlink():
                    with open_regular(f) as fh:  # no device, no FIFO
                        size = os.fstat(fh.fileno()).st_size
                    if size > MODEL_FILE_LIMIT:
                        raise InputError(
                            f"{size / 2**20:.0f} MiB: over the limit of {MODEL_FILE_LIMIT >> 20} MiB "
                            "for a COLMAP model file of one capture",
                            f,
                        )
            return files
    raise InputError(
        "not a COLMAP sparse model: it needs cameras.bin + images.bin (or cameras.txt + "
        "images.txt), as `colmap mapper` or `rigdata sfm` (WORK/sfm/model) write them",
        folder,
    )


def _name_keys(cap: Capture) -> dict[str, str]:
    """Every name by which a COLMAP model may call a capture's image -> its view id: the path
    in the capture (``images/p0_wide.png``), its file name, its stem (the view id) and
    rigdata's own ``<phone>/<role>/frame.png``."""
    keys: dict[str, str] = {}
    for v in cap.views:
        rel = v.image.relative_to(cap.root).as_posix()
        for k in (rel, v.image.name, v.image.stem, v.id, colmap_name(v)):
            keys.setdefault(k, v.id)
    return keys


def calibration_from_model(
    folder: str | Path, cap: Capture
) -> tuple[dict[str, tuple[Camera, Pose]], dict]:
    """A calibration of ``cap`` from a COLMAP sparse model folder (read with
    ``pycolmap.Reconstruction``): every registered image matched to a view by name
    (:func:`_name_keys`), its camera converted to rigdata's pixel convention (any of
    :data:`_PP_INDEX`'s models, distortion kept), its pose ``cam_from_world``.

    COLMAP's scale is arbitrary: the model is scaled so that each phone's wide<->tele centre
    distance equals the manifest's prior ``cam_from_rig`` (the median of the phones' ratios,
    as SfM scales its own model). Without such a prior the model is refused as non-metric.
    Returns the views and stats (``scale`` applied, ``scale_spread`` across phones, matched
    names). Raises :class:`InputError` naming the folder."""
    import pycolmap

    folder = Path(folder)
    model_files(folder)
    try:
        rec = pycolmap.Reconstruction(str(folder))
    except Exception as e:  # pycolmap raises bare RuntimeErrors on unreadable files
        raise InputError(f"COLMAP could not read this model: {e}", folder) from None
    keys = _name_keys(cap)
    views: dict[str, tuple[Camera, Pose]] = {}
    unknown = []
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        name = im.name
        vid = keys.get(name) or keys.get(Path(name).name) or keys.get(Path(name).stem)
        if vid is None:
            unknown.append(name)
            continue
        if vid in views:
            raise InputError(f"two model images match view {vid} (one is {name!r})", folder)
        try:
            cam = camera_from_colmap(rec.camera(im.camera_id))
        except ValueError as e:
            raise InputError(f"image {name!r}: {e}", folder) from None
        views[vid] = (cam, pose(im.cam_from_world()))
    missing = [v.id for v in cap.views if v.id not in views]
    if missing:
        raise InputError(
            f"the COLMAP model has no registered image for views {', '.join(missing)} (its "
            f"images: {', '.join(sorted(rec.image(i).name for i in rec.reg_image_ids())[:6])}"
            f"{' ...' if rec.num_reg_images() > 6 else ''}); name them as the capture's image "
            "paths, file names or view ids",
            folder,
        )
    if not has_rig_prior(cap):
        raise InputError(
            "a COLMAP model's scale is arbitrary, and this capture's manifest has no prior "
            "cam_from_rig to make it metric: add each phone's tele cam_from_rig (metres) to "
            "capture.json's rig.phones, or give a calibration.json in metres",
            folder,
        )
    ratios = rig_scale_ratios(cap, views)
    if not ratios:
        raise InputError(
            "no phone's wide and tele are apart in the model: its metric scale is unknown", folder
        )
    s = float(np.median(ratios))
    views = {k: (c, Pose(p.R, p.t * s)) for k, (c, p) in views.items()}
    stats = {
        "source": "COLMAP model",
        "scale": s,
        "scale_phones": len(ratios),
        "scale_spread": float(np.max(np.abs(np.asarray(ratios) / s - 1))),
        "ignored_images": sorted(unknown),
    }
    return views, stats
