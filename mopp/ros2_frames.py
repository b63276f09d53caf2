"""The TF tree MOPP gives ROS 2: ``map -> odom -> base_link -> camera``, and the data's stamps.

- ``map -> odom``: static identity. MOPP's SLAM gives one optimised pose per keyframe and no separate
  odometry, so there is no drift to carry between the two (REP 105 keeps the frame for tools that expect it).
- ``odom -> base_link``: the vehicle from SLAM's current pose (each keyframe), z up, x forward (REP 103).
- ``base_link -> camera``: static, the camera's optical axes (x right, y down, z forward), mounted
  ``camera_height`` metres above ``base_link`` when the source knows it (KITTI: 1.65 m), else at it.

Stamps are the data's time (a keyframe's or frame's ``timestamp``, seconds), never the wall clock, so the
messages line up with the camera images and with a ``/clock`` published under ``--sim-time``. The Foxglove
bridge and its MCAP recordings (mopp/foxglove_bridge.py) stamp with the same two functions.

>>> transform = base_link_in_map([1, 0, 0, 2, 0, 1, 0, 0, 0, 0, 1, 5], camera_height=1.5)
>>> [round(float(v), 6) for v in transform[0]], [round(float(v), 6) for v in transform[1]]
([5.0, -2.0, -1.5], [0.0, 0.0, 0.0, 1.0])
>>> stamp_ns(12.5)
12500000000
>>> map_stamp_ns({"nodes": [{"timestamp": 0.3}, {"timestamp": 1.2}, {"timestamp": None}]})
1200000000
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mopp.frames import CAMERA_TO_MAP

MAP_FRAME, ODOM_FRAME, BASE_FRAME, CAMERA_FRAME = "map", "odom", "base_link", "camera"
# The camera's optical axes in base_link: their columns are x right = -y, y down = -z, z forward = x.
BASE_TO_CAMERA_ROTATION = CAMERA_TO_MAP


def stamp_ns(seconds: float) -> int:
    """A data timestamp (seconds) as integer nanoseconds (negative and non-finite ones become 0)."""
    value = float(seconds)
    return int(round(value * 1e9)) if np.isfinite(value) and value > 0 else 0


def map_stamp_ns(graph: dict | None) -> int:
    """A map's time: its latest keyframe's timestamp in nanoseconds (0 for a map without keyframes). The map
    is what the data showed up to that keyframe, so its scene, keyframes and paths are stamped with it."""
    return max((stamp_ns(n.get("timestamp") or 0.0) for n in (graph or {}).get("nodes", [])), default=0)


def camera_in_base(camera_height: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The static ``base_link -> camera`` transform: (translation, quaternion x, y, z, w)."""
    height = float(camera_height) if camera_height else 0.0
    return np.array([0.0, 0.0, height]), Rotation.from_matrix(BASE_TO_CAMERA_ROTATION).as_quat()


def base_link_in_map(pose12, camera_height: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``odom -> base_link`` (= map, odom being the identity) of a camera-to-world 3x4 SLAM pose."""
    matrix = np.asarray(pose12, dtype=np.float64).reshape(3, 4)
    camera = np.eye(4)
    camera[:3, :3] = CAMERA_TO_MAP @ matrix[:, :3]  # the camera's optical axes in map
    camera[:3, 3] = CAMERA_TO_MAP @ matrix[:, 3]
    mount = np.eye(4)
    translation, quaternion = camera_in_base(camera_height)
    mount[:3, :3], mount[:3, 3] = Rotation.from_quat(quaternion).as_matrix(), translation
    base = camera @ np.linalg.inv(mount)
    return base[:3, 3], Rotation.from_matrix(base[:3, :3]).as_quat()


__all__ = ["BASE_FRAME", "CAMERA_FRAME", "MAP_FRAME", "ODOM_FRAME", "base_link_in_map", "camera_in_base",
           "map_stamp_ns", "stamp_ns"]
