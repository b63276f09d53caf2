"""MOPP's map frame and the z-up frame robotics tools expect (ROS REP 103, Foxglove's 3D panel).

MOPP's map is the first camera's frame (KITTI: x right, y down, z forward). Tools draw in a right-handed
frame with z up; here ``map`` is x forward, y left, z up of that first camera: ``(X, Y, Z) = (z, -x, -y)``.
Orientations keep the camera's optical axes (x right, y down, z forward), as a camera frame in ROS does.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

CAMERA_TO_MAP = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def to_map(points) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 3) points of the z-up ``map`` frame."""
    return np.atleast_2d(np.asarray(points, dtype=np.float64)) @ CAMERA_TO_MAP.T


def pose_to_map(pose12) -> tuple[np.ndarray, np.ndarray]:
    """A camera-to-world 3x4 pose -> (position, quaternion x, y, z, w) of the camera in ``map``."""
    matrix = np.asarray(pose12, dtype=np.float64).reshape(3, 4)
    return to_map(matrix[:, 3])[0], Rotation.from_matrix(CAMERA_TO_MAP @ matrix[:, :3]).as_quat()
