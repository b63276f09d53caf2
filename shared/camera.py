"""The one camera model of MOPP: a rectified stereo pinhole pair, with its wire form.

:class:`StereoCamera` is what the dataset reader returns (shared/kitti.py), what the replay sends
(as a :class:`~shared.messages.Calibration` message: :meth:`StereoCamera.to_message` /
:meth:`StereoCamera.from_message`), what SLAM tracks with and what the synthetic town renders with.
Projection, back-projection and disparity/depth conversion live here.

Conventions (KITTI): camera x right, y down, z forward; the right camera sits ``baseline`` metres along +x
of the left one with the same intrinsics (rectified pair), so a point at depth ``z`` appears in the right
image ``disparity = fx * baseline / z`` pixels to the left of its left-image column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.messages import Calibration

__all__ = ["StereoCamera"]


@dataclass(frozen=True)
class StereoCamera:
    """Rectified stereo pinhole model of the left camera plus baseline (metres) and image size (pixels).

    Parameters
    ----------
    fx, fy : float
        Focal lengths in pixels (positive).
    cx, cy : float
        Principal point in pixels.
    baseline : float
        Distance from the left to the right camera along +x, metres (positive).
    width, height : int
        Image size in pixels.

    Raises
    ------
    ValueError
        For a non-positive focal length, baseline or image size.

    Examples
    --------
    KITTI's grey cameras (sequence 00): a point 10 m ahead and 1 m right lands right of the centre, 38.6
    pixels further left in the right image; depth and disparity convert both ways.

    >>> camera = StereoCamera(718.856, 718.856, 607.1928, 185.2157, 0.5371657, 1241, 376)
    >>> uv, depth = camera.project([[1.0, 0.0, 10.0]])
    >>> uv.round(2).tolist(), depth.tolist()
    ([[679.08, 185.22]], [10.0])
    >>> float(camera.disparity_from_depth(10.0).round(2))
    38.61
    >>> camera.backproject(uv, depth).round(6).tolist()
    [[1.0, 0.0, 10.0]]
    >>> StereoCamera.from_message(camera.to_message("00")) == camera
    True
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.baseline <= 0:
            raise ValueError(f"baseline must be positive, got {self.baseline}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_message(cls, message: Calibration) -> StereoCamera:
        """The camera of a ``calibration`` bus message (already validated by its decoder)."""
        return cls(fx=float(message.fx), fy=float(message.fy), cx=float(message.cx), cy=float(message.cy),
                   baseline=float(message.baseline), width=int(message.width), height=int(message.height))

    def to_message(self, sequence: str, camera_height: float | None = None) -> Calibration:
        """This camera as the ``calibration`` bus message of ``sequence`` (with its height above the road, in
        metres, when the source knows it)."""
        return Calibration(sequence, self.fx, self.fy, self.cx, self.cy, self.baseline, self.width, self.height,
                           camera_height)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name of the intrinsic matrix
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) camera-frame points to left-image pixels.

        Returns ``(uv (N, 2), depth (N,))``; points with depth <= 0 get NaN pixels.
        """
        points = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = points[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(z > 0, 1.0 / z, np.nan)
        uv = np.empty((len(points), 2))
        uv[:, 0] = self.fx * points[:, 0] * inv_z + self.cx
        uv[:, 1] = self.fy * points[:, 1] * inv_z + self.cy
        return uv, z

    def project_right(self, points_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) left-camera-frame points into the right image; returns (N, 2) pixels."""
        points = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3).copy()
        points[:, 0] -= self.baseline
        return self.project(points)[0]

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Lift (N, 2) left-image pixels with (N,) depths (z, metres) to (N, 3) camera-frame points."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth, dtype=np.float64).reshape(-1)
        if len(z) != len(uv):
            raise ValueError(f"got {len(uv)} pixels but {len(z)} depths")
        x = (uv[:, 0] - self.cx) / self.fx * z
        y = (uv[:, 1] - self.cy) / self.fy * z
        return np.column_stack([x, y, z])

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Depth z = fx * baseline / disparity (NaN where disparity <= 0)."""
        d = np.asarray(disparity, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, self.fx * self.baseline / d, np.nan)

    def disparity_from_depth(self, depth: np.ndarray) -> np.ndarray:
        """Disparity = fx * baseline / z (NaN where z <= 0)."""
        z = np.asarray(depth, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(z > 0, self.fx * self.baseline / z, np.nan)

    def in_image(self, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
        """Boolean mask of pixels inside the image with at least ``border`` pixels margin (NaN -> False)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            return (
                (uv[:, 0] >= border)
                & (uv[:, 0] <= self.width - 1 - border)
                & (uv[:, 1] >= border)
                & (uv[:, 1] <= self.height - 1 - border)
            )
