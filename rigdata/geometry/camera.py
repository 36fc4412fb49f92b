"""Pinhole cameras and rigid poses (pure numpy, no I/O).

Conventions (also in the README):

* OpenCV camera frame: x right, y down, z forward. Units: metres.
* Poses are ``cam_from_world``: ``X_cam = R @ X_world + t``.
* Quaternions are ``(w, x, y, z)``, unit norm.
* Pixel centres sit at integer coordinates: the top-left pixel's centre is
  ``(0, 0)``; the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. COLMAP
  puts the top-left corner at ``(0, 0)``; convert by ±0.5 at that boundary
  (see :func:`rigdata.sfm.convert.colmap_pixel`).
* Depth is z-depth (the camera-frame z of the point), not range.
* Lens distortion (:class:`LensCamera`) follows COLMAP's models and parameter order
  (``SIMPLE_RADIAL``: f, cx, cy, k; ``RADIAL``: f, cx, cy, k1, k2; ``OPENCV``: fx, fy, cx,
  cy, k1, k2, p1, p2), acting on normalised camera coordinates; only the principal point
  moves by 0.5 between COLMAP's and rigdata's pixel coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Pose",
    "PinholeCamera",
    "LensCamera",
    "Camera",
    "camera_from_json",
    "DISTORTION_MODELS",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "rotation_angle_deg",
    "look_at_rotation",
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

    # the interface a LensCamera shares: a pinhole camera is its own undistorted camera
    @property
    def pinhole(self) -> PinholeCamera:
        return self

    @property
    def is_distorted(self) -> bool:
        return False

    def distort_pixels(self, uv: np.ndarray) -> np.ndarray:
        return np.asarray(uv, np.float64)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        return np.asarray(uv, np.float64)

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
        elif model in DISTORTION_MODELS:
            raise ValueError(
                f"camera model {model!r} has lens distortion: read it with camera_from_json"
            )
        else:
            raise ValueError(
                f"unsupported camera model {model!r} (PINHOLE, SIMPLE_PINHOLE, "
                + ", ".join(DISTORTION_MODELS)
                + ")"
            )
        return PinholeCamera(int(d["width"]), int(d["height"]), fx, fy, cx, cy)


#: COLMAP's models with lens distortion that rigdata reads: their parameter names in order
DISTORTION_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


@dataclass(frozen=True)
class LensCamera:
    """A pinhole camera behind a lens with radial and tangential distortion (COLMAP's
    ``SIMPLE_RADIAL``, ``RADIAL`` and ``OPENCV`` models; pixel centres at integer coordinates
    as everywhere in rigdata).

    With ``(x, y)`` the normalised coordinates ``X / Z, Y / Z`` and ``r2 = x^2 + y^2``, the
    distorted point is ``x (1 + k1 r2 + k2 r2^2) + 2 p1 x y + p2 (r2 + 2 x^2)``,
    ``y (1 + k1 r2 + k2 r2^2) + 2 p2 x y + p1 (r2 + 2 y^2)``, then ``pinhole.K``. On purpose
    it has no ``K``, ``fx`` or homography: code written for pinhole cameras must ask for
    :attr:`pinhole` (the undistorted camera) and map pixels with :meth:`distort_pixels` /
    :meth:`undistort_pixels`, so that no stage silently ignores the lens.
    """

    pinhole: PinholeCamera
    model: str = "OPENCV"
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_MODELS:
            raise ValueError(f"unsupported distortion model {self.model!r}")
        if self.model in ("SIMPLE_RADIAL", "RADIAL") and (self.p1 or self.p2):
            raise ValueError(f"{self.model} has no tangential terms (p1, p2 must be 0)")
        if self.model == "SIMPLE_RADIAL" and self.k2:
            raise ValueError("SIMPLE_RADIAL has one radial term (k2 must be 0)")
        if self.model != "OPENCV" and self.pinhole.fx != self.pinhole.fy:
            raise ValueError(f"{self.model} has one focal length (fx must equal fy)")

    @property
    def width(self) -> int:
        return self.pinhole.width

    @property
    def height(self) -> int:
        return self.pinhole.height

    @property
    def is_distorted(self) -> bool:
        return bool(self.k1 or self.k2 or self.p1 or self.p2)

    @property
    def coefficients(self) -> dict[str, float]:
        """The model's distortion parameters by COLMAP name (``k`` for SIMPLE_RADIAL's k1)."""
        names = {
            "SIMPLE_RADIAL": ("k",),
            "RADIAL": ("k1", "k2"),
            "OPENCV": ("k1", "k2", "p1", "p2"),
        }[self.model]
        vals = {"k": self.k1, "k1": self.k1, "k2": self.k2, "p1": self.p1, "p2": self.p2}
        return {n: float(vals[n]) for n in names}

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (..., 2) -> distorted ones (..., 2)."""
        xy = np.asarray(xy, np.float64)
        x, y = xy[..., 0], xy[..., 1]
        x2, y2, xy_ = x * x, y * y, x * y
        r2 = x2 + y2
        radial = self.k1 * r2 + self.k2 * r2 * r2
        dx = x * radial + 2 * self.p1 * xy_ + self.p2 * (r2 + 2 * x2)
        dy = y * radial + 2 * self.p2 * xy_ + self.p1 * (r2 + 2 * y2)
        return np.stack([x + dx, y + dy], axis=-1)

    def undistort_normalized(self, xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Distorted normalised coordinates (..., 2) -> undistorted ones (..., 2): Newton's
        method on the distortion with its analytic Jacobian, from the distorted point
        (as COLMAP's ``IterativeUndistortion``, which uses a numeric one)."""
        t = np.asarray(xy_d, np.float64)
        xy = t.copy()
        for _ in range(iterations):
            x, y = xy[..., 0], xy[..., 1]
            r2 = x * x + y * y
            radial = self.k1 * r2 + self.k2 * r2 * r2
            g = self.k1 + 2 * self.k2 * r2  # d(radial)/d(r2)
            a = 1 + radial + 2 * x * x * g + 2 * self.p1 * y + 6 * self.p2 * x
            b = 2 * x * y * g + 2 * self.p1 * x + 2 * self.p2 * y
            d = 1 + radial + 2 * y * y * g + 2 * self.p2 * x + 6 * self.p1 * y
            e = self.distort_normalized(xy) - t
            det = a * d - b * b
            step_x = (d * e[..., 0] - b * e[..., 1]) / det
            step_y = (a * e[..., 1] - b * e[..., 0]) / det
            xy = xy - np.stack([step_x, step_y], axis=-1)
            if np.nanmax(np.abs(e)) < 1e-12:
                break
        return xy

    def _normalized(self, uv: np.ndarray) -> np.ndarray:
        p = self.pinhole
        uv = np.asarray(uv, np.float64)
        return np.stack([(uv[..., 0] - p.cx) / p.fx, (uv[..., 1] - p.cy) / p.fy], axis=-1)

    def _pixels(self, xy: np.ndarray) -> np.ndarray:
        p = self.pinhole
        return np.stack([xy[..., 0] * p.fx + p.cx, xy[..., 1] * p.fy + p.cy], axis=-1)

    def distort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of the undistorted camera :attr:`pinhole` -> this camera's pixels."""
        return self._pixels(self.distort_normalized(self._normalized(uv)))

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """This camera's pixels (..., 2) -> pixels of the undistorted camera :attr:`pinhole`."""
        return self._pixels(self.undistort_normalized(self._normalized(uv)))

    def project(self, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) -> distorted pixel coords (..., 2) and z-depth (...)."""
        uv, z = self.pinhole.project(X_cam)
        return self.distort_pixels(uv), z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Distorted pixel coords (..., 2) and z-depth (...) metres -> camera-frame points."""
        return self.pinhole.unproject(self.undistort_pixels(uv), depth)

    def pixel_grid(self) -> np.ndarray:
        return self.pinhole.pixel_grid()

    def scaled(self, sx: float, sy: float | None = None) -> LensCamera:
        """The camera of the image resized by ``sx`` (and ``sy``): the distortion acts on
        normalised coordinates and is unchanged."""
        return LensCamera(
            self.pinhole.scaled(sx, sy), self.model, self.k1, self.k2, self.p1, self.p2
        )

    def to_json(self) -> dict:
        p = self.pinhole
        if self.model == "OPENCV":
            params = [p.fx, p.fy, p.cx, p.cy, self.k1, self.k2, self.p1, self.p2]
        elif self.model == "RADIAL":
            params = [p.fx, p.cx, p.cy, self.k1, self.k2]
        else:
            params = [p.fx, p.cx, p.cy, self.k1]
        return {
            "model": self.model,
            "width": int(p.width),
            "height": int(p.height),
            "params": [float(v) for v in params],
        }

    @staticmethod
    def from_json(d: dict) -> LensCamera:
        model = d["model"]
        p = [float(v) for v in d["params"]]
        W, H = int(d["width"]), int(d["height"])
        if model == "OPENCV":
            fx, fy, cx, cy, k1, k2, p1, p2 = p
        elif model == "RADIAL":
            (fx, cx, cy, k1, k2), fy, p1, p2 = p, p[0], 0.0, 0.0
        elif model == "SIMPLE_RADIAL":
            (fx, cx, cy, k1), fy, k2, p1, p2 = p, p[0], 0.0, 0.0, 0.0
        else:
            raise ValueError(f"unsupported distortion model {model!r}")
        return LensCamera(PinholeCamera(W, H, fx, fy, cx, cy), model, k1, k2, p1, p2)


#: a camera of a calibration: pinhole, or with lens distortion
Camera = PinholeCamera | LensCamera


def camera_from_json(d: dict) -> Camera:
    """A calibration's or manifest's intrinsics (``model``, ``width``, ``height``, ``params``)
    -> :class:`PinholeCamera` or :class:`LensCamera`. Raises ``ValueError`` for another model
    or a wrong number of parameters."""
    model = d.get("model", "PINHOLE")
    n = {"PINHOLE": 4, "SIMPLE_PINHOLE": 3} | {m: len(v) for m, v in DISTORTION_MODELS.items()}
    if model not in n:
        raise ValueError(f"unsupported camera model {model!r} (one of {', '.join(n)})")
    if len(d["params"]) != n[model]:
        raise ValueError(f"camera model {model} has {n[model]} parameters, got {len(d['params'])}")
    if model in DISTORTION_MODELS:
        return LensCamera.from_json(d)
    return PinholeCamera.from_json(d)
