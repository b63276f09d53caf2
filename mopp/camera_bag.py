"""A camera source as ROS 2 camera messages and rosbag2 bags, written with rosbags (the types on the wire).

What a ROS 2 stereo driver publishes (``sensor_msgs`` Image, CompressedImage, CameraInfo and NavSatFix,
rosbags' CDR, Jazzy type set), built from any :class:`~shared.camera_source.CameraSource`: the bag tests
write bags of KITTI frames with it (rectified, or raw with a made-up distortion applied), and the live
camera source's test and bench publish with it (mopp/ros2_camera_driver.py).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from shared.camera import StereoCamera

PLUMB_BOB_D = np.array([-0.08, 0.02, 0.0008, -0.0005, 0.0])  # made up, mild: k1 k2 t1 t2 k3


def store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def header(ts, seconds: float, frame_id: str):
    ns = int(round(seconds * 1e9))
    return ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](
        sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame_id)


def image_msg(ts, seconds: float, frame_id: str, grey: np.ndarray, encoding: str = "mono8"):
    if encoding == "mono8":
        data = grey
    elif encoding == "mono16":
        data = (grey.astype("<u2") << 8).view(np.uint8).reshape(grey.shape[0], -1)
    elif encoding in ("bgr8", "rgb8"):
        data = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    else:  # an encoding MOPP does not read: the bytes of mono8
        data = grey
    data = np.ascontiguousarray(data)
    return ts.types["sensor_msgs/msg/Image"](
        header=header(ts, seconds, frame_id), height=grey.shape[0], width=grey.shape[1], encoding=encoding,
        is_bigendian=0, step=data.strides[0], data=data.reshape(-1).view(np.uint8))


def compressed_msg(ts, seconds: float, frame_id: str, grey: np.ndarray, fmt: str = "png"):
    ok, buffer = cv2.imencode(f".{fmt}", grey)
    assert ok
    return ts.types["sensor_msgs/msg/CompressedImage"](header=header(ts, seconds, frame_id), format=fmt,
                                                        data=buffer.reshape(-1))


def camera_info_msg(ts, seconds: float, frame_id: str, camera: StereoCamera, right: bool,
                    d: np.ndarray | None = None, size: tuple[int, int] | None = None):
    """CameraInfo of one side of ``camera``: raw with distortion ``d`` (K = P's intrinsics), or rectified."""
    k = camera.K
    p = np.hstack([k, [[-camera.fx * camera.baseline if right else 0.0], [0.0], [0.0]]])
    t = ts.types
    width, height = size or (camera.width, camera.height)
    return t["sensor_msgs/msg/CameraInfo"](
        header=header(ts, seconds, frame_id), height=height, width=width, distortion_model="plumb_bob",
        d=np.zeros(5) if d is None else np.asarray(d, np.float64), k=k.reshape(-1), r=np.eye(3).reshape(-1),
        p=p.reshape(-1), binning_x=0, binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def navsat_msg(ts, seconds: float, lat: float, lon: float, alt: float):
    t = ts.types
    return t["sensor_msgs/msg/NavSatFix"](
        header=header(ts, seconds, "gps"), status=t["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
        latitude=lat, longitude=lon, altitude=alt, position_covariance=np.diag([0.09, 0.09, 0.25]).reshape(-1),
        position_covariance_type=2)


def distortion_map(camera: StereoCamera, d: np.ndarray) -> np.ndarray:
    """For each raw pixel of a camera with intrinsics ``camera.K`` and distortion ``d``, where it lies in
    the rectified image ((h, w, 2) float32, for cv2.remap)."""
    h, w = camera.height, camera.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    raw_pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    undistorted = cv2.undistortPointsIter(raw_pixels, camera.K, d, None, camera.K,
                                          (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6))
    return undistorted.reshape(h, w, 2).astype(np.float32)


def distort(rectified: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """The raw image (cubic interpolation) of a rectified one, through :func:`distortion_map`."""
    return cv2.remap(rectified, maps[..., 0], maps[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


def write_bag(path: Path, source, count: int, *, raw: bool = False, storage: str = "mcap",
              encoding: str = "mono8", compressed: str | None = None, gnss: bool = False,
              topics: tuple[str, str] = ("/stereo/left/image_raw", "/stereo/right/image_raw")) -> Path:
    """A rosbag2 of the first ``count`` pairs of ``source`` (left/right Image + CameraInfo each frame),
    stamped with the source's timestamps from 1.7e9 s; raw: distorted with PLUMB_BOB_D."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = store()
    camera = source.calibration
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    maps = distortion_map(camera, PLUMB_BOB_D) if raw else None
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        sides = []
        for topic, frame_id in zip(topics, ("camera_left", "camera_right")):
            info_topic = topic.rsplit("/", 1)[0] + "/camera_info"
            sides.append((writer.add_connection(topic, image_type, typestore=ts),
                          writer.add_connection(info_topic, "sensor_msgs/msg/CameraInfo", typestore=ts), frame_id))
        fix = writer.add_connection("/gps/fix", "sensor_msgs/msg/NavSatFix", typestore=ts) if gnss else None
        for i in range(count):
            stamp = 1.7e9 + float(source.timestamps[i])
            ns = int(round(stamp * 1e9))
            for (image_conn, info_conn, frame_id), grey, right in zip(sides, source.read(i), (False, True)):
                if raw:
                    grey = distort(grey, maps)
                msg = (compressed_msg(ts, stamp, frame_id, grey, compressed) if compressed
                       else image_msg(ts, stamp, frame_id, grey, encoding))
                writer.write(image_conn, ns, ts.serialize_cdr(msg, image_type))
                info = camera_info_msg(ts, stamp, frame_id, camera, right, PLUMB_BOB_D if raw else None)
                writer.write(info_conn, ns, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
            if fix is not None:
                writer.write(fix, ns, ts.serialize_cdr(navsat_msg(ts, stamp, 49.0 + 1e-5 * i, 8.4, 112.0),
                                                       "sensor_msgs/msg/NavSatFix"))
    return path
