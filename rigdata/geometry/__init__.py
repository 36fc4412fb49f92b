"""Pure camera geometry (numpy/OpenCV); no file I/O here."""

from rigdata.geometry.camera import PinholeCamera, Pose

__all__ = ["PinholeCamera", "Pose"]
