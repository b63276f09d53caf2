"""End to end: real router, SLAM, detector and planner processes; a real replay over the bus.

Checks what a user relies on: keyframes arrived, every odometry edge got its vehicle counts,
and the planner's answer over Zenoh equals an offline Pareto computation on the graph it serves.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from services.planner.map.graph import cost_graph_from_json
from services.planner.search.pareto import pareto_paths
from shared import keys
from shared.plan import plan_selector
from tests.conftest import require_shared

pytestmark = pytest.mark.integration

SERVICES = ["router", "planner", "detector", "slam"]


def replay(stack, root, sequence: str, *extra: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, MOPP_ZENOH_CONNECT=stack.endpoint)
    return subprocess.run([sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", sequence,
                           "--no-progress", *extra], env=env, capture_output=True, text=True, timeout=timeout)


def wait_for_map(stack, timeout: float = 90.0) -> dict:
    """The planner's graph once SLAM finished the sequence and every odometry edge has counts."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        slam = stack.get(keys.stats("slam"))[0].json()["counters"]
        graph = stack.get(keys.GRAPH)[0].json()
        odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
        if slam.get("sequences_finished") and odometry and all(e["counts_known"] for e in odometry):
            time.sleep(1.0)
            return stack.get(keys.GRAPH)[0].json()
        time.sleep(0.5)
    raise AssertionError(f"map incomplete after {timeout} s\n{stack.logs()}")


def assert_plan_matches_offline(stack, graph: dict, start: int, goal: int) -> dict:
    (reply,) = stack.get(plan_selector(keys.PLAN, {"start": start, "goal": goal, "layer": "keyframes"}), timeout=30)
    assert reply.ok, reply.text()
    plan = reply.json()
    offline = pareto_paths(cost_graph_from_json(graph, plan["objectives"]), start, goal)
    assert plan["complete"] and offline.complete
    assert [tuple(p["cost"]) for p in plan["paths"]] == [p.cost for p in offline.paths]
    return plan


@pytest.mark.slow  # over 10 s on the shared 2-core machine: out of the fast loop
def test_kitti_mini_replay_builds_a_plannable_map(make_stack):
    root = require_shared("data", "kitti-mini")
    stack = make_stack(SERVICES)
    # As fast as the consumers take the frames (--max-queued): none is dropped, however loaded the machine.
    result = replay(stack, root, "06", "--rate", "0", "--max-queued", "2")
    assert result.returncode == 0, result.stderr
    graph = wait_for_map(stack)
    for service in ("slam", "detector"):
        counters = stack.get(keys.stats(service))[0].json()["counters"]
        assert counters.get("frames_dropped_by_queue", 0) == 0, (service, counters)
    assert stack.get(keys.stats("slam"))[0].json()["counters"]["frames_tracked"] == 51
    ids = [n["id"] for n in graph["nodes"]]
    assert len(ids) >= 5, "a 55 m drive must give several keyframes"
    assert ids == list(range(len(ids)))
    odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
    assert len(odometry) == len(ids) - 1
    driven = sum(e["costs"]["distance"] for e in odometry)
    assert 35.0 < driven < 65.0, driven  # ground truth: ~55 m over the 51 frames
    # KITTI 06 starts among parked cars: the detector must have counted some
    assert sum(e["costs"]["car"] for e in odometry) >= 1
    counts = stack.get(keys.DETECTOR_COUNTS)
    assert counts and counts[0].ok
    plan = assert_plan_matches_offline(stack, graph, ids[0], ids[-1])
    assert len(plan["paths"]) == 1  # a drive without a revisit has one path
    assert plan["paths"][0]["nodes"] == ids


def test_replay_rejects_a_broken_dataset_before_publishing(make_stack, tmp_path):
    stack = make_stack(["router"])
    (tmp_path / "sequences" / "03" / "image_0").mkdir(parents=True)
    result = replay(stack, tmp_path, "03")
    assert result.returncode == 2
    assert "invalid dataset" in result.stderr and "image_1" in result.stderr
