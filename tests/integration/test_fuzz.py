"""Fuzzing the running services over the real bus: the plan queryable and every subscribed key.

1. A real planner with a small map (keyframes around a square block, counts, one loop) gets more than a
   thousand generated selectors and payloads on ``mopp/plan`` (hypothesis): random and known parameter
   names, numbers huge and negative, unicode, empty parts, duplicates, both ``;`` and ``&``. Every query
   must get exactly one reply within the timeout: a JSON plan, or an error in clear text.
2. Random and truncated bytes, wrong schema versions and names, a nesting bomb, ~5 MB and > 32 MiB
   payloads on every key that slam, detector and planner subscribe to: each is rejected and counted on
   ``mopp/stats/<service>``, every service keeps running, and its resident memory stays bounded.
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mopp.testing import Stack
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import (
    MAX_MESSAGE_BYTES,
    Calibration,
    EdgeCounts,
    EndOfSequence,
    KeyframeEvent,
    LoopEvent,
    PosesEvent,
    StereoFrame,
)
from tests.conftest import free_port

pytestmark = pytest.mark.integration

SIDE = 10  # keyframes per side of the square block
KEYFRAMES = 4 * SIDE
STEP = 2.0  # metres between keyframes
QUERY_TIMEOUT_S = 30.0  # generous: the machine is shared; a hang shows as a missing reply, not a slow one
# One flood may leave up to this much resident (buffers the allocator keeps for reuse: measured ~+240 MB with
# four 33 MiB payloads per service); a second identical flood must add less than half of it.
MAX_RSS_GROWTH_MB = 400


# --- a small map -------------------------------------------------------------------------------------


def square_route() -> list[tuple[float, float]]:
    """(x, z) of each keyframe around a square block, back to 2 m from the start (a revisit)."""
    points, x, z = [], 0.0, 0.0
    for dx, dz in ((1, 0), (0, 1), (-1, 0), (0, -1)):
        for _ in range(SIDE):
            points.append((x, z))
            x, z = x + dx * STEP, z + dz * STEP
    return points


def pose_at(x: float, z: float) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, z]


def map_messages(seed: int = 7) -> list[tuple[str, bytes]]:
    """(key, payload) of the keyframes, edge counts and one loop closure of the square block."""
    rng = random.Random(seed)
    messages = []
    for i, (x, z) in enumerate(square_route()):
        prev = i - 1 if i else None
        event = KeyframeEvent(i, 5 * i, 0.5 * i, pose_at(x, z), prev, None if prev is None else 5 * prev,
                              STEP if i else 0.0, "fuzz")
        messages.append((keys.SLAM_KEYFRAME, event.encode()))
        if prev is not None:
            counts = {"car": rng.randint(0, 6), "truck": rng.randint(0, 2)}
            messages.append((keys.detector_edge(prev, i), EdgeCounts(prev, i, counts, "tracked", 5, 0).encode()))
    messages.append((keys.SLAM_LOOP, LoopEvent(0, KEYFRAMES - 1, pose_at(0.0, -STEP), 80, STEP).encode()))
    return messages


async def publish_map(bus: Bus) -> None:
    publishers = {}
    for key, payload in map_messages():
        if key not in publishers:
            publishers[key] = bus.publisher(key, priority=zenoh.Priority.INTERACTIVE_HIGH)
            await bus.wait_matching(publishers[key])
        publishers[key].put(payload)


async def wait_for_graph(bus: Bus, nodes: int, counted: int, timeout: float = 30.0) -> dict:
    """The planner's graph once it holds ``nodes`` keyframes, ``counted`` counted edges and the loop."""
    deadline = time.monotonic() + timeout
    graph: dict = {}
    while time.monotonic() < deadline:
        (reply,) = await bus.get(keys.GRAPH)
        graph = reply.json()
        known = sum(1 for e in graph["edges"] if e["kind"] == "odometry" and e["counts_known"])
        loops = sum(1 for e in graph["edges"] if e["kind"] == "loop")
        if len(graph["nodes"]) == nodes and known == counted and loops == 1:
            return graph
        await asyncio.sleep(0.2)
    raise AssertionError(f"the planner's graph never filled: {graph.get('nodes', [])[:3]}...")


@pytest.fixture(scope="module")
def planner_stack(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("fuzz") / "logs"
    stack = Stack(["router", "planner"], f"tcp/127.0.0.1:{free_port()}", log_dir)
    stack.start()

    async def feed(bus: Bus) -> dict:
        await publish_map(bus)
        graph = await wait_for_graph(bus, KEYFRAMES, KEYFRAMES - 1)
        # warm-up: the first plan loads the compiled search kernels
        (reply,) = await bus.get(f"{keys.PLAN}?start=0;goal={KEYFRAMES // 2}", timeout=120.0)
        assert reply.ok, reply.text()
        return graph

    try:
        graph = stack.call(feed)
        assert {e["kind"] for e in graph["edges"]} >= {"odometry", "loop"}
        yield stack
    finally:
        stack.stop()


@pytest.fixture(scope="module")
def session(planner_stack):
    with zenoh.open(BusConfig(connect=[planner_stack.endpoint]).to_zenoh()) as opened:
        yield opened


# --- generated selectors -------------------------------------------------------------------------------

KNOWN = ["start", "goal", "start_xy", "goal_xy", "objectives", "max_paths", "all_paths"]
names = st.one_of(st.sampled_from(KNOWN), st.sampled_from(["", " start", "GOAL", "goal ", "x", "🚗"]),
                  st.text(max_size=12))
numbers = st.one_of(st.integers(-5, KEYFRAMES + 5), st.integers(-(2**70), 2**70),
                    st.sampled_from(["9" * 5000, "1e3", "0x10", "٣", "1_0", "-0", "+3", " 7 ", "３"]))
values = st.one_of(
    numbers.map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.tuples(st.floats(-100, 100), st.floats(-100, 100)).map(lambda p: f"{p[0]},{p[1]}"),
    st.sampled_from(["", "nan,nan", "inf,-inf", "1,2,3", ",", "distance,car,truck", "truck,distance",
                     "car,car", "distance,,car", "speed", "1", "0", "true", "yes"]),
    st.text(max_size=40),
)
parameter = st.tuples(names, values, st.booleans()).map(lambda p: f"{p[0]}={p[1]}" if p[2] else p[0])
separators = st.sampled_from([";", "&", ";;", "&&", "; ", "&;"])
selectors = st.tuples(st.lists(parameter, max_size=8), separators).map(lambda p: p[1].join(p[0]))
payloads = st.one_of(st.none(), st.binary(max_size=512), st.text(max_size=64).map(str.encode))

sent_queries: list[str] = []  # every query this module sent to the planner (checked against its counter)
fuzzed: list[str] = []  # those of the generated test


def ask(session: zenoh.Session, selector: str, payload: bytes | None) -> list[tuple[bool, bytes]]:
    """Every reply (unconsolidated: a second reply would show) as (ok, payload)."""
    replies = session.get(selector, payload=payload, timeout=QUERY_TIMEOUT_S,
                          consolidation=zenoh.ConsolidationMode.NONE)
    return [(True, r.ok.payload.to_bytes()) if r.ok is not None else (False, r.err.payload.to_bytes())
            for r in replies]


def check_reply(selector: str, replies: list[tuple[bool, bytes]]) -> None:
    shown = f"{selector!r:.300}"
    assert len(replies) == 1, f"{shown}: {len(replies)} replies {replies!r:.300}"
    ok, payload = replies[0]
    if ok:
        plan = json.loads(payload)
        assert isinstance(plan["paths"], list) and plan["complete"] in (True, False), plan
        for path in plan["paths"]:
            assert path["nodes"][0] == plan["start"] and path["nodes"][-1] == plan["goal"]
        return
    text = payload.decode("utf-8")  # clear text: must decode
    # Clear text: says something, no stack trace, not longer than what it may quote back of the request.
    assert text.strip() and "Traceback" not in text and len(text) < 500 + len(selector), f"{shown}: {text!r:.300}"
    assert "Timeout" not in text, f"{shown}: the planner did not answer in {QUERY_TIMEOUT_S} s"
    assert not text.startswith("internal error"), f"{shown}: {text:.300}"


@pytest.mark.slow  # over 10 s on the shared 2-core machine: out of the fast loop
@settings(max_examples=1100, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(selector=selectors, payload=payloads)
def test_every_generated_plan_query_gets_one_clear_reply(session, selector, payload):
    full = f"{keys.PLAN}?{selector}"
    sent_queries.append(full)
    fuzzed.append(full)
    check_reply(full, ask(session, full, payload))


@pytest.mark.parametrize("selector", [
    "start=0&goal=20", "start=0;goal=20", "start=%200;goal=2%30", "start=3;goal=3", "start_xy=0,0;goal_xy=20,20",
    "start=0;goal=39;objectives=truck,distance", "start=0;goal=39;max_paths=1", "start=0;goal=20;all_paths=1",
])
def test_valid_plan_queries_answer_a_plan(session, selector):
    sent_queries.append(selector)
    ((ok, payload),) = ask(session, f"{keys.PLAN}?{selector}", None)
    assert ok, payload
    assert json.loads(payload)["paths"], payload


def test_a_repeated_parameter_is_refused_clearly(session):
    sent_queries.append("repeated start")  # which one was meant? (issue 14: it used to be the last one)
    ((ok, payload),) = ask(session, f"{keys.PLAN}?start=0;goal=20;start=5", None)
    assert not ok and b"given more than once: 'start'" in payload, payload


def test_huge_max_paths_is_refused_clearly(session):
    sent_queries.append("huge max_paths")
    ((ok, payload),) = ask(session, f"{keys.PLAN}?start=0;goal=20;max_paths={2**64}", None)
    assert not ok and not payload.decode().startswith("internal error"), payload


@pytest.mark.slow  # needs the (slow) fuzz run above
def test_the_planner_survived_and_counted_every_query(planner_stack, session):
    if not fuzzed:
        pytest.skip("run with test_every_generated_plan_query_gets_one_clear_reply (the whole module)")
    assert len(fuzzed) >= 1000
    assert planner_stack.child("planner").running(), planner_stack.logs("planner")
    alive = [str(r.ok.key_expr) for r in session.liveliness().get(keys.alive("planner"), timeout=2.0) if r.ok]
    assert alive == [keys.alive("planner")]
    ((ok, payload),) = ask(session, keys.stats("planner"), None)
    counters = json.loads(payload)["counters"]
    # every query reached the handler (+1: the fixture's warm-up plan)
    assert counters["plan_queries"] == len(sent_queries) + 1, counters
    assert counters.get("rejected", 0) == 0  # nothing on the subscriptions was malformed


# --- malformed messages on every subscribed key ----------------------------------------------------------

SUBSCRIBED = {
    "slam": [keys.CAMERA_STEREO, keys.CAMERA_CALIBRATION, keys.CAMERA_END],
    "detector": [keys.CAMERA_STEREO, keys.SLAM_KEYFRAME, keys.CAMERA_END, keys.CAMERA_CALIBRATION],
    "planner": [keys.SLAM_KEYFRAME, keys.SLAM_LOOP, keys.SLAM_POSES, keys.detector_edge(1, 2)],
}


def valid_message(key: str) -> bytes:
    """A valid message of the schema each key carries (only ever sent truncated or altered)."""
    by_key = {
        keys.CAMERA_STEREO: StereoFrame("00", 3, 0.3, 4, 2, bytes(8), bytes(8)),
        keys.CAMERA_CALIBRATION: Calibration("00", 718.9, 718.9, 607.2, 185.2, 0.54, 1241, 376),
        keys.CAMERA_END: EndOfSequence("00", 10, 9),
        keys.SLAM_KEYFRAME: KeyframeEvent(5, 50, 5.0, pose_at(0, 0), 4, 40, 1.5),
        keys.SLAM_LOOP: LoopEvent(1, 5, pose_at(0, 0), 50, 2.0),
        keys.SLAM_POSES: PosesEvent(3, [1, 2], [pose_at(0, 0), pose_at(0, 1)]),
    }
    return by_key.get(key, EdgeCounts(1, 2, {"car": 1}, "tracked", 3, 0)).encode()


def with_fields(payload: bytes, **changes) -> bytes:
    body = msgpack.unpackb(payload, raw=False)
    body.update(changes)
    return msgpack.packb(body, use_bin_type=True)


def malformed_payloads(key: str, rng: random.Random) -> tuple[list[bytes], list[bytes]]:
    """(small, big): everything a broken or hostile publisher might send on ``key``; none is valid."""
    good = valid_message(key)
    other = valid_message(keys.SLAM_LOOP if key != keys.SLAM_LOOP else keys.CAMERA_END)
    randoms = [rng.randbytes(rng.randint(0, 4096)) for _ in range(20)]
    truncated = [good[:cut] for cut in sorted({1, 2, len(good) // 3, len(good) // 2, len(good) - 1})]
    versions = [with_fields(good, v=v) for v in (0, 2, 99, -1, "1", None)]
    schemas = [other, with_fields(good, schema="Keyframe"), with_fields(good, schema=None)]
    fields = [with_fields(good, extra_field=1), msgpack.packb({"schema": "x"}), msgpack.packb([1, 2, 3]),
              msgpack.packb(None), msgpack.packb("text")]
    bombs = [b"\x91" * 100_000 + b"\xc0", b"\xdd\xff\xff\xff\xff", b"\xdb\x7f\xff\xff\xff"]
    big = [with_fields(good, v=2, padding=rng.randbytes(5 * 1024 * 1024)),
           rng.randbytes(MAX_MESSAGE_BYTES + 1024 * 1024)]
    return randoms + truncated + versions + schemas + fields + bombs, big


def vm_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


class Flood:
    """Publishes malformed payloads and tracks how many rejections each service owes."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.expected = {name: 0 for name in SUBSCRIBED}
        self.sent: dict[str, int] = {}

    async def put(self, key: str, payload: bytes) -> None:
        if key not in self.publishers:
            self.publishers[key] = self.bus.publisher(key)
            await self.bus.wait_matching(self.publishers[key])
        self.publishers[key].put(payload)
        self.sent[key] = self.sent.get(key, 0) + 1
        for name, subscribed in SUBSCRIBED.items():
            self.expected[name] += key in subscribed

    async def counters(self) -> dict[str, dict]:
        counters = {}
        for name in SUBSCRIBED:
            (reply,) = await self.bus.get(keys.stats(name))
            assert reply.ok, reply.text()
            counters[name] = reply.json()["counters"]
        return counters

    async def settled(self, timeout: float = 30.0) -> dict[str, dict]:
        """Counters once every service has rejected (or, for frames, dropped) all it was sent."""
        deadline = time.monotonic() + timeout
        while True:
            counters = await self.counters()
            seen = {n: c.get("rejected", 0) + c.get("frames_dropped_by_queue", 0) for n, c in counters.items()}
            if seen == self.expected or time.monotonic() > deadline:
                return counters
            await asyncio.sleep(0.1)


@pytest.mark.slow  # over 10 s on the shared 2-core machine: out of the fast loop
def test_malformed_messages_on_every_key_are_rejected_counted_and_survived(make_stack):
    stack = make_stack(["router", "planner", "detector", "slam"])
    pids = {name: stack.child(name).process.pid for name in SUBSCRIBED}
    rng = random.Random(20261213)
    flooded = sorted({key for subscribed in SUBSCRIBED.values() for key in subscribed})
    payloads = {key: malformed_payloads(key, rng) for key in flooded}
    good = KeyframeEvent(7, 70, 7.0, pose_at(0, 0), None, None, 0.0)
    rss: list[dict[str, float]] = []

    async def one_round(flood: Flood) -> dict[str, dict]:
        for key, (small, _) in payloads.items():
            for payload in small:
                await flood.put(key, payload)
                await asyncio.sleep(0.001)  # a flood all the same, but the loop keeps breathing
        await flood.settled()
        for key, (_, big) in payloads.items():
            for payload in big:  # one at a time: memory must come back after each
                await flood.put(key, payload)
                await flood.settled()
        await asyncio.sleep(0.5)
        rss.append({name: vm_rss_mb(pid) for name, pid in pids.items()})
        return await flood.settled()

    async def run(bus: Bus) -> tuple[Flood, dict[str, dict]]:
        flood = Flood(bus)
        rss.append({name: vm_rss_mb(pid) for name, pid in pids.items()})
        await one_round(flood)
        await one_round(flood)  # the same again: whatever was kept the first time is reused
        bus.put(keys.SLAM_KEYFRAME, good.encode())  # a valid message after all that still counts
        await asyncio.sleep(1.0)
        return flood, await flood.counters()

    flood, counters = stack.call(run)
    for service, subscribed in SUBSCRIBED.items():
        c = counters[service]
        dropped = c.get("frames_dropped_by_queue", 0)  # frames pass a bounded drop-oldest inbox
        for key in subscribed:
            seen = c.get(f"rejected:{key}", 0) + (dropped if key == keys.CAMERA_STEREO else 0)
            assert seen == flood.sent[key], (service, key, seen, flood.sent[key], c)
        assert c.get("handler_errors", 0) == 0, c
        assert stack.child(service).running(), stack.logs(service)
    assert counters["planner"]["received:keyframe"] == 1 and counters["detector"]["received:keyframe"] == 1
    graph = stack.get(keys.GRAPH)[0].json()
    assert [n["id"] for n in graph["nodes"]] == [7]
    alive = stack.call(lambda bus: bus.alive_keys(keys.ALIVE_PATTERN))
    assert {keys.service_of_alive_key(k) for k in alive} >= set(SUBSCRIBED)
    before, first, second = rss
    growth = {name: round(second[name] - before[name]) for name in SUBSCRIBED}
    again = {name: round(second[name] - first[name]) for name in SUBSCRIBED}
    # Bounded: the whole flood costs less than MAX_RSS_GROWTH_MB, and a second flood (another ~80-160 MB
    # of payloads per service) adds far less than its size: nothing is kept per message.
    print(f"RSS MB before {before} after one flood {first} after two {second}")
    assert all(g < MAX_RSS_GROWTH_MB for g in growth.values()), (growth, before, first, second)
    assert all(a < MAX_RSS_GROWTH_MB / 2 for a in again.values()), (again, before, first, second)
    logs = stack.logs()
    assert "exceeds 33554432" in logs and "unsupported schema version" in logs and "not msgpack" in logs
