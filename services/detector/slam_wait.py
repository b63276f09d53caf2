"""Before the detector closes its books on an end of sequence: wait until SLAM has tracked the last frames.

An edge is closed by SLAM's keyframe at its end. The last keyframe of a drive (often at its last frame) comes
when SLAM has tracked that frame; a detector that keeps up with the camera handles the end before that, feeds
its open frames through, and then took the keyframe for a late one whose frames had gone to a later edge:
the drive's last edge was published as all frames skipped, and the tracks still in view were put on the edge
before (seen in the fault test once the replay stopped making the detector lag: bench/results/
faults-camera-rate-2026-12-22.md). So the end waits, bounded, until SLAM's own record (``frames_seen`` in its
``mopp/stats/slam``) reaches the end's last frame, or SLAM has gone quiet on this sequence (idle inbox, no new
frame for ``quiet_s``: it dropped the last ones), or SLAM does not answer (not running: nothing will come).
"""

from __future__ import annotations

import asyncio
import time

from shared.bus import Bus
from shared.keys import KeySpace

SLAM_WAIT_S = 60.0  # the longest an end waits for SLAM (a stuck SLAM must not hold the detector's books)
QUIET_S = 1.0  # SLAM's record unchanged and its inbox empty this long: it has nothing more of this sequence


def last_frame_seen(body: object, sequence: str) -> int:
    """The highest frame of ``sequence`` in a stats reply's ``frames_seen`` runs (-1: none, or not that shape).

    >>> last_frame_seen({"frames_seen": {"00": [[0, 9], [12, 30]]}}, "00"), last_frame_seen({}, "00")
    (30, -1)
    """
    runs = body.get("frames_seen", {}) if isinstance(body, dict) else {}
    runs = runs.get(sequence, []) if isinstance(runs, dict) else []
    ends = [run[-1] for run in runs if isinstance(run, list) and run and isinstance(run[-1], int)]
    return max(ends, default=-1)


async def slam_stats(bus: Bus, keys: KeySpace) -> dict | None:
    """SLAM's stats reply as a dict, or None when no SLAM answers."""
    for reply in await bus.get(keys.stats("slam"), timeout=2.0):
        if reply.ok:
            try:
                body = reply.json()
            except ValueError:
                continue
            if isinstance(body, dict):
                return body
    return None


async def wait_for_slam(bus: Bus, keys: KeySpace, sequence: str, last_index: int, *, timeout_s: float = SLAM_WAIT_S,
                        quiet_s: float = QUIET_S, poll_s: float = 0.1) -> str:
    """Wait until SLAM has tracked ``last_index`` of ``sequence`` (see the module docstring); returns why it
    stopped: ``"tracked"``, ``"quiet"``, ``"silent"`` (no SLAM) or ``"timeout"``."""
    deadline = time.monotonic() + timeout_s
    seen, changed = -2, time.monotonic()
    while time.monotonic() < deadline:
        body = await slam_stats(bus, keys)
        if body is None:
            return "silent"
        now_seen = last_frame_seen(body, sequence)
        if now_seen >= last_index:
            await asyncio.sleep(poll_s)  # its keyframe went out before it recorded the frame: let it arrive
            return "tracked"
        if now_seen != seen:
            seen, changed = now_seen, time.monotonic()
        queued = body.get("queued", {})
        idle = not any(isinstance(n, int) and n > 0 for n in (queued.values() if isinstance(queued, dict) else ()))
        if idle and time.monotonic() - changed >= quiet_s:
            return "quiet"
        await asyncio.sleep(poll_s)
    return "timeout"
