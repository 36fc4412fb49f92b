"""A virtual five-phone rig (pure numpy): poses and intrinsics of its ten cameras.

Layout (rig body frame, OpenCV axes, metres): the centre phone ``p2`` at the
origin, ``p0`` left, ``p4`` right, ``p1`` above, ``p3`` below, 10-15 cm from
the centre (10-30 cm between phones), all toed in towards a point 2-5 m ahead.
Each phone's rig frame is its wide camera; its telephoto sits 1.0-1.6 cm to the
wide's left (-x), with a small rotation, at about twice the wide's focal length.
The dual-pixel split axis of every wide camera is ``y``, orthogonal to the
horizontal wide<->tele baseline, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigdata.geometry.camera import Camera, PinholeCamera, Pose, look_at_rotation

__all__ = ["RigCamera", "VirtualRig", "make_rig", "small_rotation", "PHONES", "CENTER_PHONE"]

PHONES = ("p0", "p1", "p2", "p3", "p4")
CENTER_PHONE = "p2"
_OFFSETS = {"p0": (-1, 0), "p1": (0, -1), "p2": (0, 0), "p3": (0, 1), "p4": (1, 0)}


def small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """Random rotation (3, 3) about a random axis by up to ``max_deg`` degrees."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(rng.uniform(-max_deg, max_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx


@dataclass(frozen=True)
class RigCamera:
    view_id: str
    phone: str
    role: str  # "wide" | "tele"
    cam: Camera  # pinhole, or behind a lens (simulate --distortion phone)
    cam_from_world: Pose
    cam_from_rig: Pose


@dataclass(frozen=True)
class VirtualRig:
    cameras: tuple[RigCamera, ...]
    center_phone: str

    def camera(self, view_id: str) -> RigCamera:
        return next(c for c in self.cameras if c.view_id == view_id)


def make_rig(
    rng: np.random.Generator,
    width: int,
    height: int,
    wide_hfov_deg: float = 66.0,
    tele_ratio: float = 2.0,
) -> VirtualRig:
    """Random rig; every camera renders ``width x height`` pixels."""
    f_wide0 = (width / 2) / np.tan(np.radians(wide_hfov_deg) / 2)
    spacing = rng.uniform(0.10, 0.15)
    z_conv = rng.uniform(2.0, 5.0)
    # the rig body sits slightly off the world origin so no pose is trivial
    body_R = small_rotation(rng, 2.0)
    body_t = rng.uniform(-0.05, 0.05, size=3)
    body_from_world = Pose(body_R, body_t)
    cams = []
    for phone in PHONES:
        ox, oy = _OFFSETS[phone]
        c_body = np.array([ox, oy, 0.0]) * spacing + rng.uniform(-0.01, 0.01, 3) * (
            phone != CENTER_PHONE
        )
        target = np.array([0.0, 0.0, z_conv])
        R_body = small_rotation(rng, 0.5) @ look_at_rotation(target - c_body)
        wide_from_body = Pose(R_body, -R_body @ c_body)
        wide_from_world = wide_from_body @ body_from_world
        # telephoto: 1.0-1.6 cm to the left of the wide, slightly rotated
        c_tele = np.array(
            [-rng.uniform(0.010, 0.016), rng.uniform(-0.002, 0.002), rng.uniform(-0.001, 0.001)]
        )
        R_tr = small_rotation(rng, 0.3)
        tele_from_rig = Pose(R_tr, -R_tr @ c_tele)
        fw = f_wide0 * (1 + rng.normal(0, 0.005))
        ft = f_wide0 * tele_ratio * (1 + rng.normal(0, 0.01))
        for role, f, rig_pose in (("wide", fw, Pose.identity()), ("tele", ft, tele_from_rig)):
            cam = PinholeCamera(
                width,
                height,
                f,
                f,
                (width - 1) / 2 + rng.normal(0, 0.004 * width),
                (height - 1) / 2 + rng.normal(0, 0.004 * width),
            )
            cams.append(
                RigCamera(f"{phone}_{role}", phone, role, cam, rig_pose @ wide_from_world, rig_pose)
            )
    return VirtualRig(tuple(cams), CENTER_PHONE)
