"""Synthetic scenes with exact depth for the plane-sweep tests (numba, reference, torch)."""

from __future__ import annotations

import numpy as np

from rigdata.geometry.camera import PinholeCamera, Pose


def step_scene(seed: int = 0, H: int = 72, W: int = 96, flat: tuple | None = None):
    """A textured fronto-parallel step (near left, far right) seen by a reference camera and
    three shifted sources, rendered by sampling one texture at each camera's ray hit. ``flat``
    = (u0, u1, v0, v1): that box of the 400 x 400 texture is a uniform grey (a textureless
    patch on the surface; texture u = 120 X + 200, v = 120 Y + 200 for the world X, Y in m)."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur((rng.random((400, 400)) * 230 + 20).astype(np.float32), (0, 0), 1.2)
    if flat is not None:
        u0, u1, v0, v1 = flat
        tex[v0:v1, u0:u1] = 128.0
    cam = PinholeCamera(W, H, 80.0, 80.0, (W - 1) / 2, (H - 1) / 2)
    z_of = lambda X: np.where(X < 0.0, 1.0, 2.0)  # noqa: E731

    def render(center):
        ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
        rx, ry = (xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy
        # intersect with the near plane first; keep it where it lies left of x = 0
        X1 = center[0] + rx * (1.0 - center[2])
        Y1 = center[1] + ry * (1.0 - center[2])
        X2 = center[0] + rx * (2.0 - center[2])
        Y2 = center[1] + ry * (2.0 - center[2])
        near = X1 < 0
        X, Y = np.where(near, X1, X2), np.where(near, Y1, Y2)
        u = (X * 120 + 200).astype(np.float32)
        v = (Y * 120 + 200).astype(np.float32)
        img = cv2.remap(tex, u, v, cv2.INTER_LINEAR)
        return np.clip(np.rint(img), 1, 255).astype(np.uint8), np.where(near, 1.0, 2.0)

    centers = [np.zeros(3), np.array([0.06, 0, 0]), np.array([-0.06, 0, 0]), np.array([0, 0.05, 0])]
    views = [render(c) for c in centers]
    poses = [Pose(np.eye(3), -c) for c in centers]  # cam_from_world
    _ = z_of
    return cam, views, poses
