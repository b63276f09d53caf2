"""Two stacks, two namespaces, one router: each stack gets only its own frames, keyframes, edges and plans.

Real processes: one router (declaring itself in both namespaces), and for each of ``car1`` and ``car2`` a
planner, a detector and a SLAM started by the product's Supervisor with ``--namespace``, and a real replay
of the KITTI 06 mini clip (skipped when ../shared is absent). The two replays run at the same time and
differ in length (car2 stops at frame 40), so a key shared by the two stacks would show in the other's
frames, keyframes or map.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time

import pytest

from mopp.testing import Stack
from shared.keys import KeySpace
from shared.messages import KeyframeEvent, decode
from tests.conftest import require_shared

pytestmark = [pytest.mark.integration, pytest.mark.slow]

CAR1, CAR2 = KeySpace("car1"), KeySpace("car2")
ENDS = {CAR1.namespace: 51, CAR2.namespace: 40}  # frame after the last one each replay sends


def start_replay(root, endpoint: str, keys: KeySpace) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", "06",
                             "--end", str(ENDS[keys.namespace]), "--namespace", keys.namespace, "--no-progress",
                             "--connect", endpoint], env=dict(os.environ, MOPP_ZENOH_CONNECT=endpoint),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stats(stack: Stack, service: str) -> dict:
    replies = [r for r in stack.get(stack.keys.stats(service), timeout=3.0) if r.ok]
    return replies[0].json() if replies else {}


def finished_map(stack: Stack, timeout: float = 240.0) -> dict:
    """The planner's graph once this stack's SLAM finished and every odometry edge has its counts."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        slam = stats(stack, "slam").get("counters", {})
        graph = stack.get(stack.keys.graph)[0].json()
        odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
        if slam.get("sequences_finished") and odometry and all(e["counts_known"] for e in odometry):
            time.sleep(1.0)
            return stack.get(stack.keys.graph)[0].json()
        time.sleep(0.5)
    raise AssertionError(f"{stack.keys.namespace}: map incomplete after {timeout} s\n{stack.logs()}")


def test_two_namespaces_share_one_router_without_colliding(endpoint, tmp_path):
    root = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    car1 = Stack(["router", "planner", "detector", "slam"], endpoint, tmp_path / "car1", keys=CAR1,
                 extra_args={"router": ["--namespace", "car1,car2"]})
    car2 = Stack(["planner", "detector", "slam"], endpoint, tmp_path / "car2", keys=CAR2)
    keyframes: dict[str, list[KeyframeEvent]] = {CAR1.namespace: [], CAR2.namespace: []}
    replays: list[subprocess.Popen] = []

    async def replay_both(bus) -> None:
        inboxes = {keys.namespace: bus.subscribe(keys.slam_keyframe) for keys in (CAR1, CAR2)}

        async def collect(namespace: str) -> None:
            async for sample in inboxes[namespace]:
                keyframes[namespace].append(decode(KeyframeEvent, sample.payload))

        collectors = [asyncio.ensure_future(collect(n)) for n in inboxes]
        await asyncio.sleep(0.5)  # the subscriptions reach the router before the first keyframe
        replays.extend(start_replay(root, endpoint, keys) for keys in (CAR1, CAR2))
        while any(r.poll() is None for r in replays):
            await asyncio.sleep(0.5)
        await asyncio.sleep(2.0)  # the final optimisations' last messages
        for task in collectors:
            task.cancel()

    car1.start(timeout=180)
    try:
        car2.start(timeout=180)
        try:
            # the one router declares itself in both namespaces (each stack catches up when it returns)
            alive = car1.call(lambda bus: bus.alive_keys("*/alive/*", 1.0))
            assert {CAR1.alive("router"), CAR2.alive("router"), CAR2.alive("slam")} <= set(alive), alive
            assert not [k for k in alive if k.startswith("mopp/")], alive  # nothing in the default namespace
            car1.call(lambda bus: asyncio.wait_for(replay_both(bus), 400))
            for replay in replays:
                output, _ = replay.communicate(timeout=30)
                assert replay.returncode == 0, output
            for stack in (car1, car2):
                ns, end = stack.keys.namespace, ENDS[stack.keys.namespace]
                seen = stats(stack, "slam")["frames_seen"]
                assert set(seen) == {"06"} and max(b for _, b in seen["06"]) == end - 1, (ns, seen)
                detector = stats(stack, "detector")["frames_seen"]
                assert max(b for _, b in detector["06"]) == end - 1, (ns, detector)
                graph = finished_map(stack)
                own = {k.id: k.frame_index for k in keyframes[ns]}
                assert own and max(own.values()) < end, (ns, own)
                assert sorted(n["id"] for n in graph["nodes"]) == sorted(own) == list(range(len(own))), ns
            # car1 drove 11 frames further than car2: the maps differ, neither holds the other's keyframes
            assert max(k.frame_index for k in keyframes["car1"]) >= ENDS["car2"]
        finally:
            car2.stop()
    finally:
        car1.stop()
    for replay in replays:
        if replay.poll() is None:
            replay.kill()
