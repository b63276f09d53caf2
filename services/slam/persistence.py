"""How the slam service keeps its map on disk, so that a restarted SLAM (``kill -9``) resumes it.

Everything lives in one :class:`shared.store.MessageStore` (SQLite, one atomic transaction per write; see
shared/store.py for why SQLite). Slots:

- ``calibration``: the :class:`Calibration` the map was built with (a resume needs the same camera);
- ``keyframe/<id>``: the :class:`KeyframeEvent` as published (pose as tracked by the front end);
- ``loop/<a>/<b>``: every accepted :class:`LoopEvent`;
- ``poses``: the latest :class:`PosesEvent` (optimised keyframe poses);
- blob ``features/<id>``: what the SLAM itself needs of a keyframe (keypoints, descriptors, 3-D points,
  thumbnail, tracked pose), as an ``.npz`` archive (no pickles);
- blob ``last_images``: the stereo pair of the newest keyframe, tagged with its id (relocalisation after a
  restart re-makes that keyframe's 3-D points at every depth from it: see services/slam/system.py).

Write order makes a crash at any instant safe: a keyframe's features and images are written before its
event, and :func:`load_state` keeps only keyframes with both and images only with the id of the newest
keyframe kept, so a torn keyframe is simply absent (its id is reused).
Rows that do not decode are counted in :attr:`StoredMap.unreadable`, never trusted.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.slam.keyframes import Keyframe
from shared.messages import Calibration, KeyframeEvent, LoopEvent, PosesEvent
from shared.runtime import apply_items
from shared.store import MessageStore

__all__ = [
    "FeatureBlobError", "StoredMap", "SlamStore", "decode_features", "encode_features", "load_state",
    "optimised_events",
]

FEATURE_ARRAYS = ("keypoints", "descriptors", "points_cam", "thumbnail", "pose")


class FeatureBlobError(ValueError):
    """A stored keyframe feature blob is not a readable archive of the expected arrays."""


def encode_features(keyframe: Keyframe) -> bytes:
    """The arrays of ``keyframe`` the SLAM needs to resume, as ``.npz`` bytes (~60 kB for 1000 features)."""
    buffer = io.BytesIO()
    np.savez(buffer, keypoints=np.asarray(keyframe.keypoints, np.float32),
             descriptors=np.asarray(keyframe.descriptors, np.uint8),
             points_cam=np.asarray(keyframe.points_cam, np.float64),
             thumbnail=np.asarray(keyframe.thumbnail, np.float32), pose=np.asarray(keyframe.pose, np.float64))
    return buffer.getvalue()


def decode_features(data: bytes) -> dict[str, np.ndarray]:
    """Inverse of :func:`encode_features`; raises :class:`FeatureBlobError` on anything else."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in FEATURE_ARRAYS}
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise FeatureBlobError(f"feature blob is not a keyframe archive: {type(exc).__name__}: {exc}") from None
    n = len(arrays["keypoints"])
    shapes_ok = (arrays["keypoints"].shape == (n, 2) and arrays["descriptors"].shape == (n, 32)
                 and arrays["points_cam"].shape == (n, 3) and arrays["pose"].shape == (4, 4)
                 and arrays["thumbnail"].ndim == 2)
    if not shapes_ok:
        raise FeatureBlobError("feature blob arrays have inconsistent shapes: "
                               + ", ".join(f"{k} {v.shape}" for k, v in arrays.items()))
    return arrays


@dataclass
class StoredMap:
    """What a restarted slam service gets back (all lists ordered by keyframe id / write order).

    ``events`` are the keyframe events as published; ``keyframes`` the matching front-end keyframes
    (tracked poses, features) for the SLAM to resume from; ``poses`` the latest optimised poses;
    ``last_left``/``last_right`` the newest keyframe's stereo pair (None when not stored or not of that
    keyframe); ``unreadable`` how many stored items were skipped.
    """

    calibration: Calibration | None = None
    events: list[KeyframeEvent] = field(default_factory=list)
    keyframes: list[Keyframe] = field(default_factory=list)
    loops: list[LoopEvent] = field(default_factory=list)
    poses: PosesEvent | None = None
    last_left: np.ndarray | None = None
    last_right: np.ndarray | None = None
    unreadable: int = 0

    @property
    def empty(self) -> bool:
        return not self.events


class SlamStore:
    """Writes the slam service's state as it is made; :meth:`load` reads it back (see the module docstring)."""

    def __init__(self, store: MessageStore) -> None:
        self.store = store

    @classmethod
    def open(cls, path: str | Path) -> SlamStore:
        return cls(MessageStore(path))

    def save_calibration(self, calibration: Calibration) -> None:
        self.store.put("calibration", calibration)

    def save_keyframe(self, event: KeyframeEvent, keyframe: Keyframe, left: np.ndarray | None = None,
                      right: np.ndarray | None = None) -> None:
        """Persist one keyframe: features (and its stereo pair, the newest) first, then the event."""
        if event.id != keyframe.id:
            raise ValueError(f"keyframe event {event.id} does not belong to keyframe {keyframe.id}")
        self.store.put_blob(f"features/{keyframe.id}", encode_features(keyframe))
        if left is not None and right is not None:
            self.store.put_blob("last_images", _encode_images(keyframe.id, left, right))
        self.store.put(f"keyframe/{event.id}", event)

    def save_loop(self, loop: LoopEvent) -> None:
        self.store.put(f"loop/{loop.a}/{loop.b}", loop)

    def save_poses(self, poses: PosesEvent) -> None:
        self.store.put("poses", poses)

    def load(self) -> StoredMap:
        return load_state(self.store)

    def close(self) -> None:
        self.store.close()


def _encode_images(kf_id: int, left: np.ndarray, right: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, id=np.int64(kf_id), left=np.ascontiguousarray(left, np.uint8),
             right=np.ascontiguousarray(right, np.uint8))
    return buffer.getvalue()


def _decode_images(data: bytes, kf_id: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The stored stereo pair if it is a readable pair of grey images of keyframe ``kf_id``."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            stored_id, left, right = int(archive["id"]), archive["left"], archive["right"]
    except (OSError, ValueError, KeyError, EOFError, TypeError):
        return None
    grey = all(image.dtype == np.uint8 and image.ndim == 2 for image in (left, right))
    return (left, right) if stored_id == kf_id and grey and left.shape == right.shape else None


def _keyframe(event: KeyframeEvent, arrays: dict[str, np.ndarray]) -> Keyframe:
    return Keyframe(id=event.id, frame_index=event.frame_index, timestamp=event.timestamp, pose=arrays["pose"],
                    keypoints=arrays["keypoints"], descriptors=arrays["descriptors"],
                    points_cam=arrays["points_cam"], thumbnail=arrays["thumbnail"], distance=event.distance,
                    prev_id=event.prev_id, extra={"reason": "restored"})


def load_state(store: MessageStore) -> StoredMap:
    """Read a :class:`StoredMap` from ``store``; unreadable rows are counted and skipped.

    A keyframe needs its event and its feature blob; one without the other is counted as unreadable.
    Keyframes come back sorted by id; a keyframe whose ``prev_id`` is not among the restored ones keeps it
    (the planner already knows that edge) but the SLAM treats it like any other restored keyframe.
    """
    state = StoredMap()
    events: dict[int, KeyframeEvent] = {}
    table = {"calibration": (Calibration, lambda m: setattr(state, "calibration", m)),
             "keyframe": (KeyframeEvent, lambda m: events.__setitem__(m.id, m)),
             "loop": (LoopEvent, state.loops.append),
             "poses": (PosesEvent, lambda m: setattr(state, "poses", m))}
    state.unreadable = apply_items(store.items(), table).bad
    for kf_id in sorted(events):
        blob = store.get_blob(f"features/{kf_id}")
        try:
            if blob is None:
                raise FeatureBlobError(f"keyframe {kf_id} has no feature blob")
            arrays = decode_features(blob)
        except FeatureBlobError:
            state.unreadable += 1
            continue
        state.events.append(events[kf_id])
        state.keyframes.append(_keyframe(events[kf_id], arrays))
    images = store.get_blob("last_images")
    pair = _decode_images(images, state.events[-1].id) if images is not None and state.events else None
    if pair is not None:
        state.last_left, state.last_right = pair
    return state


def optimised_events(state: StoredMap) -> list[KeyframeEvent]:
    """The keyframe events with their pose replaced by the latest optimised one (what a receiver should hold)."""
    poses = dict(zip(state.poses.ids, state.poses.poses)) if state.poses else {}
    out = []
    for event in state.events:
        pose = poses.get(event.id)
        out.append(event if pose is None else KeyframeEvent(
            event.id, event.frame_index, event.timestamp, list(pose), event.prev_id, event.prev_frame_index,
            event.distance, event.sequence))
    return out

