"""mopp/client.py against a real router and planner: graph?since, the one watch loop, stats, namespaces."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys

import orjson
import pytest

from mopp.client import PlanError, PlannerClient
from shared import keys
from shared.keys import KeySpace
from shared.messages import KeyframeEvent
from shared.plan import graph_selector

pytestmark = pytest.mark.integration


def grown(last: KeyframeEvent, step: int) -> KeyframeEvent:
    """A keyframe 3 m beyond ``last`` (a new version of the map)."""
    return KeyframeEvent(id=last.id + step, frame_index=last.frame_index + 30 * step, timestamp=last.timestamp + step,
                         pose=list(last.pose[:11]) + [last.pose[11] + 3.0 * step], prev_id=last.id + step - 1,
                         prev_frame_index=last.frame_index + 30 * (step - 1), distance=3.0, sequence="00")


def test_graph_since_the_current_version_is_just_the_version(map_stack) -> None:
    async def work(bus):
        full = (await bus.get(keys.GRAPH))[0]
        version = orjson.loads(full.payload)["version"]
        same = (await bus.get(graph_selector(keys.GRAPH, version)))[0]
        older = (await bus.get(graph_selector(keys.GRAPH, version - 1)))[0]
        bad = (await bus.get(f"{keys.GRAPH}?since=soon"))[0]
        return version, full, same, older, bad

    version, full, same, older, bad = map_stack.call(work)
    assert orjson.loads(same.payload) == {"version": version, "unchanged": True}
    assert len(same.payload) < 40 < len(full.payload) // 100, "an unchanged city map costs a tiny reply"
    assert orjson.loads(older.payload) == orjson.loads(full.payload)
    assert not bad.ok and "since must be a graph version" in bad.text()


def test_watch_hands_over_each_version_once_and_asks_the_standing_plans_again(map_stack) -> None:
    last = map_stack.events[-1]
    seen: list[int] = []
    plans: list[tuple[int, dict]] = []
    polls: list[bool] = []

    async def work(bus):
        client = PlannerClient(bus)
        stop = asyncio.Event()
        standing = [{"start": 3, "goal": 25, "layer": "keyframes"}, {"start": 3, "goal": 99999}]
        watcher = asyncio.ensure_future(client.watch(
            stop, on_graph=lambda g: seen.append(g.version), standing=standing,
            on_plan=lambda plan, request: plans.append((plan.graph_version, request)),
            after_poll=polls.append, poll_s=0.1))
        try:
            while len(polls) < 5:
                await asyncio.sleep(0.05)
            bus.put(keys.SLAM_KEYFRAME, grown(last, 1).encode())
            while len(seen) < 2:
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
        finally:
            stop.set()
            await watcher

    map_stack.call(work)
    assert len(seen) == 2 and seen[1] > seen[0], "each version once, however many polls"
    assert [v for v, _ in plans] == seen, "the answered standing plan is asked again on each new version"
    assert all(request["goal"] == 25 for _, request in plans), "the refused one is logged, not handed over"
    assert polls[0] and polls.count(True) == 2 and len(polls) >= 7


def test_plans_stats_and_refusals_through_the_client(map_stack) -> None:
    async def work(bus):
        client = PlannerClient(bus)
        plan = await client.plan({"start": 3, "goal": 25, "layer": "keyframes", "thin": 2})
        with pytest.raises(PlanError, match="unknown goal keyframe 9999") as refused:
            await client.plan({"start": 3, "goal": 9999})
        with pytest.raises(ValueError, match="unknown parameter"):
            await client.plan({"start": 3, "goal": 4, "colour": "red"})
        return plan, refused.value, await client.stats(), await client.status()

    plan, refused, stats, status = map_stack.call(work)
    assert plan.layer == "keyframes" and 1 <= len(plan.paths) <= 2 and plan.thinned_from >= len(plan.paths)
    assert refused.refused.startswith("unknown goal keyframe 9999")
    assert set(stats) == {"planner"} and stats["planner"].pid and "graph" in stats["planner"].extra
    assert {"router", "planner"} <= set(status.alive) and status.stats_permitted


def test_another_namespace_sees_no_stack(map_stack) -> None:
    async def work(bus):
        client = PlannerClient(bus, KeySpace("car1"))
        with pytest.raises(PlanError, match="no planner answered car1/plan"):
            await client.plan({"start": 3, "goal": 25})
        return await client.graph(), await client.status()

    graph, status = map_stack.call(work)
    assert graph is None and status.alive == [] and status.stats == {}


def mopp(*args: str, endpoint: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    return subprocess.run([sys.executable, "-m", "mopp.cli", *args], env=env, capture_output=True, text=True,
                          timeout=60)


def test_the_tools_namespace_option(map_stack) -> None:
    elsewhere = mopp("plan", "--namespace", "car1", "--start", "3", "--goal", "25", endpoint=map_stack.endpoint)
    assert elsewhere.returncode == 1 and "no planner answered car1/plan" in elsewhere.stderr
    here = mopp("plan", "--namespace", "mopp", "--start", "3", "--goal", "25", "--layer", "keyframes", "--thin", "2",
                "--json", endpoint=map_stack.endpoint)
    assert here.returncode == 0, here.stderr
    assert orjson.loads(here.stdout)["thinned_from"] is not None
    status = mopp("status", "--namespace", "car1", endpoint=map_stack.endpoint)
    assert status.returncode == 1 and "no MOPP service is alive" in status.stdout
    wrong = mopp("status", "--namespace", "a*b", endpoint=map_stack.endpoint)
    assert wrong.returncode == 2 and "not a valid key prefix" in wrong.stderr and "Traceback" not in wrong.stderr
