"""The SfM stage's preview: camera layout from the front and the sparse points from above."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigdata.geometry.camera import Camera, Pose
from rigdata.io.capture import Capture

__all__ = ["sfm_preview"]


def sfm_preview(cap: Capture, views: dict[str, tuple[Camera, Pose]], model_dir: Path) -> np.ndarray:
    """Left: camera layout seen from the front (x-y, mm) with viewing directions; right: the
    sparse points from above (x-z). RGB uint8."""
    import cv2
    import pycolmap

    from rigdata.viz.previews import titled

    S = 520
    front = np.full((S, S, 3), 255, np.uint8)
    top = np.full((S, S, 3), 255, np.uint8)
    ref = (
        views[cap.phone_view(cap.center_phone, "wide").id][1]
        if cap.phone_view(cap.center_phone, "wide")
        else Pose.identity()
    )
    cs = {vid: ref.apply(p.center[None])[0] for vid, (_, p) in views.items()}
    ext = max(0.05, max(np.abs(c[:2]).max() for c in cs.values()) * 1.3)
    for vid, c in cs.items():
        u, v = int(S / 2 + c[0] / ext * S / 2), int(S / 2 + c[1] / ext * S / 2)
        col = (200, 40, 40) if vid.endswith("wide") else (40, 90, 200)
        cv2.circle(front, (u, v), 6, col, -1)
        cv2.putText(
            front, vid, (u + 8, v - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA
        )
    cv2.putText(
        front,
        f"camera centres, front view (+-{ext * 1000:.0f} mm)",
        (8, S - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
    )
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
        pts = (
            np.array([p.xyz for p in rec.points3D.values()])
            if rec.num_points3D()
            else np.zeros((0, 3))
        )
    except Exception:
        pts = np.zeros((0, 3))
    if len(pts):
        P = ref.apply(pts)
        zmax = float(np.percentile(P[:, 2], 95)) * 1.1 or 1.0
        xs = (S / 2 + P[:, 0] / zmax * S / 2).astype(int)
        zs = (S - 10 - P[:, 2] / zmax * (S - 20)).astype(int)
        ok = (xs >= 0) & (xs < S) & (zs >= 0) & (zs < S)
        top[zs[ok], xs[ok]] = (30, 30, 30)
        cv2.putText(
            top,
            f"{len(pts)} sparse points from above (z up to {zmax:.1f} m)",
            (8, 20),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
        )
    else:
        cv2.putText(
            top,
            "no sparse points (given calibration)",
            (8, 20),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
        )
    cv2.circle(top, (int(S / 2), S - 10), 4, (200, 40, 40), -1)  # the rig, seen from above
    return titled(
        np.concatenate([front, top], axis=1), f"{cap.capture_id}: sfm ({len(views)} views)"
    )
