"""SLAM down when the sequence ends: restarted, it still runs its final optimisation.

Real router and SLAM processes with a state directory, a real replay of the KITTI 06 mini clip (51 frames;
skipped when ../shared is absent). SLAM is killed with -9 the moment the last frame is on the bus, i.e.
before the end message can be handled (SLAM waits 0.5 s for stragglers before it optimises), then started
again. The replay keeps answering ``mopp/camera/end`` until SLAM reports the sequence finished.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import pytest

from shared import keys
from shared.messages import StereoFrame, decode
from tests.conftest import require_shared

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_slam_killed_at_the_end_of_the_sequence_finishes_it_after_its_restart(make_stack, endpoint, tmp_path):
    root = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    last = len(list((root / "sequences" / "06" / "image_0").glob("*.png"))) - 1
    stack = make_stack(["router", "slam"], env={"MOPP_STATE_DIR": str(tmp_path / "state")})
    slam = stack.child("slam")

    async def watch(bus) -> None:
        frames = bus.subscribe(keys.CAMERA_STEREO)
        await asyncio.sleep(0.5)  # the subscription reaches the router before the first frame
        replays.append(subprocess.Popen(
            [sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", "06", "--rate", "2",
             "--wait-for", "slam", "--no-progress", "--connect", endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        async for sample in frames:
            if decode(StereoFrame, sample.payload).index == last:
                os.kill(slam.process.pid, signal.SIGKILL)
                return

    replays: list[subprocess.Popen] = []
    try:
        stack.call(lambda bus: asyncio.wait_for(watch(bus), 120))
        slam.process.wait(10)
        stack.supervisor.start_child(slam)
        counters: dict = {}
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not counters.get("sequences_finished"):
            replies = [r for r in stack.get(keys.stats("slam"), timeout=2.0) if r.ok]
            counters = replies[0].json()["counters"] if replies else {}
            time.sleep(0.5)
        assert counters.get("missed_ends_finished") == 1, stack.logs("slam")
        assert counters.get("sequences_finished") == 1
        assert counters.get("recovered_items", 0) > 0  # the restarted SLAM continued the stored map
        output, _ = replays[0].communicate(timeout=30)  # it stops answering the end once SLAM has finished
        assert replays[0].returncode == 0, output
    finally:
        for replay in replays:
            replay.kill()


KILL_BEFORE_END = 15  # frames before the last one: SLAM still makes keyframes the detector never sees


def test_detector_killed_near_the_end_closes_its_last_edges_after_its_restart(make_stack, endpoint, tmp_path):
    """The detector closes its last edge on the end message; down when it went out, it asks for it again.

    The detector is killed with -9 ``KILL_BEFORE_END`` frames before the end and started again only after
    the end message is on the bus: every edge after its kill can only be closed by the asked-for end.
    """
    root = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    last = len(list((root / "sequences" / "06" / "image_0").glob("*.png"))) - 1
    stack = make_stack(["router", "slam", "detector", "planner"], env={"MOPP_STATE_DIR": str(tmp_path / "state")})
    detector = stack.child("detector")
    replays: list[subprocess.Popen] = []

    async def kill_near_the_end_and_wait_for_it(bus) -> None:
        frames, ends = bus.subscribe(keys.CAMERA_STEREO), bus.subscribe(keys.CAMERA_END)
        await asyncio.sleep(0.5)  # the subscriptions reach the router before the first frame
        replays.append(subprocess.Popen(
            [sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", "06", "--rate", "1",
             "--no-progress", "--connect", endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        async for sample in frames:
            if decode(StereoFrame, sample.payload).index == last - KILL_BEFORE_END:
                os.kill(detector.process.pid, signal.SIGKILL)
                break
        await ends.get()  # the end went out while the detector was down

    try:
        stack.call(lambda bus: asyncio.wait_for(kill_near_the_end_and_wait_for_it(bus), 120))
        detector.process.wait(10)
        stack.supervisor.start_child(detector)
        graph = wait_for_counted_map(stack, timeout=120)
        frame_of = {n["id"]: n["frame_index"] for n in graph["nodes"]}
        odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
        unseen_edges = [e for e in odometry if frame_of[e["b"]] > last - KILL_BEFORE_END + 2]
        assert unseen_edges, f"no keyframe after the kill: the test proves nothing\n{graph['nodes']}"
        assert all(e["counts_known"] for e in odometry), [e for e in odometry if not e["counts_known"]]
        counters = [r for r in stack.get(keys.stats("detector"), timeout=5.0) if r.ok][0].json()["counters"]
        assert counters.get("missed_ends_finished") == 1, stack.logs("detector")
        assert counters.get("sequences_finished") == 1
        assert counters.get("recovered_items", 0) > 0  # it resumed after the edges it had counted
        output, _ = replays[0].communicate(timeout=30)  # it stops answering the end once both have finished
        assert replays[0].returncode == 0, output
    finally:
        for replay in replays:
            replay.kill()


def wait_for_counted_map(stack, timeout: float) -> dict:
    """The planner's graph once it has odometry edges and all of them have counts (or, at ``timeout``, as is)."""
    deadline = time.monotonic() + timeout
    graph: dict = {"nodes": [], "edges": []}
    while time.monotonic() < deadline:
        replies = [r for r in stack.get(keys.GRAPH, timeout=5.0) if r.ok]
        graph = replies[0].json() if replies else graph
        odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
        if odometry and all(e["counts_known"] for e in odometry):
            return graph
        time.sleep(0.5)
    return graph
