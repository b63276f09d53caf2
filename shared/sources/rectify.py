"""Stereo rectification of raw (distorted, unrectified) pairs, computed once per source.

Two ways in: from the two cameras' intrinsics, distortion and the extrinsic between them (EuRoC:
``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY`` and ``alpha=0``, so every output pixel is valid), or
from ROS CameraInfo's K, D, R, P, which already hold the rectification (REP 104). Either way the maps of
``cv2.initUndistortRectifyMap`` are built once and each frame is one ``cv2.remap`` per image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.camera import StereoCamera


@dataclass
class StereoRectifier:
    """Remap tables for both images and the rectified camera they produce."""

    camera: StereoCamera
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        (lx, ly), (rx, ry) = self.maps
        return (cv2.remap(left, lx, ly, cv2.INTER_LINEAR), cv2.remap(right, rx, ry, cv2.INTER_LINEAR))


def camera_from_projections(p_left: np.ndarray, p_right: np.ndarray, width: int, height: int) -> StereoCamera:
    """The rectified camera of two 3x4 projections (the right one holds ``-fx * baseline``)."""
    baseline = -float(p_right[0, 3]) / float(p_right[0, 0])
    return StereoCamera(fx=float(p_left[0, 0]), fy=float(p_left[1, 1]), cx=float(p_left[0, 2]),
                        cy=float(p_left[1, 2]), baseline=baseline, width=int(width), height=int(height))


def from_extrinsics(k_left: np.ndarray, d_left: np.ndarray, k_right: np.ndarray, d_right: np.ndarray,
                    size: tuple[int, int], rotation: np.ndarray, translation: np.ndarray) -> StereoRectifier:
    """Rectify a pair whose right camera sees left-camera points as ``rotation @ x + translation``."""
    r1, r2, p1, p2, *_ = cv2.stereoRectify(k_left, d_left, k_right, d_right, size, rotation, translation,
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    return from_projections(k_left, d_left, r1, p1, k_right, d_right, r2, p2, size)


def from_projections(k_left, d_left, r_left, p_left, k_right, d_right, r_right, p_right,
                     size: tuple[int, int]) -> StereoRectifier:
    """Rectify with given rectifying rotations and projections (ROS CameraInfo's R and P)."""
    maps = tuple(cv2.initUndistortRectifyMap(np.asarray(k, np.float64), np.asarray(d, np.float64),
                                             np.asarray(r, np.float64), np.asarray(p, np.float64)[:3, :3],
                                             size, cv2.CV_32FC1)
                 for k, d, r, p in ((k_left, d_left, r_left, p_left), (k_right, d_right, r_right, p_right)))
    camera = camera_from_projections(np.asarray(p_left), np.asarray(p_right), size[0], size[1])
    return StereoRectifier(camera, maps)  # type: ignore[arg-type]


__all__ = ["StereoRectifier", "camera_from_projections", "from_extrinsics", "from_projections"]
