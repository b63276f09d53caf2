"""ROS 2 camera messages to MOPP's grey images and camera (shared by the bag reader and the live source).

``sensor_msgs/Image`` in mono8, mono16, bgr8, rgb8 (and their alpha variants), ``CompressedImage`` in jpeg or
png, and ``CameraInfo`` (REP 104): ``d`` and ``distortion_model`` describe the raw image, ``r`` is the
rectifying rotation and ``p`` the rectified projection; a right camera's ``p[3]`` is ``-fx * baseline``.
The messages are rosbags dataclasses (the same type set as on the wire).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.camera import StereoCamera
from shared.camera_source import SourceError
from shared.sources.rectify import StereoRectifier, camera_from_projections, from_projections

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
NAVSAT_TYPE = "sensor_msgs/msg/NavSatFix"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
CHANNELS = {"mono8": 1, "mono16": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "8UC1": 1, "16UC1": 1}
TO_GREY = {"bgr8": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY,
           "rgba8": cv2.COLOR_RGBA2GRAY}
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "")  # both OpenCV's; "" = none given
RECTIFIED_TOLERANCE = 1e-9  # D this close to 0 and R to identity: the images are already rectified


class UnsupportedImage(SourceError):
    """An image whose encoding or format MOPP cannot read (the message names it)."""


NAVSAT_NO_FIX = -1  # sensor_msgs/NavSatStatus.STATUS_NO_FIX
COVARIANCE_UNKNOWN = 0  # NavSatFix.COVARIANCE_TYPE_UNKNOWN


def navsat_fix(msg) -> tuple[float, float, float, float, float] | None:
    """(stamp s, latitude, longitude, altitude, horizontal accuracy m) of a ``sensor_msgs/NavSatFix`` with a
    fix; None without one. The accuracy is the east standard deviation when the covariance is known, else 0."""
    if int(msg.status.status) <= NAVSAT_NO_FIX or not np.isfinite([msg.latitude, msg.longitude]).all():
        return None
    known = int(msg.position_covariance_type) != COVARIANCE_UNKNOWN
    accuracy = float(np.sqrt(max(float(msg.position_covariance[0]), 0.0))) if known else 0.0
    altitude = float(msg.altitude) if np.isfinite(msg.altitude) else 0.0
    return stamp_seconds(msg.header), float(msg.latitude), float(msg.longitude), altitude, accuracy


def stamp_seconds(header) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def grey_from_image(msg) -> np.ndarray:
    """The uint8 grey image of a ``sensor_msgs/Image``; UnsupportedImage for another encoding or bad size."""
    encoding = str(msg.encoding)
    if encoding not in CHANNELS:
        raise UnsupportedImage(f"encoding {encoding!r} is not supported ({', '.join(CHANNELS)})")
    sixteen = encoding in ("mono16", "16UC1")
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    row_bytes = width * CHANNELS[encoding] * (2 if sixteen else 1)
    data = np.asarray(msg.data, dtype=np.uint8)
    if width <= 0 or height <= 0 or step < row_bytes or data.size < step * height:
        raise UnsupportedImage(f"a {width}x{height} {encoding} image with step {step} needs {step * height} "
                               f"bytes, got {data.size}")
    rows = data[:step * height].reshape(height, step)[:, :row_bytes]
    if sixteen:
        dtype = ">u2" if msg.is_bigendian else "<u2"
        return (np.ascontiguousarray(rows).view(dtype).reshape(height, width) >> 8).astype(np.uint8)
    image = np.ascontiguousarray(rows).reshape(height, width, CHANNELS[encoding])
    return image[:, :, 0] if CHANNELS[encoding] == 1 else cv2.cvtColor(image, TO_GREY[encoding])


def grey_from_compressed(msg) -> np.ndarray:
    """The uint8 grey image of a ``sensor_msgs/CompressedImage`` (jpeg or png)."""
    form = str(msg.format).lower()
    if "jpeg" not in form and "jpg" not in form and "png" not in form:
        raise UnsupportedImage(f"compressed format {msg.format!r} is not supported (jpeg, png)")
    image = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise UnsupportedImage(f"a {msg.format!r} image that does not decode")
    return image


def grey(msg, msgtype: str) -> np.ndarray:
    return grey_from_compressed(msg) if msgtype == COMPRESSED_TYPE else grey_from_image(msg)


@dataclass(frozen=True)
class CameraInfo:
    """The parts of a ``sensor_msgs/CameraInfo`` MOPP uses, as arrays."""

    width: int
    height: int
    model: str
    K: np.ndarray  # noqa: N815 - REP 104's names
    D: np.ndarray  # noqa: N815
    R: np.ndarray  # noqa: N815
    P: np.ndarray  # noqa: N815
    frame_id: str

    @classmethod
    def from_msg(cls, msg) -> CameraInfo:
        return cls(int(msg.width), int(msg.height), str(msg.distortion_model),
                   np.asarray(msg.k, np.float64).reshape(3, 3), np.asarray(msg.d, np.float64).reshape(-1),
                   np.asarray(msg.r, np.float64).reshape(3, 3), np.asarray(msg.p, np.float64).reshape(3, 4),
                   str(msg.header.frame_id))

    @property
    def rectified(self) -> bool:
        """True when the images need no undistortion or rotation (D zero, R identity)."""
        return bool(np.all(np.abs(self.D) < RECTIFIED_TOLERANCE)
                    and np.allclose(self.R, np.eye(3), atol=RECTIFIED_TOLERANCE))


def stereo_camera(left: CameraInfo, right: CameraInfo, left_topic: str, right_topic: str
                  ) -> tuple[StereoCamera, StereoRectifier | None]:
    """The rectified camera of a stereo pair's CameraInfo, and the rectifier when the images are raw.

    SourceError (naming the topics) for a pair that cannot be a rectified stereo camera: sizes that differ,
    an unknown distortion model, a right P without a positive baseline, or rectified projections that
    disagree on fx, fy, cx or cy.
    """
    if (left.width, left.height) != (right.width, right.height):
        raise SourceError(f"{left_topic} camera_info is {left.width}x{left.height} but {right_topic}'s is "
                          f"{right.width}x{right.height}")
    for info, topic in ((left, left_topic), (right, right_topic)):
        if info.model not in DISTORTION_MODELS:
            raise SourceError(f"{topic} camera_info: distortion model {info.model!r} is not supported "
                              f"({', '.join(m for m in DISTORTION_MODELS if m)})")
        if info.P[0, 0] <= 0 or info.P[1, 1] <= 0 or info.width <= 0 or info.height <= 0:
            raise SourceError(f"{topic} camera_info has no rectified projection P (fx={info.P[0, 0]}) or no size")
    if right.P[0, 3] >= 0:
        raise SourceError(f"{right_topic} camera_info: P[3] = {right.P[0, 3]} holds no baseline (-fx * baseline "
                          "< 0 for the right camera); are the topics swapped?")
    if not np.allclose(left.P[:, :3], right.P[:, :3], rtol=1e-6, atol=1e-6):
        raise SourceError(f"{left_topic} and {right_topic} camera_info: the rectified projections P differ in "
                          "fx, fy, cx or cy (not one rectified stereo pair)")
    size = (left.width, left.height)
    if left.rectified and right.rectified:
        return camera_from_projections(left.P, right.P, *size), None
    rectifier = from_projections(left.K, left.D, left.R, left.P, right.K, right.D, right.R, right.P, size)
    return rectifier.camera, rectifier


__all__ = ["COMPRESSED_TYPE", "IMAGE_TYPE", "IMAGE_TYPES", "INFO_TYPE", "NAVSAT_TYPE", "CameraInfo",
           "UnsupportedImage", "grey", "grey_from_compressed", "grey_from_image", "navsat_fix", "stamp_seconds",
           "stereo_camera"]
