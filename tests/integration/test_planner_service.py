"""The planner service over a real router: a map fed by bus messages, plans for mopp plan and z_get."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys

import pytest
import zenoh

from shared import keys
from shared.messages import EdgeCounts, KeyframeEvent

pytestmark = pytest.mark.integration

VOLATILE = ("elapsed_ms", "search_ms")


def square_drive(side: int = 10, step: float = 2.0) -> list[KeyframeEvent]:
    """Around a square block back to the start: 4*side keyframes plus the revisit."""
    events, length = [], side * step
    for k in range(4 * side + 1):
        leg, off = divmod(k * step, length)
        x, z = [(off, 0.0), (length, off), (length - off, length), (0.0, length - off)][int(leg) % 4]
        pose = [1.0, 0, 0, x, 0, 1.0, 0, 0, 0, 0, 1.0, z]
        prev = k - 1 if k else None
        events.append(KeyframeEvent(k, 5 * k, 0.5 * k, pose, prev, 5 * prev if k else None, step if k else 0.0))
    return events


def feed_map(stack) -> None:
    async def feed(bus):
        for event in square_drive():
            bus.put(keys.SLAM_KEYFRAME, event.encode())
        for a in range(40):
            counts = {"car": 3 if a < 20 else 0, "truck": 1 if a % 7 == 0 else 0}
            bus.put(keys.detector_edge(a, a + 1), EdgeCounts(a, a + 1, counts, "tracked", 5, 0).encode())
        for _ in range(100):
            graph = (await bus.get(keys.GRAPH))[0].json()
            if len(graph["nodes"]) == 41 and all(e["counts_known"] for e in graph["edges"]):
                return
            await asyncio.sleep(0.1)
        raise AssertionError("the planner did not take the map")

    stack.call(feed)


def raw_get(endpoint: str, selector: str) -> list:
    """A plain Zenoh client, as z_get would do it: no MOPP code involved."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        out = []
        for reply in session.get(selector, timeout=10.0):
            if reply.ok is not None:
                out.append(("ok", reply.ok.payload.to_string()))
            else:
                out.append(("err", reply.err.payload.to_string()))
        return out


def mopp(endpoint: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    return subprocess.run([sys.executable, "-m", "mopp.cli", *args], env=env, capture_output=True, text=True,
                          timeout=60)


def stable(plan: dict) -> dict:
    return {k: v for k, v in plan.items() if k not in VOLATILE}


def test_mopp_plan_and_raw_zenoh_get_answer_identically(make_stack, endpoint):
    # a small proximity radius links only the exact revisit of the start (no corner shortcuts)
    stack = make_stack(["router", "planner"], extra_args={"planner": ["--proximity-radius", "1.0"]})
    feed_map(stack)
    # the keyframe layer (the reference method), whose costs this map fixes exactly
    result = mopp(endpoint, "plan", "--start", "0", "--goal", "15", "--layer", "keyframes", "--json")
    assert result.returncode == 0, result.stderr
    via_cli = json.loads(result.stdout)
    [(kind, text)] = raw_get(endpoint, "mopp/plan?start=0&goal=15&layer=keyframes")
    assert kind == "ok"
    assert stable(json.loads(text)) == stable(via_cli)
    [(_, text_semicolon)] = raw_get(endpoint, "mopp/plan?start=0;goal=15;layer=keyframes")
    assert stable(json.loads(text_semicolon)) == stable(via_cli)
    assert [p["cost"] for p in via_cli["paths"]] == [[30.0, 45.0, 3.0], [50.0, 15.0, 3.0]]
    table = mopp(endpoint, "plan", "--start", "0", "--goal", "15", "--layer", "keyframes")
    assert "2 Pareto-optimal path(s) from 0 to 15 on the keyframes layer" in table.stdout
    # the place layer (the default) answers the same way through both clients
    places = json.loads(mopp(endpoint, "plan", "--start", "0", "--goal", "15", "--json").stdout)
    [(_, text)] = raw_get(endpoint, "mopp/plan?start=0&goal=15")
    assert places["layer"] == "places" and stable(json.loads(text)) == stable(places)
    assert places["paths"] and all(p["segments"] and p["places"] for p in places["paths"])


@pytest.mark.parametrize(("selector", "message"), [
    ("mopp/plan?goal=3", "missing start"),
    ("mopp/plan?start=zero&goal=3", "start must be an integer"),
    ("mopp/plan?start=0&goal=4000", "unknown goal keyframe 4000"),
    ("mopp/plan?start=0&goal=3&objectives=distance,bikes", "unknown objective(s) bikes"),
])
def test_bad_requests_get_a_clear_error_and_the_planner_keeps_serving(make_stack, endpoint, selector, message):
    stack = make_stack(["router", "planner"])
    feed_map(stack)
    [(kind, text)] = raw_get(endpoint, selector)
    assert kind == "err" and message in text
    [(kind, _)] = raw_get(endpoint, "mopp/plan?start=0&goal=3")
    assert kind == "ok"


def test_graph_json_has_nodes_edges_costs_and_kinds(make_stack, endpoint):
    stack = make_stack(["router", "planner"])
    feed_map(stack)
    graph = stack.get(keys.GRAPH)[0].json()
    kinds = {e["kind"] for e in graph["edges"]}
    assert kinds == {"odometry", "proximity"}  # the revisit of the start is linked by proximity
    assert graph["objectives"] == ["distance", "car", "truck"]
    assert all(len(n["position"]) == 3 for n in graph["nodes"])


def test_restarted_planner_recovers_its_map_from_disk(make_stack, endpoint, tmp_path):
    stack = make_stack(["router", "planner"], env={"MOPP_STATE_DIR": str(tmp_path / "state")})
    feed_map(stack)
    before = stack.get(keys.GRAPH)[0].json()
    planner = stack.child("planner")
    planner.process.send_signal(signal.SIGKILL)
    planner.process.wait(10)
    stack.supervisor.start_child(planner)
    asyncio.run(stack.supervisor.wait_alive(60))
    after = stack.get(keys.GRAPH)[0].json()
    assert after["nodes"] == before["nodes"] and after["edges"] == before["edges"]
