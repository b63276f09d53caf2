"""Two vehicles, one fleet map, one planner on it: a plan between keyframes of two different vehicles.

Real processes on a real router: a SLAM in ``mopp/car1`` and one in ``mopp/car2``, each fed by its own replay
of the KITTI 06 mini clip (skipped when ../shared is absent), car1 frames 0-34 and car2 frames 14-50, so they
share 20 frames of street and car2 drives 16 frames further; the fleet service and an unmodified planner in
``mopp/fleet``. The fleet must find the shared street (place descriptors, verification by the owner's SLAM),
merge the two maps, and the planner must plan from car1's first keyframe to car2's last one, a street only car2
drove. The router is one here; the meshed routers are the mesh test's (docs/fleet.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from mopp.testing import Stack
from shared.keyframe_id import label_of, labeled_id
from shared.keys import KeySpace
from tests.conftest import require_shared

pytestmark = [pytest.mark.integration]

FLEET, CAR1, CAR2 = KeySpace("mopp/fleet"), KeySpace("mopp/car1"), KeySpace("mopp/car2")
FRAMES = {"mopp/car1": (0, 35), "mopp/car2": (14, 51)}


def start_replay(root, endpoint: str, keys: KeySpace) -> subprocess.Popen:
    start, end = FRAMES[keys.namespace]
    return subprocess.Popen([sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", "06",
                             "--start", str(start), "--end", str(end), "--namespace", keys.namespace, "--no-progress",
                             "--no-verify", "--wait-for", "slam", "--connect", endpoint],
                            env=dict(os.environ, MOPP_ZENOH_CONNECT=endpoint), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def merged_graph(fleet: Stack, timeout: float = 60.0) -> dict:
    """The planner's map once it holds both vehicles' keyframes in one fragment and the replays are done."""
    deadline = time.monotonic() + timeout
    summary: dict = {}
    while time.monotonic() < deadline:
        replies = [r for r in fleet.get(FLEET.fleet_summary, timeout=3.0) if r.ok]
        summary = replies[0].json() if replies else {}
        vehicles = summary.get("vehicles", {})
        fragments = {v["fragment"] for v in vehicles.values()}
        graph = fleet.graph() or {"nodes": []}
        labels = {label_of(n["id"]) for n in graph["nodes"]}
        if len(vehicles) == 2 and len(fragments) == 1 and labels == {"a", "b"}:
            return graph
        time.sleep(0.5)
    raise AssertionError(f"no merged map after {timeout} s: {summary}\n{fleet.logs()}")


def test_a_plan_between_two_vehicles_keyframes_on_the_merged_map(endpoint, tmp_path):
    root = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    fleet = Stack(["router", "planner", "fleet"], endpoint, tmp_path / "fleet", keys=FLEET,
                  extra_args={"router": ["--namespace", "mopp/fleet,mopp/car1,mopp/car2"]})
    cars = [Stack(["slam"], endpoint, tmp_path / keys.namespace.replace("/", "-"), keys=keys) for keys in (CAR1, CAR2)]
    replays: list[subprocess.Popen] = []
    fleet.start(timeout=120)
    try:
        for car in cars:
            car.start(timeout=120)
        replays = [start_replay(root, endpoint, keys) for keys in (CAR1, CAR2)]
        for replay in replays:
            output, _ = replay.communicate(timeout=120)
            assert replay.returncode == 0, output
        graph = merged_graph(fleet)
        ids = sorted(n["id"] for n in graph["nodes"])
        car1 = [i for i in ids if label_of(i) == "a"]
        car2 = [i for i in ids if label_of(i) == "b"]
        assert car1[0] == labeled_id("a", 0) and len(car2) >= 2
        cross = [e for e in graph["edges"] if label_of(e["a"]) != label_of(e["b"])]
        assert cross, "the merged map has no edge between the two vehicles' keyframes"
        reply = fleet.plan({"start": car1[0], "goal": car2[-1]})
        assert reply["paths"], reply
        nodes = reply["paths"][0]["nodes"]
        assert nodes[0] == car1[0] and nodes[-1] == car2[-1] and {label_of(n) for n in nodes} == {"a", "b"}
        stats = fleet.stats("fleet")["counters"]
        assert stats.get("inter_loops_accepted", 0) >= 3 and not stats.get("relative_poses_refused"), stats
    finally:
        for replay in replays:
            if replay.poll() is None:
                replay.kill()
        for car in cars:
            car.stop()
        fleet.stop()
