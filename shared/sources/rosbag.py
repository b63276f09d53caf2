"""A ROS 2 bag (rosbag2 folder with ``metadata.yaml``, ``.mcap`` or ``.db3`` storage) as a camera source.

Read with ``rosbags`` (``AnyReader``; the optional extra ``.[ros2]``). Opening makes one pass over the bag:
it finds the stereo pair (``--left-topic/--right-topic``, or the one pair of image topics whose names,
or whose camera_info frame ids, say left and right), takes each side's first ``CameraInfo`` (rectifying
when the images are raw: shared/sources/ros_image.py), pairs left and right by header stamp within half a
frame period, and reads ``NavSatFix`` fixes when there are any. What it cannot use (unpaired frames, an
unknown encoding, a corrupt message, an image whose size disagrees with its camera_info) is counted and
reported in one line per cause; the rest plays. Frames are read back from the bag on demand, so a long bag
is not held in memory. Timestamps are seconds since the first pair's left stamp; fixes share that clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.camera_source import SourceError, frame_rate
from shared.messages import GnssFix
from shared.sources.ros_image import (
    IMAGE_TYPES,
    INFO_TYPE,
    NAVSAT_TYPE,
    CameraInfo,
    UnsupportedImage,
    grey,
    navsat_fix,
    stamp_seconds,
    stereo_camera,
)

PAIR_TOLERANCE = 0.5  # of a frame period: left and right stamps closer than this are one pair


def bag_folder(path: Path) -> Path | None:
    """The rosbag2 folder of ``path`` (the folder, or a .mcap/.db3 file inside one), else None."""
    folder = path.parent if path.is_file() and path.suffix in (".mcap", ".db3") else path
    return folder if (folder / "metadata.yaml").is_file() else None


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@dataclass
class _Side:
    """One camera's image messages: (header stamp, log time) per usable message, and its camera_info."""

    topic: str
    msgtype: str
    stamps: list[float] = field(default_factory=list)
    log_times: list[int] = field(default_factory=list)
    info: CameraInfo | None = None
    problems: dict[str, list[str]] = field(default_factory=dict)

    def problem(self, cause: str, where: str) -> None:
        self.problems.setdefault(cause, []).append(where)


def info_topic_for(image_topic: str, info_topics: list[str]) -> str | None:
    """The camera_info topic of an image topic: the one in the deepest namespace that contains it.

    >>> info_topic_for("/stereo/left/image_raw/compressed", ["/stereo/left/camera_info", "/stereo/right/camera_info"])
    '/stereo/left/camera_info'
    """
    best, depth = None, -1
    for topic in info_topics:
        namespace = topic.rsplit("/", 1)[0]
        if image_topic.startswith(namespace + "/") and namespace.count("/") > depth:
            best, depth = topic, namespace.count("/")
    return best


def find_stereo_pair(image_topics: list[str], frame_ids: dict[str, str], bag: Path) -> tuple[str, str]:
    """The (left, right) image topics: the one pair named left/right, by topic or by camera_info frame id.

    >>> find_stereo_pair(["/cam/left/image_rect", "/cam/right/image_rect"], {}, Path("b"))
    ('/cam/left/image_rect', '/cam/right/image_rect')
    """
    for name_of in (lambda t: t.lower(), lambda t: frame_ids.get(t, "").lower()):
        lefts = [t for t in image_topics if "left" in name_of(t)]
        rights = [t for t in image_topics if "right" in name_of(t)]
        if len(lefts) == 1 and len(rights) == 1 and lefts != rights:
            return lefts[0], rights[0]
    raise SourceError(f"{bag}: cannot tell the stereo pair among the image topics {', '.join(image_topics)}; "
                      "pass --left-topic and --right-topic")


def pair_by_stamp(left: list[float], right: list[float], tolerance: float) -> list[tuple[int, int]]:
    """Index pairs (left, right) of stamps closer than ``tolerance``, one-to-one, in time order.

    >>> pair_by_stamp([0.0, 0.1, 0.2, 0.3], [0.001, 0.2, 0.26, 0.5], 0.05)
    [(0, 0), (2, 1), (3, 2)]
    """
    order_r = np.argsort(right)
    sorted_r = np.asarray(right)[order_r]
    pairs, used = [], set()
    for i in np.argsort(left):
        j = int(np.searchsorted(sorted_r, left[i]))
        candidates = [k for k in (j - 1, j) if 0 <= k < len(sorted_r) and k not in used]
        if not candidates:
            continue
        k = min(candidates, key=lambda c: abs(sorted_r[c] - left[i]))
        if abs(sorted_r[k] - left[i]) < tolerance:
            used.add(k)
            pairs.append((int(i), int(order_r[k])))
    return pairs


class RosbagSource:
    """A stereo pair of a rosbag2 behind the CameraSource protocol; ``close()`` (or a with-block) ends it."""

    kind = "rosbag"
    camera_height: float | None = None  # not in the format: --camera-height on the detector gives it

    def __init__(self, folder: Path, reader, left: _Side, right: _Side, pairs: list[tuple[int, int]],
                 gnss_raw: list[tuple[float, float, float, float, float]], warnings: list[str]) -> None:
        self.folder = folder
        self.sequence = folder.name
        self._reader = reader
        self._left, self._right = left, right
        if left.info is None or right.info is None:  # open() refuses a side without camera_info first
            raise SourceError(f"{folder}: a stereo side has no camera_info")
        self.calibration, self.rectifier = stereo_camera(left.info, right.info, left.topic, right.topic)
        self._pairs = pairs
        stamps = np.array([left.stamps[i] for i, _ in pairs])
        self.stamp0 = float(stamps[0])
        self.timestamps = stamps - self.stamp0
        self.frame_indices = np.arange(len(pairs))
        self.rate_hz = frame_rate(self.timestamps)
        self.ground_truth = None
        self.warnings = warnings
        self._connections = {c.topic: c for c in reader.connections}
        self._gnss = [GnssFix(self.sequence, t - self.stamp0, lat, lon, alt, acc)
                      for t, lat, lon, alt, acc in gnss_raw]

    @classmethod
    def open(cls, path: str | Path, left_topic: str | None = None, right_topic: str | None = None,
             start: int | None = None, end: int | None = None) -> RosbagSource:
        try:
            from rosbags.highlevel import AnyReader
        except ImportError:
            raise SourceError("reading ROS 2 bags needs rosbags: pip install -e '.[ros2]'") from None
        folder = bag_folder(Path(path))
        if folder is None:
            raise SourceError(f"{path}: not a rosbag2 folder (no metadata.yaml)")
        reader = AnyReader([folder], default_typestore=typestore())
        try:
            reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises its own kinds for a broken bag
            first_line = " ".join(str(exc).split())[:160]  # YAML errors span several lines
            raise SourceError(f"{folder}: not a readable rosbag2 ({type(exc).__name__}: {first_line})") from None
        try:
            return cls._index(folder, reader, left_topic, right_topic, start, end)
        except BaseException:
            reader.close()
            raise

    @classmethod
    def _index(cls, folder: Path, reader, left_topic, right_topic, start, end) -> RosbagSource:
        by_type: dict[str, list[str]] = {}
        for connection in reader.connections:
            by_type.setdefault(connection.msgtype, []).append(connection.topic)
        image_topics = sorted({t for kind in IMAGE_TYPES for t in by_type.get(kind, [])})
        if not image_topics:
            raise SourceError(f"{folder}: the bag has no image topic (sensor_msgs/Image or CompressedImage)")
        info_topics = sorted(set(by_type.get(INFO_TYPE, [])))
        infos = cls._first_infos(reader, info_topics)
        if left_topic is None or right_topic is None:
            frame_ids = {t: infos[i].frame_id for t in image_topics
                         if (i := info_topic_for(t, info_topics)) in infos}
            left_topic, right_topic = find_stereo_pair(image_topics, frame_ids, folder)
        sides = []
        for topic in (left_topic, right_topic):
            if topic not in image_topics:
                raise SourceError(f"{folder}: no image topic {topic} (image topics: {', '.join(image_topics)})")
            info = info_topic_for(topic, info_topics)
            if info is None or info not in infos:
                raise SourceError(f"{folder}: no camera_info for {topic} (a CameraInfo topic beside it, such as "
                                  f"{topic.rsplit('/', 1)[0]}/camera_info)")
            msgtype = next(c.msgtype for c in reader.connections if c.topic == topic)
            sides.append(_Side(topic, msgtype, info=infos[info]))
        left, right = sides
        gnss_raw = cls._scan(reader, left, right, by_type.get(NAVSAT_TYPE, []))
        warnings = [f"{side.topic}: {len(where)} frame(s) skipped: {cause} (first at {where[0]})"
                    for side in (left, right) for cause, where in side.problems.items()]
        if not left.stamps or not right.stamps:
            empty = left if not left.stamps else right
            raise SourceError(f"{folder}: no usable image on {empty.topic}" +
                              (f" ({warnings[0]})" if warnings else ""))
        period = 1.0 / frame_rate(sorted(left.stamps), default=1.0)
        pairs = pair_by_stamp(left.stamps, right.stamps, PAIR_TOLERANCE * period)
        unpaired = len(left.stamps) + len(right.stamps) - 2 * len(pairs)
        if not pairs:
            raise SourceError(f"{folder}: no left frame on {left.topic} has a right frame on {right.topic} within "
                              f"half a frame period ({1000 * PAIR_TOLERANCE * period:.1f} ms): mismatched stamps")
        if unpaired:
            warnings.append(f"{folder}: {unpaired} frame(s) of {left.topic} / {right.topic} have no partner within "
                            f"{1000 * PAIR_TOLERANCE * period:.1f} ms and are skipped")
        first = 0 if start is None else int(start)
        last = len(pairs) if end is None else int(end)
        if not 0 <= first < last <= len(pairs):
            raise SourceError(f"{folder}: frame range [{first}, {last}) is outside 0..{len(pairs)}")
        return cls(folder, reader, left, right, pairs[first:last], gnss_raw, warnings)

    @staticmethod
    def _first_infos(reader, info_topics: list[str]) -> dict[str, CameraInfo]:
        infos: dict[str, CameraInfo] = {}
        connections = [c for c in reader.connections if c.topic in info_topics]
        for connection, _, raw in reader.messages(connections=connections):
            if connection.topic in infos:
                if len(infos) == len(info_topics):
                    break
                continue
            try:
                infos[connection.topic] = CameraInfo.from_msg(reader.deserialize(raw, connection.msgtype))
            except Exception:  # noqa: BLE001 - a corrupt one: the next message of the topic may do
                continue
        return infos

    @staticmethod
    def _scan(reader, left: _Side, right: _Side, navsat_topics: list[str]) -> list[tuple]:
        """Index the usable images of both sides (decoding each once) and read the GNSS fixes."""
        sides = {left.topic: left, right.topic: right}
        connections = [c for c in reader.connections if c.topic in sides or c.topic in navsat_topics]
        gnss = []
        for connection, log_time, raw in reader.messages(connections=connections):
            where = f"{log_time / 1e9:.3f} s"
            try:
                msg = reader.deserialize(raw, connection.msgtype)
            except Exception as exc:  # noqa: BLE001 - a corrupt message is one line, the rest plays
                if connection.topic in sides:
                    sides[connection.topic].problem(f"corrupt message ({type(exc).__name__})", where)
                continue
            if connection.topic not in sides:
                if (fix := navsat_fix(msg)) is not None:
                    gnss.append(fix)
                continue
            side = sides[connection.topic]
            try:
                image = grey(msg, connection.msgtype)
            except UnsupportedImage as exc:
                side.problem(str(exc), where)
                continue
            info = side.info
            if info is not None and image.shape != (info.height, info.width):
                side.problem(f"image {image.shape[1]}x{image.shape[0]} disagrees with its camera_info "
                             f"({info.width}x{info.height})", where)
                continue
            side.stamps.append(stamp_seconds(msg.header))
            side.log_times.append(int(log_time))
        return gnss

    def _image(self, side: _Side, index: int) -> np.ndarray:
        log_time, stamp = side.log_times[index], side.stamps[index]
        connection = self._connections[side.topic]
        for _, _, raw in self._reader.messages(connections=[connection], start=log_time, stop=log_time + 1):
            msg = self._reader.deserialize(raw, connection.msgtype)
            if stamp_seconds(msg.header) == stamp:
                return grey(msg, connection.msgtype)
        raise SourceError(f"{self.folder}: the {side.topic} image at {log_time / 1e9:.3f} s cannot be read back")

    def __len__(self) -> int:
        return len(self._pairs)

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        li, ri = self._pairs[i]
        left, right = self._image(self._left, li), self._image(self._right, ri)
        return self.rectifier(left, right) if self.rectifier is not None else (left, right)

    def gnss(self) -> list[GnssFix]:
        return list(self._gnss)

    def imu(self) -> list:
        return []

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> RosbagSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["RosbagSource", "bag_folder", "find_stereo_pair", "info_topic_for", "pair_by_stamp"]
