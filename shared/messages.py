"""Message schemas of the MOPP bus: typed dataclasses with a msgpack encoding.

Every message on the wire is a msgpack map ``{"schema": <name>, "v": <version>, <fields>...}``.
:func:`decode` checks the schema name, the version and the type of every field, and runs the
message's own ``validate`` (shapes, ranges), so a malformed or foreign message becomes a
:class:`MessageError` the service logs and counts instead of a crash deeper inside.

Plan and graph replies are JSON (for ``z_get`` users), not msgpack; see services/planner.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 32 * 1024 * 1024  # larger payloads are rejected before unpacking
MAX_CLASSES = 16  # vehicle classes an edge may count (each becomes a planner objective)
MAX_SIGHTINGS = 4096  # per edge message
MAX_SIGHTING_POINTS = 64

# Physical ranges at the contract (issue 22): a finite but absurd number (x = 1e200) passes an isfinite check,
# then overflows the first square or sum downstream (distances, nearest-keyframe search, the Pareto costs) and
# breaks every later query; stored, it broke the planner for good. Each bound is far beyond any real drive, and
# small enough that squares and sums of a few thousand of them stay finite in float64.
MAX_POSITION_M = 1e7  # map coordinates: 10,000 km from the first camera (a quarter of the Earth's circumference)
MAX_ROTATION_ENTRY = 1.5  # entries of a rotation matrix lie in [-1, 1]; the margin tolerates an unorthogonalised one
MAX_DISTANCE_M = 1e7  # a distance travelled between two keyframes, or a loop's length
MAX_DEPTH_M = 1e4  # a stereo point in camera coordinates: 10 km, past any stereo rig's range
MAX_FRAME_INDEX = 10**9  # frame indices and keyframe ids: 115 days of frames at 100 Hz
MAX_PIXELS = 8192  # image width and height, and the range of the principal point
MAX_FOCAL_PX = 1e6  # focal length in pixels: a 1e6 px lens on an 8192 px sensor is a 0.5 degree field of view
MAX_BASELINE_M = 100.0  # stereo baseline


class MessageError(ValueError):
    """A payload that is not a valid message of the expected schema."""


M = TypeVar("M", bound="Message")


@dataclass
class Message:
    """Base of all bus messages. Subclasses set ``SCHEMA`` and may override :meth:`validate`."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = SCHEMA_VERSION

    def validate(self) -> None:
        """Check invariants beyond field types; raise MessageError."""

    def encode(self) -> bytes:
        body = {"schema": self.SCHEMA, "v": self.VERSION}
        body.update(dataclasses.asdict(self))
        return msgpack.packb(body, use_bin_type=True)


def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Decode and validate ``payload`` as a ``cls`` message.

    Raises MessageError naming what is wrong: not msgpack, not a map, another schema, another
    version, a missing or unexpected field, a field of the wrong type, or a failed invariant.
    """
    raw = bytes(payload)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise MessageError(f"{cls.SCHEMA}: payload of {len(raw)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        body = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MessageError(f"{cls.SCHEMA}: payload is not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict):
        raise MessageError(f"{cls.SCHEMA}: expected a map, got {type(body).__name__}")
    schema, version = body.pop("schema", None), body.pop("v", None)
    if schema != cls.SCHEMA:
        raise MessageError(f"expected schema {cls.SCHEMA!r}, got {schema!r}")
    if version != cls.VERSION:
        raise MessageError(f"{cls.SCHEMA}: unsupported schema version {version!r} "
                           f"(this build speaks {cls.VERSION})")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unexpected = sorted(set(body) - names)
    if unexpected:
        raise MessageError(f"{cls.SCHEMA}: unexpected field(s) {unexpected}")
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in body:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise MessageError(f"{cls.SCHEMA}: missing field {f.name!r}")
            continue
        values[f.name] = _check_type(cls.SCHEMA, f.name, body[f.name], hints[f.name])
    message = cls(**values)
    message.validate()
    return message


def _check_type(schema: str, name: str, value: Any, hint: Any) -> Any:
    """Return ``value`` (ints widened to float where a float is expected) or raise MessageError."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return _check_type(schema, name, value, option)
            except MessageError:
                continue
        raise MessageError(f"{schema}: field {name!r} has type {type(value).__name__}, expected {hint}")
    if hint is type(None):
        if value is None:
            return None
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint in (str, bytes):
        if isinstance(value, hint):
            return value
    elif origin is list:
        (item,) = typing.get_args(hint) or (Any,)
        if isinstance(value, list):
            return [_check_type(schema, f"{name}[{i}]", v, item) for i, v in enumerate(value)]
    elif origin is dict:
        key_t, val_t = typing.get_args(hint) or (Any, Any)
        if isinstance(value, dict):
            return {
                _check_type(schema, f"{name} key", k, key_t): _check_type(schema, f"{name}[{k!r}]", v, val_t)
                for k, v in value.items()
            }
    elif isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if isinstance(value, dict):
            return _nested(schema, name, value, hint)
    elif hint is Any:
        return value
    raise MessageError(f"{schema}: field {name!r} has type {type(value).__name__}, expected {hint}")


def _nested(schema: str, name: str, value: dict, cls: type) -> Any:
    """A sub-message (a dataclass inside a message, e.g. :class:`Sighting`): exact fields, each type-checked,
    then its own ``validate(schema)``."""
    fields = dataclasses.fields(cls)
    names = [f.name for f in fields]
    if set(value) != set(names):
        raise MessageError(f"{schema}: {name} ({cls.__name__.lower()}) has keys {', '.join(names)}; "
                           f"got {sorted(map(str, value))[:8]}")
    hints = typing.get_type_hints(cls)
    item = cls(**{f.name: _check_type(schema, f"{name}.{f.name}", value[f.name], hints[f.name]) for f in fields})
    validate = getattr(item, "validate", None)
    if validate is not None:
        validate(schema)
    return item


def _require(condition: bool, schema: str, what: str) -> None:
    if not condition:
        raise MessageError(f"{schema}: {what}")


def _check_pose(schema: str, name: str, pose: list[float]) -> None:
    _require(len(pose) == 12, schema, f"{name} must have 12 numbers (3x4 row-major), got {len(pose)}")
    _require(all(math.isfinite(x) for x in pose), schema, f"{name} has non-finite numbers")
    rotation = [pose[i] for i in (0, 1, 2, 4, 5, 6, 8, 9, 10)]
    _require(all(abs(x) <= MAX_ROTATION_ENTRY for x in rotation), schema,
             f"{name} rotation entries must lie within +-{MAX_ROTATION_ENTRY:g}")
    _require(all(abs(pose[i]) <= MAX_POSITION_M for i in (3, 7, 11)), schema,
             f"{name} position must lie within +-{MAX_POSITION_M:g} m")


def _check_index(schema: str, name: str, value: int, lowest: int = 0) -> None:
    _require(lowest <= value <= MAX_FRAME_INDEX, schema,
             f"{name} must be within [{lowest}, {MAX_FRAME_INDEX:g}], got {_short(value)}")


def _check_keyframe_id(schema: str, name: str, value: int) -> None:
    """A keyframe id: a plain one (``0..MAX_FRAME_INDEX``) or one that carries a vehicle label
    (shared/keyframe_id.py; the merged fleet map's ids, docs/fleet.md) whose index is in that range."""
    from shared.keyframe_id import split_id

    try:
        _label, index = split_id(value)
    except ValueError:
        index = -1
    _require(0 <= index <= MAX_FRAME_INDEX, schema,
             f"{name} must be a keyframe id (plain, or labelled with a vehicle) with an index within "
             f"[0, {MAX_FRAME_INDEX:g}], got {_short(value)}")


def _check_distance(schema: str, name: str, value: float) -> None:
    _require(math.isfinite(value) and 0 <= value <= MAX_DISTANCE_M, schema,
             f"{name} must be finite and >= 0, at most {MAX_DISTANCE_M:g} m, got {_short(value)}")


def _short(value: Any) -> str:
    """A number quoted in an error, cut short (a 4000-digit integer must not make a 4 KB log line)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "..."


def pose_to_list(pose: np.ndarray) -> list[float]:
    """A 4x4 or 3x4 camera-to-world matrix as the 12 row-major numbers of its top 3 rows."""
    return [float(x) for x in np.asarray(pose, dtype=float)[:3, :4].reshape(12)]


def pose_from_list(values: list[float]) -> np.ndarray:
    """The 4x4 matrix of 12 row-major numbers."""
    pose = np.eye(4)
    pose[:3, :4] = np.asarray(values, dtype=float).reshape(3, 4)
    return pose


# --- replay -> slam, detector -------------------------------------------------------------------


@dataclass
class StereoFrame(Message):
    """One rectified grey stereo pair; ``left``/``right`` are raw uint8 rows (height x width)."""

    SCHEMA: ClassVar[str] = "stereo_frame"

    sequence: str
    index: int
    timestamp: float
    width: int
    height: int
    left: bytes
    right: bytes

    def validate(self) -> None:
        _check_index(self.SCHEMA, "index", self.index)
        _check_timestamp(self.SCHEMA, "timestamp", self.timestamp)
        _require(0 < self.width <= MAX_PIXELS and 0 < self.height <= MAX_PIXELS, self.SCHEMA,
                 f"implausible image size {self.width}x{self.height}")
        size = self.width * self.height
        for side in ("left", "right"):
            got = len(getattr(self, side))
            _require(got == size, self.SCHEMA, f"{side} image has {got} bytes, expected {size} "
                     f"({self.width}x{self.height} grey)")

    @classmethod
    def from_arrays(cls, sequence: str, index: int, timestamp: float,
                    left: np.ndarray, right: np.ndarray) -> StereoFrame:
        height, width = left.shape[:2]
        return cls(sequence, int(index), float(timestamp), int(width), int(height),
                   np.ascontiguousarray(left, dtype=np.uint8).tobytes(),
                   np.ascontiguousarray(right, dtype=np.uint8).tobytes())

    def images(self) -> tuple[np.ndarray, np.ndarray]:
        shape = (self.height, self.width)
        return (np.frombuffer(self.left, np.uint8).reshape(shape),
                np.frombuffer(self.right, np.uint8).reshape(shape))


@dataclass
class Calibration(Message):
    """Rectified stereo intrinsics (pixels) and baseline (metres) of a sequence."""

    SCHEMA: ClassVar[str] = "calibration"

    sequence: str
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int
    camera_height: float | None = None  # metres above a flat road, when the source knows it (KITTI: 1.65)

    def validate(self) -> None:
        # Comparisons are written so that NaN fails them (NaN > 0 is False).
        _require(0 < self.fx <= MAX_FOCAL_PX and 0 < self.fy <= MAX_FOCAL_PX, self.SCHEMA,
                 f"focal lengths must be finite pixels within (0, {MAX_FOCAL_PX:g}], got {self.fx!r}, {self.fy!r}")
        _require(-MAX_PIXELS <= self.cx <= 2 * MAX_PIXELS and -MAX_PIXELS <= self.cy <= 2 * MAX_PIXELS, self.SCHEMA,
                 f"principal point must be finite pixels near the image, got {self.cx!r}, {self.cy!r}")
        _require(0 < self.baseline <= MAX_BASELINE_M, self.SCHEMA,
                 f"baseline must be finite metres within (0, {MAX_BASELINE_M:g}], got {self.baseline!r}")
        _require(0 < self.width <= MAX_PIXELS and 0 < self.height <= MAX_PIXELS, self.SCHEMA,
                 f"image size must be within 1-{MAX_PIXELS} pixels, got {self.width}x{self.height}")
        _require(self.camera_height is None or 0 < self.camera_height < 100, self.SCHEMA,
                 f"camera height must be in (0, 100) m, got {self.camera_height}")


@dataclass
class EndOfSequence(Message):
    """The replay has published every frame of ``sequence`` (``frames`` of them, last ``last_index``)."""

    SCHEMA: ClassVar[str] = "end_of_sequence"

    sequence: str
    frames: int
    last_index: int

    def validate(self) -> None:
        # A receiver walks frames up to last_index: an unbounded one froze the detector (issue 22).
        _check_index(self.SCHEMA, "frames", self.frames)
        _check_index(self.SCHEMA, "last_index", self.last_index, lowest=-1)


MAX_IMU_SAMPLES = 2000  # per ImuSamples batch (10 s at 200 Hz)
MAX_TIMESTAMP_S = 1e10  # seconds; a source's clock (data time or Unix time) stays below year 2286


def _check_timestamp(schema: str, name: str, value: float) -> None:
    _require(math.isfinite(value) and abs(value) <= MAX_TIMESTAMP_S, schema,
             f"{name} must be finite seconds within +-{MAX_TIMESTAMP_S:g}, got {value!r}")


@dataclass
class GnssFix(Message):
    """One satellite position fix of the source (KITTI OXTS packet, ``sensor_msgs/NavSatFix``), WGS84.

    ``timestamp`` is on the same clock as the frames' timestamps. ``accuracy`` is the reported
    horizontal standard deviation in metres (0 when the source does not say).
    """

    SCHEMA: ClassVar[str] = "gnss_fix"

    sequence: str
    timestamp: float
    latitude: float
    longitude: float
    altitude: float
    accuracy: float = 0.0

    def validate(self) -> None:
        _check_timestamp(self.SCHEMA, "timestamp", self.timestamp)
        _require(math.isfinite(self.latitude) and -90.0 <= self.latitude <= 90.0, self.SCHEMA,
                 f"latitude must be within [-90, 90] degrees, got {self.latitude!r}")
        _require(math.isfinite(self.longitude) and -180.0 <= self.longitude <= 180.0, self.SCHEMA,
                 f"longitude must be within [-180, 180] degrees, got {self.longitude!r}")
        _require(math.isfinite(self.altitude) and -1e4 <= self.altitude <= 1e5, self.SCHEMA,
                 f"altitude must be within [-1e4, 1e5] m, got {self.altitude!r}")
        _require(math.isfinite(self.accuracy) and 0.0 <= self.accuracy <= 1e5, self.SCHEMA,
                 f"accuracy must be within [0, 1e5] m, got {self.accuracy!r}")


@dataclass
class ImuSamples(Message):
    """A batch of IMU samples (body frame): gyro in rad/s, accelerometer in m/s^2, one row per sample."""

    SCHEMA: ClassVar[str] = "imu_samples"

    sequence: str
    timestamps: list[float]
    gyro: list[list[float]]
    accel: list[list[float]]

    def validate(self) -> None:
        n = len(self.timestamps)
        _require(0 < n <= MAX_IMU_SAMPLES, self.SCHEMA, f"a batch holds 1-{MAX_IMU_SAMPLES} samples, got {n}")
        _require(len(self.gyro) == n and len(self.accel) == n, self.SCHEMA,
                 "timestamps, gyro and accel differ in length")
        for t in self.timestamps:
            _check_timestamp(self.SCHEMA, "timestamp", t)
        for name, rows, bound in (("gyro", self.gyro, 1e3), ("accel", self.accel, 1e4)):
            _require(all(len(r) == 3 and all(math.isfinite(v) and abs(v) <= bound for v in r) for r in rows),
                     self.SCHEMA, f"each {name} sample is 3 finite numbers within +-{bound:g}")


# --- slam -> planner, detector ------------------------------------------------------------------


@dataclass
class KeyframeEvent(Message):
    """A new keyframe: its pose (camera-to-world 3x4) and the odometry edge from ``prev_id``.

    ``distance`` is the distance travelled from ``prev_id`` (sum of per-frame camera-centre steps);
    ``prev_frame_index`` lets the detector close the edge without waiting for other messages.
    """

    SCHEMA: ClassVar[str] = "keyframe"

    id: int
    frame_index: int
    timestamp: float
    pose: list[float]
    prev_id: int | None
    prev_frame_index: int | None
    distance: float
    sequence: str = ""

    def validate(self) -> None:
        _check_pose(self.SCHEMA, "pose", self.pose)
        _check_keyframe_id(self.SCHEMA, "id", self.id)
        _check_index(self.SCHEMA, "frame_index", self.frame_index)
        if self.prev_id is not None:
            _check_keyframe_id(self.SCHEMA, "prev_id", self.prev_id)
        if self.prev_frame_index is not None:
            _check_index(self.SCHEMA, "prev_frame_index", self.prev_frame_index)
        _check_timestamp(self.SCHEMA, "timestamp", self.timestamp)
        _check_distance(self.SCHEMA, "distance", self.distance)
        _require((self.prev_id is None) == (self.prev_frame_index is None), self.SCHEMA,
                 "prev_id and prev_frame_index must both be set or both be null")


@dataclass
class LoopEvent(Message):
    """An accepted, geometrically verified loop closure between keyframes ``a`` (older) and ``b``."""

    SCHEMA: ClassVar[str] = "loop"

    a: int
    b: int
    relative_pose: list[float]
    inliers: int
    distance: float

    def validate(self) -> None:
        _check_pose(self.SCHEMA, "relative_pose", self.relative_pose)
        _check_keyframe_id(self.SCHEMA, "a", self.a)
        _check_keyframe_id(self.SCHEMA, "b", self.b)
        _require(self.a != self.b, self.SCHEMA, "a loop needs two different keyframes")
        _check_distance(self.SCHEMA, "distance", self.distance)


@dataclass
class PosesEvent(Message):
    """Optimised keyframe poses after a pose-graph optimisation (``version`` increases)."""

    SCHEMA: ClassVar[str] = "poses"

    version: int
    ids: list[int]
    poses: list[list[float]]

    def validate(self) -> None:
        _require(len(self.ids) == len(self.poses), self.SCHEMA, "ids and poses differ in length")
        for i, pose in zip(self.ids, self.poses):
            _check_keyframe_id(self.SCHEMA, "keyframe id", i)
            _check_pose(self.SCHEMA, f"pose of keyframe {i}", pose)


@dataclass
class SlamStatus(Message):
    """A change of tracking state, e.g. ``lost`` or ``recovered``, with a human-readable reason."""

    SCHEMA: ClassVar[str] = "slam_status"

    frame_index: int
    state: str
    message: str

    def validate(self) -> None:
        _check_index(self.SCHEMA, "frame_index", self.frame_index, lowest=-1)


# --- detector -> planner ------------------------------------------------------------------------


@dataclass
class Sighting:
    """One counted track of an :class:`EdgeCounts` (a sub-message: a msgpack map inside the message).

    ``a -> b`` is the edge it was counted on, ``cls`` the class it was counted as, ``points`` its
    camera-frame positions ``[frame, x, y, z]`` in metres, nearest first (services/detector/sightings.py). The
    planner makes landmarks of them (docs/places.md). On the wire it is the map ``{"track", "cls", "a", "b",
    "points"}``, exactly as the untyped form was, so stored state stays readable.

    >>> s = Sighting(4, "car", 0, 1, [[12, 1.5, 0.2, 9.0]])
    >>> decode(EdgeCounts, EdgeCounts(0, 1, {"car": 1}, "tracked", 10, 0, sightings=[s]).encode()).sightings == [s]
    True
    """

    track: int
    cls: str
    a: int
    b: int
    points: list[list[int | float]] = field(default_factory=list)

    def validate(self, schema: str = "sighting") -> None:
        _require(0 < len(self.cls) <= 32, schema, "sighting class must have 1-32 characters")
        _require(len(self.points) <= MAX_SIGHTING_POINTS, schema,
                 f"sighting points must be a list of at most {MAX_SIGHTING_POINTS}")
        _require(0 <= self.track <= MAX_FRAME_INDEX, schema, f"sighting track must be within [0, {MAX_FRAME_INDEX:g}]")
        _check_keyframe_id(schema, "sighting a", self.a)
        _check_keyframe_id(schema, "sighting b", self.b)
        for point in self.points:
            _require(isinstance(point, list) and len(point) == 4
                     and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in point)
                     and all(math.isfinite(v) for v in point), schema,
                     "a sighting point is [frame, x, y, z] with finite numbers")
            _require(0 <= point[0] <= MAX_FRAME_INDEX and all(abs(v) <= MAX_DEPTH_M for v in point[1:]), schema,
                     f"a sighting point's frame must be within [0, {MAX_FRAME_INDEX:g}] "
                     f"and its x, y, z within +-{MAX_DEPTH_M:g} m")

    @classmethod
    def from_wire(cls, item: object, schema: str = "sighting") -> Sighting:
        """From its wire map (a JSON cache, a test); MessageError when it is not one."""
        if not isinstance(item, dict):
            raise MessageError(f"{schema}: a sighting must be a map, got {type(item).__name__}")
        return _nested(schema, "sighting", item, cls)

    def to_wire(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class EdgeCounts(Message):
    """Vehicles counted along the odometry edge ``a -> b`` (see services/detector/counting.py).

    ``revision`` grows when a count is republished (late frames, restart); the planner keeps the
    highest revision. ``detections`` optionally carries per-frame boxes for visualisation.
    """

    SCHEMA: ClassVar[str] = "edge_counts"

    a: int
    b: int
    counts: dict[str, int]
    rule: str
    frames_processed: int
    frames_skipped: int
    revision: int = 0
    detections: list[Any] | None = None
    first_frame: int = -1  # the frames the edge covers, inclusive (-1: not stated)
    last_frame: int = -1
    # Counted tracks that ended on this edge's frames (:class:`Sighting`).
    sightings: list[Sighting] = field(default_factory=list)

    def validate(self) -> None:
        _require(len(self.sightings) <= MAX_SIGHTINGS, self.SCHEMA, f"at most {MAX_SIGHTINGS} sightings")
        for item in self.sightings:
            item.validate(self.SCHEMA)
        _require(len(self.counts) <= MAX_CLASSES, self.SCHEMA, f"at most {MAX_CLASSES} classes, got {len(self.counts)}")
        _require(all(0 < len(name) <= 32 for name in self.counts), self.SCHEMA, "class names must have 1-32 characters")
        _require(all(v >= 0 for v in self.counts.values()), self.SCHEMA, "counts must be >= 0")
        _require(all(v <= MAX_FRAME_INDEX for v in self.counts.values()), self.SCHEMA,
                 f"counts must be <= {MAX_FRAME_INDEX:g}")
        _require(self.frames_processed >= 0 and self.frames_skipped >= 0, self.SCHEMA,
                 "frame counters must be >= 0")
        _check_keyframe_id(self.SCHEMA, "a", self.a)
        _check_keyframe_id(self.SCHEMA, "b", self.b)
        for name in ("frames_processed", "frames_skipped", "revision"):
            _check_index(self.SCHEMA, name, getattr(self, name))
        for name in ("first_frame", "last_frame"):
            _check_index(self.SCHEMA, name, getattr(self, name), lowest=-1)


# --- slam -> fleet (docs/fleet.md) -------------------------------------------------------------

PLACE_WORDS = 2048  # global descriptor length: 8 tables x 256 buckets of ORB bits (services/fleet/descriptors.py)
MAX_PLACE_FEATURES = 1000  # ORB features per place descriptor
ORB_BYTES = 32


def _check_features(schema: str, n: int, keypoints: bytes, descriptors: bytes) -> None:
    _require(0 <= n <= MAX_PLACE_FEATURES, schema, f"features must be 0-{MAX_PLACE_FEATURES}, got {_short(n)}")
    _require(len(keypoints) == 8 * n, schema, f"keypoints must be {n} float32 pairs ({8 * n} bytes), "
             f"got {len(keypoints)}")
    _require(len(descriptors) == ORB_BYTES * n, schema, f"descriptors must be {n} ORB rows "
             f"({ORB_BYTES * n} bytes), got {len(descriptors)}")
    pixels = np.frombuffer(keypoints, np.float32)
    _require(bool(np.isfinite(pixels).all()) and bool((np.abs(pixels) <= 2 * MAX_PIXELS).all()), schema,
             "keypoints must be finite pixels near the image")


@dataclass
class PlaceDescriptor(Message):
    """A compact description of one keyframe's place, for inter-vehicle place recognition (docs/fleet.md).

    ``words`` is the global descriptor (``PLACE_WORDS`` bucket counts, one byte each, of the keyframe's ORB
    descriptors hashed on fixed bit subsets); ``keypoints`` (float32 pixels, n x 2) and ``descriptors``
    (ORB, n x 32 bytes) are the keyframe's strongest stereo features, which the owner of a candidate
    keyframe needs to verify a match. No image: a few kB per keyframe. ``keyframe`` is the vehicle's own id.
    """

    SCHEMA: ClassVar[str] = "place_descriptor"

    vehicle: str
    keyframe: int
    frame_index: int
    words: bytes
    n: int
    keypoints: bytes
    descriptors: bytes

    def validate(self) -> None:
        _require(0 < len(self.vehicle) <= 63, self.SCHEMA, "vehicle must have 1-63 characters")
        _check_keyframe_id(self.SCHEMA, "keyframe", self.keyframe)
        _check_index(self.SCHEMA, "frame_index", self.frame_index)
        _require(len(self.words) == PLACE_WORDS, self.SCHEMA,
                 f"words must be {PLACE_WORDS} bytes, got {len(self.words)}")
        _check_features(self.SCHEMA, self.n, self.keypoints, self.descriptors)

    def features(self) -> tuple[np.ndarray, np.ndarray]:
        """``(keypoints (n, 2) float32, descriptors (n, 32) uint8)``."""
        return (np.frombuffer(self.keypoints, np.float32).reshape(self.n, 2),
                np.frombuffer(self.descriptors, np.uint8).reshape(self.n, ORB_BYTES))


@dataclass
class VerifyRequest(Message):
    """Payload of ``<vehicle>/slam/verify``: does my keyframe ``candidate`` see the place of ``query``?

    ``query`` is the other vehicle's :class:`PlaceDescriptor` (encoded, validated with its own rules)."""

    SCHEMA: ClassVar[str] = "verify_request"

    candidate: int
    query: bytes

    def validate(self) -> None:
        _check_keyframe_id(self.SCHEMA, "candidate", self.candidate)
        _require(0 < len(self.query) <= MAX_MESSAGE_BYTES, self.SCHEMA, "query must be an encoded place descriptor")

    def place(self) -> PlaceDescriptor:
        return decode(PlaceDescriptor, self.query)


@dataclass
class VerifyReply(Message):
    """Answer of ``<vehicle>/slam/verify``: the query keyframe's pose in the candidate's camera frame
    (``relative_pose``, 3x4 row-major ``T_candidate_query``) with its inlier count, or a refusal (``verified``
    false, ``reason`` says why, ``relative_pose`` empty)."""

    SCHEMA: ClassVar[str] = "verify_reply"

    candidate: int
    keyframe: int
    verified: bool
    reason: str
    matches: int
    inliers: int
    relative_pose: list[float] = field(default_factory=list)

    def validate(self) -> None:
        _check_keyframe_id(self.SCHEMA, "candidate", self.candidate)
        _check_keyframe_id(self.SCHEMA, "keyframe", self.keyframe)
        _require(0 <= self.inliers <= self.matches <= 100 * MAX_PLACE_FEATURES, self.SCHEMA,
                 "inliers and matches must satisfy 0 <= inliers <= matches")
        _require(len(self.reason) <= 300, self.SCHEMA, "reason must have at most 300 characters")
        if self.verified:
            _check_pose(self.SCHEMA, "relative_pose", self.relative_pose)
        else:
            _require(not self.relative_pose, self.SCHEMA, "a refusal carries no relative pose")


# --- late joiners ------------------------------------------------------------------------------


@dataclass
class GraphSnapshot(Message):
    """The SLAM graph so far (answer of ``mopp/slam/graph``): each item an encoded message.

    Carrying encoded KeyframeEvent / LoopEvent / PosesEvent bytes lets the receiver validate
    every item with the same rules as live messages.
    """

    SCHEMA: ClassVar[str] = "graph_snapshot"

    keyframes: list[bytes]
    loops: list[bytes]
    poses: bytes | None = None

    def items(self) -> list[tuple[str, bytes]]:
        """``(kind, encoded message)`` in the order a receiver applies them (see shared.runtime.apply_items)."""
        return ([("keyframe", k) for k in self.keyframes] + [("loop", lp) for lp in self.loops]
                + ([("poses", self.poses)] if self.poses is not None else []))


@dataclass
class CountsSnapshot(Message):
    """Every edge count the detector has published (answer of ``mopp/detector/counts``)."""

    SCHEMA: ClassVar[str] = "counts_snapshot"

    edges: list[bytes]

    def items(self) -> list[tuple[str, bytes]]:
        return [("counts", edge) for edge in self.edges]


@dataclass
class PlacesSnapshot(Message):
    """Every place descriptor a SLAM has published (answer of ``<vehicle>/slam/places``): each item an encoded
    :class:`PlaceDescriptor`, validated by the receiver with the live message's rules. Apart from
    ``slam/graph`` because only the fleet needs them (~18 kB a keyframe), not every planner that joins late."""

    SCHEMA: ClassVar[str] = "places_snapshot"

    places: list[bytes]

    def items(self) -> list[tuple[str, bytes]]:
        return [("descriptor", place) for place in self.places]


ALL_MESSAGES: tuple[type[Message], ...] = (
    StereoFrame, Calibration, EndOfSequence, GnssFix, ImuSamples, KeyframeEvent, LoopEvent, PosesEvent, SlamStatus,
    EdgeCounts, GraphSnapshot, CountsSnapshot, PlaceDescriptor, PlacesSnapshot, VerifyRequest,
    VerifyReply,
)

__all__ = [
    "ALL_MESSAGES", "Calibration", "CountsSnapshot", "EdgeCounts", "EndOfSequence", "GnssFix", "GraphSnapshot",
    "ImuSamples", "KeyframeEvent", "LoopEvent", "Message",
    "MessageError", "PlaceDescriptor", "PlacesSnapshot", "PosesEvent", "Sighting", "SlamStatus", "StereoFrame",
    "VerifyReply",
    "VerifyRequest", "decode", "field", "pose_from_list", "pose_to_list",
]
