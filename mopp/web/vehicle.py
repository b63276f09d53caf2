"""Where the vehicle is now and what its camera sees, for the web page: a pose and a small JPEG thumbnail.

Both come from subscriptions that do almost nothing per message, so the page never slows the stack: the
camera inbox holds one frame (Zenoh keeps delivering; older frames are dropped, shared/bus.py) and only
its raw bytes are kept. Decoding, downscaling and JPEG encoding happen when a page asks for the picture,
at most once per :data:`THUMBNAIL_INTERVAL_S` however many pages ask, and never for a frame already
encoded. With no page open nothing is encoded at all.

Under the compose access rules the ``viewer`` user may not subscribe to the camera or to SLAM (the
router drops the declarations silently): the thumbnail then stays absent (the page says so) and the pose
falls back to the map's most recent keyframe, which the page polls anyway.

>>> pose_json([1, 0, 0, 2.0, 0, 1, 0, -1.5, 0, 0, 1, 7.0], keyframe=4, timestamp=0.4, source="live")
{'position': [2.0, -1.5, 7.0], 'forward': [0.0, 1.0], 'keyframe': 4, 'timestamp': 0.4, 'source': 'live'}
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Sequence

from shared.bus import Bus, Inbox
from shared.keys import KeySpace
from shared.messages import KeyframeEvent, MessageError, StereoFrame, decode

log = logging.getLogger("mopp.web")
THUMBNAIL_WIDTH = 320  # pixels: enough to recognise a street, ~10-20 kB of JPEG
THUMBNAIL_QUALITY = 70
THUMBNAIL_INTERVAL_S = 0.5  # at most two encodes a second, for all pages together


def pose_json(pose: Sequence[float], *, keyframe: int | None, timestamp: float | None, source: str) -> dict:
    """A camera pose (3x4 row-major, camera to map) as the page draws it: position, and the ground-plane
    direction ``(x, z)`` of the optical axis (unit length; ``[0, 0]`` when the camera looks straight down)."""
    forward_x, forward_z = float(pose[2]), float(pose[10])
    norm = math.hypot(forward_x, forward_z)
    forward = [round(forward_x / norm, 4), round(forward_z / norm, 4)] if norm > 1e-9 else [0.0, 0.0]
    return {"position": [round(float(pose[i]), 3) for i in (3, 7, 11)], "forward": forward,
            "keyframe": keyframe, "timestamp": timestamp, "source": source}


def latest_map_pose(graph: dict | None) -> dict | None:
    """The pose of the map's most recent keyframe (by timestamp), or None for a map without poses."""
    nodes = [n for n in (graph or {}).get("nodes", []) if isinstance(n, dict) and len(n.get("pose") or []) == 12]
    if not nodes:
        return None
    last = max(nodes, key=lambda n: (n.get("timestamp") or 0.0, n.get("id") or 0))
    return pose_json(last["pose"], keyframe=last.get("id"), timestamp=last.get("timestamp"), source="map")


def encode_thumbnail(frame: StereoFrame, width: int = THUMBNAIL_WIDTH, quality: int = THUMBNAIL_QUALITY) -> bytes:
    """The left image, downscaled to ``width`` pixels (never up), as JPEG bytes."""
    import cv2  # here: ``mopp web --help`` stays fast
    import numpy as np

    image = np.frombuffer(frame.left, dtype=np.uint8).reshape(frame.height, frame.width)
    if frame.width > width:
        image = cv2.resize(image, (width, max(1, round(frame.height * width / frame.width))),
                           interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return jpeg.tobytes()


class LiveVehicle:
    """The latest camera frame (raw, undecoded) and keyframe from the bus; the thumbnail made on demand."""

    def __init__(self, bus: Bus, keyspace: KeySpace | None = None, interval_s: float = THUMBNAIL_INTERVAL_S) -> None:
        self.bus = bus
        self.keys = keyspace or KeySpace()
        self.interval_s = interval_s
        self.frame_payload: bytes | None = None
        self.frames_seen = 0
        self.keyframe: KeyframeEvent | None = None
        self.jpeg: bytes | None = None
        self.jpeg_frame: int | None = None  # frames_seen when self.jpeg was made
        self.jpeg_index: int | None = None  # the camera's frame index of self.jpeg
        self.encoded_at = -math.inf
        self.counters = {"camera_frames": 0, "thumbnails_encoded": 0, "bad_camera_frames": 0, "bad_keyframes": 0}
        self.on_pose: list = []  # called with the pose dict of each new keyframe (the page's push)

    def camera(self) -> dict:
        """What the page needs to know about the picture: whether there is one and which frame is newest."""
        return {"frames": self.frames_seen, "index": self.jpeg_index}

    def pose(self, graph: dict | None) -> dict | None:
        """The live keyframe's pose when SLAM's keyframes reach this process, else the map's latest."""
        if self.keyframe is not None:
            k = self.keyframe
            return pose_json(k.pose, keyframe=k.id, timestamp=k.timestamp, source="live")
        return latest_map_pose(graph)

    def thumbnail(self) -> bytes | None:
        """The newest frame as a small JPEG: re-encoded only for a newer frame and at most once per interval."""
        fresh = self.frame_payload is not None and self.jpeg_frame != self.frames_seen
        if fresh and time.monotonic() - self.encoded_at >= self.interval_s:
            payload, seen = self.frame_payload, self.frames_seen
            self.encoded_at = time.monotonic()
            try:
                frame = decode(StereoFrame, payload)
                self.jpeg, self.jpeg_index = encode_thumbnail(frame), frame.index
                self.counters["thumbnails_encoded"] += 1
            except (MessageError, ValueError) as exc:
                self.counters["bad_camera_frames"] += 1
                log.warning("camera frame not shown: %s", exc)
            self.jpeg_frame = seen
        return self.jpeg

    async def _frames(self, inbox: Inbox) -> None:
        async for sample in inbox:
            self.frame_payload = sample.payload
            self.frames_seen += 1
            self.counters["camera_frames"] += 1

    async def _keyframes(self, inbox: Inbox) -> None:
        async for sample in inbox:
            try:
                self.keyframe = decode(KeyframeEvent, sample.payload)
            except MessageError as exc:
                self.counters["bad_keyframes"] += 1
                log.warning("keyframe not shown: %s", exc)
                continue
            pose = self.pose(None)
            for hook in self.on_pose:
                await hook(pose)

    async def run(self, stop: asyncio.Event) -> None:
        tasks = [asyncio.ensure_future(self._frames(self.bus.subscribe(self.keys.camera_stereo, maxsize=1))),
                 asyncio.ensure_future(self._keyframes(self.bus.subscribe(self.keys.slam_keyframe, maxsize=4)))]
        try:
            await stop.wait()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
