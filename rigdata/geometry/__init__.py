"""Pure camera and multi-view geometry (numpy/OpenCV): cameras and lenses, poses, plane
homographies, rectification, reprojection consistency, occlusion, the rig bundle adjustment.
No file I/O.

Layer: the lowest above :mod:`rigdata.checks` and :mod:`rigdata.errors`; it imports nothing
else of rigdata (the MVS algorithm that uses it is :mod:`rigdata.mvs`).
"""

from rigdata.geometry.camera import PinholeCamera, Pose

__all__ = ["PinholeCamera", "Pose"]
