"""Pinhole cameras and rigid poses (pure numpy, no I/O).

Conventions (also in the README):

* OpenCV camera frame: x right, y down, z forward. Units: metres.
* Poses are ``cam_from_world``: ``X_cam = R @ X_world + t``.
* Quaternions are ``(w, x, y, z)``, unit norm.
* Pixel centres sit at integer coordinates: the top-left pixel's centre is
  ``(0, 0)``; the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. COLMAP
  puts the top-left corner at ``(0, 0)``; convert by ±0.5 at that boundary
  (see :func:`principal_point_to_colmap`).
* Depth is z-depth (the camera-frame z of the point), not range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Pose",
    "PinholeCamera",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "rotation_angle_deg",
    "look_at_rotation",
    "principal_point_to_colmap",
    "principal_point_from_colmap",
]


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> rotation matrix (3, 3)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array(
            [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
        )
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array(
            [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array(
            [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (3, 3), degrees, in ``[0, 180]`` (accurate near 0, unlike arccos)."""
    q = rotmat_to_quat(R)
    return float(np.degrees(2.0 * np.arctan2(np.linalg.norm(q[1:]), abs(q[0]))))


def look_at_rotation(
    forward: np.ndarray, up_hint: np.ndarray = np.array([0.0, -1.0, 0.0])
) -> np.ndarray:
    """Rotation ``cam_from_world`` (3, 3) whose camera z axis points along ``forward``.

    ``up_hint`` is the world direction that should appear as image-up
    (camera -y). Rows of the result are the camera axes in world coordinates.
    """
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(-np.asarray(up_hint, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


@dataclass(frozen=True)
class Pose:
    """Rigid transform ``target_from_source``: ``X_t = R @ X_s + t``. R (3, 3), t (3,) metres."""

    R: np.ndarray
    t: np.ndarray

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_quat(q: np.ndarray, t: np.ndarray) -> Pose:
        return Pose(quat_to_rotmat(q), np.asarray(t, dtype=np.float64))

    @property
    def quat(self) -> np.ndarray:
        return rotmat_to_quat(self.R)

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Pose) -> Pose:
        """Composition: ``(a @ b)(X) = a(b(X))``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Transform points (..., 3)."""
        return X @ self.R.T + self.t

    @property
    def center(self) -> np.ndarray:
        """Origin of the source frame expressed in the target frame's inverse,
        i.e. for ``cam_from_world`` the camera centre in world coordinates (3,)."""
        return -self.R.T @ self.t

    def to_json(self) -> dict:
        return {
            "rotation": [float(v) for v in self.quat],
            "translation": [float(v) for v in self.t],
        }

    @staticmethod
    def from_json(d: dict) -> Pose:
        return Pose.from_quat(np.asarray(d["rotation"], float), np.asarray(d["translation"], float))


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics. Pixel centres at integer coordinates (see module doc).

    ``fx, fy`` in pixels; ``cx, cy`` principal point in pixels; image
    ``width x height`` pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, sx: float, sy: float | None = None) -> PinholeCamera:
        """Camera for the image resized by ``sx`` (and ``sy``), keeping pixel-centre convention."""
        sy = sx if sy is None else sy
        return PinholeCamera(
            width=int(round(self.width * sx)),
            height=int(round(self.height * sy)),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def project(self, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) -> pixel coords (..., 2) and z-depth (...)."""
        z = X_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * X_cam[..., 0] / z + self.cx
            v = self.fy * X_cam[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1), z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixel coords (..., 2) and z-depth (...) metres -> camera-frame points (..., 3)."""
        x = (uv[..., 0] - self.cx) / self.fx * depth
        y = (uv[..., 1] - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=-1)

    def pixel_grid(self) -> np.ndarray:
        """Pixel-centre coordinates (H, W, 2) as (x, y)."""
        xs, ys = np.meshgrid(
            np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
        )
        return np.stack([xs, ys], axis=-1)

    def to_json(self) -> dict:
        return {
            "model": "PINHOLE",
            "width": int(self.width),
            "height": int(self.height),
            "params": [float(self.fx), float(self.fy), float(self.cx), float(self.cy)],
        }

    @staticmethod
    def from_json(d: dict) -> PinholeCamera:
        model = d.get("model", "PINHOLE")
        p = [float(v) for v in d["params"]]
        if model == "PINHOLE":
            fx, fy, cx, cy = p
        elif model == "SIMPLE_PINHOLE":
            fx, cx, cy = p
            fy = fx
        else:
            raise ValueError(f"unsupported camera model {model!r} (PINHOLE or SIMPLE_PINHOLE)")
        return PinholeCamera(int(d["width"]), int(d["height"]), fx, fy, cx, cy)


def principal_point_to_colmap(c: float) -> float:
    """rigdata pixel-centre coordinate -> COLMAP coordinate (corner at 0)."""
    return c + 0.5


def principal_point_from_colmap(c: float) -> float:
    """COLMAP coordinate (corner at 0) -> rigdata pixel-centre coordinate."""
    return c - 0.5
