"""Helpers of the replay around the camera-source protocol (shared/camera_source.py, ``publish_recorded``): the
up-front image check, and ``--max-queued``, the pacing that waits for slow consumers.

A camera does not wait: when SLAM or the detector falls behind, their drop-oldest inboxes drop frames, and what
they drop depends on how busy the machine is. That is right for a camera and wrong for a test or a benchmark,
whose result must not depend on the load: with ``--max-queued N`` the replay holds each frame back while a
consumer of ``--wait-for`` reports N or more frames waiting in its frame inbox (``queued`` in its
``mopp/stats/<service>``), so on a loaded machine the replay slows down instead of the consumers dropping
frames. A consumer that does not answer (killed, restarting) is not waited for, and one that stays full longer
than the patience is given up on with one warning, so the pacing never stalls a replay for good.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence

from shared.bus import Bus
from shared.camera_source import CameraSource
from shared.keys import KeySpace
from shared.log import fields
from shared.progress import progress_bar

POLL_S = 0.02  # between two looks at a full consumer's inbox
PATIENCE_S = 120.0  # the longest one frame is held back for one consumer (a stuck one is then not waited for)


def verify_images(seq: CameraSource, progress: bool = True) -> None:
    """Decode every image once so that a corrupt file stops the replay before it starts."""
    for i in progress_bar(range(len(seq)), desc="checking images", unit="pair", enabled=progress, leave=False):
        seq.read(i)


def queued_frames(body: object, key: str) -> int:
    """Frames waiting in the inbox of ``key`` according to one stats reply (0 when it says nothing usable).

    >>> queued_frames({"queued": {"mopp/camera/stereo": 7}}, "mopp/camera/stereo")
    7
    >>> queued_frames({"queued": {}}, "mopp/camera/stereo"), queued_frames(["not", "a", "dict"], "k")
    (0, 0)
    """
    queued = body.get("queued") if isinstance(body, dict) else None
    value = queued.get(key, 0) if isinstance(queued, dict) else 0
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


class ConsumerPacer:
    """``await pacer()`` before each frame: returns once no consumer has ``limit`` or more frames queued, with
    the seconds it waited (see the module docstring)."""

    def __init__(self, bus: Bus, keys: KeySpace, consumers: Sequence[str], limit: int, log, stats,
                 patience_s: float = PATIENCE_S) -> None:
        self.bus, self.keys, self.consumers, self.limit = bus, keys, list(consumers), limit
        self.log, self.stats, self.patience_s = log, stats, patience_s
        self.given_up: set[str] = set()

    async def queued(self, name: str) -> int:
        """Frames waiting in ``name``'s frame inbox now (0: it did not answer within a second)."""
        for reply in await self.bus.get(self.keys.stats(name), timeout=1.0):
            if reply.ok:
                try:
                    return queued_frames(reply.json(), self.keys.camera_stereo)
                except ValueError:  # not JSON: a stats reply of another shape says nothing about the queue
                    continue
        return 0

    async def __call__(self) -> float:
        held_since = None  # when a full inbox was first seen for this frame
        for name in self.consumers:
            if name in self.given_up:
                continue
            while await self.queued(name) >= self.limit:
                now = time.monotonic()
                held_since = now if held_since is None else held_since
                if now - held_since > self.patience_s:
                    self.given_up.add(name)
                    self.log.warning("a consumer stays behind; the replay no longer waits for it",
                                     extra=fields(service=name, waited_s=round(self.patience_s)))
                    break
                await asyncio.sleep(POLL_S)
        if held_since is None:
            return 0.0
        self.stats.count("frames_held_back")
        return time.monotonic() - held_since
