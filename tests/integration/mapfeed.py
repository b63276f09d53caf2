"""A small map for interface tests, published on the real bus to the real planner.

Keyframes every ``spacing`` metres along the short synthetic route's true poses (once round a block and
on past the start: the planner's proximity edges close the ring, so two places have routes either way
round), one SLAM loop at the revisit, and fixed per-edge vehicle counts. These are the very messages
SLAM and the detector send (shared/messages.py), so the planner builds its map exactly as in a run; only
the SLAM and detector processes are left out, which keeps a browser test at seconds instead of minutes.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from mopp.synth.route import named_route
from shared import keys
from shared.bus import Bus
from shared.messages import EdgeCounts, KeyframeEvent, LoopEvent


def keyframes_along_route(spacing: float = 3.0) -> list[KeyframeEvent]:
    poses = named_route("short").poses
    steps = np.r_[0.0, np.linalg.norm(np.diff(poses[:, [0, 2], 3], axis=0), axis=1)]
    travelled = np.cumsum(steps)
    events: list[KeyframeEvent] = []
    last_frame, last_at = None, 0.0
    for frame, at in enumerate(travelled):
        if last_frame is not None and at - last_at < spacing and frame != len(poses) - 1:
            continue
        prev = events[-1] if events else None
        events.append(KeyframeEvent(id=len(events), frame_index=frame, timestamp=0.1 * frame,
                                    pose=[float(v) for v in poses[frame][:3, :4].reshape(-1)],
                                    prev_id=prev.id if prev else None,
                                    prev_frame_index=prev.frame_index if prev else None,
                                    distance=float(at - last_at) if prev else 0.0, sequence="00"))
        last_frame, last_at = frame, at
    return events


def edge_counts_for(events: list[KeyframeEvent]) -> list[EdgeCounts]:
    """Fixed, uneven counts so that the Pareto set holds several routes."""
    return [EdgeCounts(a=e.prev_id, b=e.id, counts={"car": (3 * e.id) % 4, "truck": int(e.id % 6 == 0)},
                       rule="test-map", frames_processed=e.frame_index - e.prev_frame_index, frames_skipped=0,
                       first_frame=e.prev_frame_index, last_frame=e.frame_index)
            for e in events if e.prev_id is not None]


def revisit_loop(events: list[KeyframeEvent], radius: float = 3.0) -> LoopEvent | None:
    """A loop between the last keyframe and the first-pass keyframe it stands beside."""
    last = events[-1]
    here = np.array(last.pose)[[3, 11]]
    for e in events[: len(events) // 2]:
        if np.linalg.norm(np.array(e.pose)[[3, 11]] - here) < radius:
            return LoopEvent(a=e.id, b=last.id, relative_pose=[1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0],
                             inliers=100, distance=float(np.linalg.norm(np.array(e.pose)[[3, 11]] - here)))
    return None


async def publish_map(bus: Bus, spacing: float = 3.0, pause_s: float = 0.0) -> list[KeyframeEvent]:
    """Send the map (keyframes, counts, loop) and wait until the planner's graph holds all of it."""
    events = keyframes_along_route(spacing)
    counts = {c.b: c for c in edge_counts_for(events)}
    for event in events:
        bus.put(keys.SLAM_KEYFRAME, event.encode())
        if event.id in counts:
            bus.put(keys.detector_edge(event.prev_id, event.id), counts[event.id].encode())
        if pause_s:
            await asyncio.sleep(pause_s)
    loop = revisit_loop(events)
    if loop is not None:
        bus.put(keys.SLAM_LOOP, loop.encode())
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        replies = await bus.get(keys.GRAPH, timeout=5.0)
        graph = replies[0].json() if replies and replies[0].ok else {}
        odometry = [e for e in graph.get("edges", []) if e["kind"] == "odometry"]
        if len(graph.get("nodes", [])) == len(events) and odometry and all(e["counts_known"] for e in odometry):
            return events
        await asyncio.sleep(0.2)
    raise RuntimeError("the planner did not take the whole test map within 20 s")
