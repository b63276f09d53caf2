"""Fuzz pass: hypothesis-generated messages of every schema against the real services (issue 22).

A real router, planner, detector and SLAM run as processes (``mopp.testing.Stack``). For every message
type of ``shared.messages.ALL_MESSAGES``, ``--per-type`` (default 1000) generated messages go out on the key
that carries it:

- half are *near-valid*: a valid message with one field replaced by a physical-range extreme (the bounds of
  shared/messages.py and just past them, 0, -1, NaN, +-inf, 1e200, 1e-300, 2**63, empty and 4 KB strings);
  many of these pass validation and reach the services' algorithms;
- half are built field by field from the schema's type hints with the same extremes mixed in.

Stream topics (stereo frames) pass the services' bounded drop-oldest queues; the snapshot schemas
(``GraphSnapshot``, ``CountsSnapshot``) are answers, not topics: this script serves them on
``mopp/slam/graph`` and ``mopp/detector/counts`` and makes the planner and the detector ask again, one
snapshot per ask, by declaring and undeclaring the liveliness token of a ``slam`` / ``detector`` peer.

Pass: every service is still the same process (a crash would end it: the stack does not restart), still
alive on the bus, answers its stats query within 10 s after the pass (not stuck), has no handler errors,
and the planner still answers a plan and its graph.

Usage: ``.venv/bin/python -m bench.bench_fuzz_messages [--per-type 1000]``
Writes ``bench/results/fuzz-messages-<date>.md`` and prints the same table.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime as dt
import math
import os
import platform
import sys
import tempfile
import time
import typing
from pathlib import Path

import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mopp.testing import Stack, free_port
from shared import keys
from shared import messages as m
from shared.bus import Bus, Request

REPO_ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("planner", "detector", "slam")
CONTROL = zenoh.Priority.INTERACTIVE_HIGH

FLOAT_EXTREMES = [0.0, -0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 1e200, -1e200, 1e-300, 5e-324,
                  m.MAX_POSITION_M, -m.MAX_POSITION_M, m.MAX_POSITION_M * (1 + 1e-9), m.MAX_DEPTH_M,
                  m.MAX_DEPTH_M * 1.0001, m.MAX_TIMESTAMP_S, m.MAX_TIMESTAMP_S * 1.0001, m.MAX_ROTATION_ENTRY,
                  m.MAX_ROTATION_ENTRY + 1e-9, m.MAX_FOCAL_PX, m.MAX_FOCAL_PX * 2, m.MAX_BASELINE_M + 1,
                  1.7976931348623157e308]
INT_EXTREMES = [0, -1, 1, 2, m.MAX_FRAME_INDEX, m.MAX_FRAME_INDEX + 1, 2**31, 2**63 - 1, 2**63, -(2**63), 2**64,
                m.MAX_PIXELS, m.MAX_PIXELS + 1, 10**8]
floats = st.one_of(st.sampled_from(FLOAT_EXTREMES), st.floats(allow_nan=True, allow_infinity=True),
                   st.floats(-100.0, 100.0))
ints = st.one_of(st.sampled_from(INT_EXTREMES), st.integers(-(2**64), 2**64), st.integers(-3, 50))
texts = st.one_of(st.sampled_from(["", "00", "car", "truck", "x" * 4096, "é🚗", "a/b*", "\x00"]), st.text(max_size=40))


def pose(x: float = 0.0, z: float = 0.0) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, z]


poses = st.one_of(st.lists(floats, min_size=12, max_size=12),
                  st.tuples(floats, floats).map(lambda p: pose(*p)),
                  st.lists(floats, max_size=16))
points = st.lists(st.one_of(st.lists(floats, min_size=4, max_size=4),
                            st.tuples(ints, floats, floats, floats).map(list)), max_size=8)
sightings = st.lists(st.one_of(
    st.fixed_dictionaries({"track": ints, "cls": texts, "a": ints, "b": ints, "points": points}),
    st.dictionaries(texts, st.one_of(ints, texts, points), max_size=6)), max_size=6)
class_counts = st.dictionaries(texts, ints, max_size=20)


def valid(cls: type[m.Message]) -> m.Message:
    """A valid message of ``cls`` (small images, so that SLAM and the detector process them quickly)."""
    samples = {
        m.StereoFrame: m.StereoFrame("fz", 3, 0.3, 64, 32, bytes(64 * 32), bytes(64 * 32)),
        m.Calibration: m.Calibration("fz", 718.9, 718.9, 32.0, 16.0, 0.54, 64, 32),
        m.EndOfSequence: m.EndOfSequence("fz", 10, 9),
        m.GnssFix: m.GnssFix("fz", 1.0, 49.0, 8.4, 110.0, 2.0),
        m.ImuSamples: m.ImuSamples("fz", [1.0, 1.01], [[0.0, 0.0, 0.1]] * 2, [[0.0, 9.8, 0.0]] * 2),
        m.KeyframeEvent: m.KeyframeEvent(5, 50, 5.0, pose(0.0, 10.0), 4, 40, 2.0, "fz"),
        m.LoopEvent: m.LoopEvent(1, 5, pose(0.0, 0.5), 50, 2.0),
        m.PosesEvent: m.PosesEvent(3, [4, 5], [pose(0.0, 8.0), pose(0.0, 10.0)]),
        m.SlamStatus: m.SlamStatus(7, "lost", "fuzz"),
        m.EdgeCounts: m.EdgeCounts(4, 5, {"car": 1, "truck": 0}, "tracked", 10, 0, 1, None, 40, 50,
                                   [m.Sighting(1, "car", 4, 5, [[45, 1.0, 0.5, 9.0]])]),
        m.GraphSnapshot: m.GraphSnapshot([m.KeyframeEvent(6, 60, 6.0, pose(0.0, 12.0), 5, 50, 2.0).encode()], [],
                                         None),
        m.CountsSnapshot: m.CountsSnapshot([m.EdgeCounts(5, 6, {"car": 2}, "tracked", 10, 0, 1).encode()]),
    }
    return samples[cls]


def field_strategy(hint: typing.Any) -> st.SearchStrategy:
    """Values of a field's type, with the extremes mixed in (wrong-typed values are another test's job)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, __import__("types").UnionType):
        return st.one_of(*[field_strategy(h) for h in typing.get_args(hint)])
    if hint is type(None):
        return st.none()
    if hint is float:
        return floats
    if hint is int:
        return ints
    if hint is str:
        return texts
    if hint is bytes:
        return st.binary(max_size=64)
    if origin is list:
        (item,) = typing.get_args(hint)
        if item is float:
            return poses
        if item is bytes:
            return st.lists(st.binary(max_size=64), max_size=4)
        if typing.get_origin(item) is list:
            return st.lists(poses, max_size=6)
        if typing.get_origin(item) is dict or item is m.Sighting:
            return st.one_of(sightings, st.lists(st.builds(m.Sighting, track=ints, cls=texts, a=ints, b=ints,
                                                           points=points), max_size=6))
        if item is int:
            return st.lists(ints, max_size=6)
        return st.lists(st.one_of(ints, floats, texts), max_size=4)
    if origin is dict:
        return class_counts
    return st.one_of(st.none(), st.lists(ints, max_size=3))


def safe_encode(message: m.Message) -> bytes:
    """The message's msgpack; a field msgpack cannot carry (ints past 64 bits) gives bytes that are not msgpack."""
    try:
        return message.encode()
    except (OverflowError, TypeError, ValueError):
        return repr(message).encode()


def inner_messages() -> st.SearchStrategy:
    """Encoded messages inside a snapshot: near-valid keyframes, loops, poses and counts."""
    return st.one_of(*[near_valid(cls).map(safe_encode)
                       for cls in (m.KeyframeEvent, m.LoopEvent, m.PosesEvent, m.EdgeCounts)])


def near_valid(cls: type[m.Message]) -> st.SearchStrategy:
    """A valid message with one field replaced by a generated value."""
    hints = typing.get_type_hints(cls)
    base = valid(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    overrides = {"keyframes": st.lists(st.deferred(inner_messages), max_size=8),
                 "loops": st.lists(st.deferred(inner_messages), max_size=4),
                 "edges": st.lists(st.deferred(inner_messages), max_size=8),
                 "poses": st.one_of(st.none(), st.deferred(inner_messages)) if cls is m.GraphSnapshot
                 else field_strategy(hints["poses"]) if "poses" in hints else st.none()}
    return st.sampled_from(fields).flatmap(
        lambda name: (overrides[name] if name in overrides and cls in (m.GraphSnapshot, m.CountsSnapshot)
                      else field_strategy(hints[name])).map(lambda value: dataclasses.replace(base, **{name: value})))


def built(cls: type[m.Message]) -> st.SearchStrategy:
    hints = typing.get_type_hints(cls)
    if cls in (m.GraphSnapshot, m.CountsSnapshot):
        return near_valid(cls)
    return st.builds(cls, **{f.name: field_strategy(hints[f.name]) for f in dataclasses.fields(cls)})


def generate(cls: type[m.Message], count: int) -> list[bytes]:
    """``count`` encoded messages of ``cls`` (hypothesis drives the generation; the database is off)."""
    out: list[bytes] = []

    @settings(max_examples=count, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(st.one_of(near_valid(cls), built(cls)))
    def collect(message: m.Message) -> None:
        out.append(safe_encode(message))

    while len(out) < count:  # hypothesis may stop early on a small space; go again with fresh draws
        collect()
    return out[:count]


TOPIC_KEYS = {m.StereoFrame: keys.CAMERA_STEREO, m.Calibration: keys.CAMERA_CALIBRATION,
              m.EndOfSequence: keys.CAMERA_END, m.GnssFix: keys.CAMERA_GNSS, m.ImuSamples: keys.CAMERA_IMU,
              m.KeyframeEvent: keys.SLAM_KEYFRAME, m.LoopEvent: keys.SLAM_LOOP, m.PosesEvent: keys.SLAM_POSES,
              m.SlamStatus: keys.SLAM_STATUS, m.PlaceDescriptor: keys.DEFAULT.slam_descriptor}


def edge_key(payload: bytes, n: int) -> str:
    """The key of the edge the body names (every 7th on another edge's key, which must be refused)."""
    import msgpack

    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        a, b = int(body["a"]), int(body["b"])
        if n % 7 == 0 or not (0 <= a < 2**62 and 0 <= b < 2**62):
            raise ValueError
    except Exception:
        a, b = 4, 5
    return keys.detector_edge(a, b)


def progress(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def vm_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


async def publish_topics(bus: Bus, batches: dict[type, list[bytes]], sent: dict[str, int]) -> None:
    publishers: dict[str, zenoh.Publisher] = {}
    for cls, payloads in batches.items():
        for n, payload in enumerate(payloads):
            key = edge_key(payload, n) if cls is m.EdgeCounts else TOPIC_KEYS[cls]
            if key not in publishers:
                publishers[key] = bus.publisher(key, priority=CONTROL if cls is not m.StereoFrame
                                                else zenoh.Priority.DATA)
                if cls is not m.EdgeCounts:
                    await bus.wait_matching(publishers[key], 5.0)
            publishers[key].put(payload)
            if len(publishers) > 256:  # edge keys are many: keep the declared publishers bounded
                for old in list(publishers)[:128]:
                    publishers.pop(old).undeclare()
            await asyncio.sleep(0.002 if cls is m.StereoFrame else 0.0005)
        sent[cls.SCHEMA] = len(payloads)
        progress(f"published {len(payloads)} {cls.SCHEMA}")


async def serve_snapshots(bus: Bus, batches: dict[type, list[bytes]], sent: dict[str, int]) -> None:
    await asyncio.sleep(1.0)  # the planner's start-up catch-up (nobody answered it) is over
    """One generated snapshot per catch-up ask; asks are triggered by a peer token coming and going."""
    for cls, key, peer in ((m.GraphSnapshot, keys.SLAM_GRAPH, "slam"),
                           (m.CountsSnapshot, keys.DETECTOR_COUNTS, "detector")):
        queue = list(batches[cls])
        answered = 0

        async def answer(request: Request, queue=queue) -> None:
            nonlocal answered
            if queue:
                request.reply(queue.pop())
                answered += 1

        queryable = bus.serve(key, answer)
        asked_at = time.monotonic()
        while queue and time.monotonic() - asked_at < 600:
            before = len(queue)
            token = bus.session.liveliness().declare_token(f"{keys.alive(peer)}")
            deadline = time.monotonic() + 2.0
            while len(queue) == before and time.monotonic() < deadline:
                await asyncio.sleep(0.005)
            token.undeclare()
            await asyncio.sleep(0.01)
        queryable.undeclare()
        sent[cls.SCHEMA] = answered
        progress(f"served {answered} {cls.SCHEMA}")


async def check_health(bus: Bus, pids: dict[str, int], stack: Stack, services: tuple[str, ...]) -> dict[str, dict]:
    report = {}
    alive = {keys.service_of_alive_key(k) for k in await bus.alive_keys(keys.ALIVE_PATTERN, 2.0)}
    for name in services:
        started = time.monotonic()
        replies = await bus.get(keys.stats(name), timeout=10.0)
        answered = bool(replies) and replies[0].ok
        counters = replies[0].json()["counters"] if answered else {}
        report[name] = {"same_process": stack.child(name).running() and stack.child(name).process.pid == pids[name],
                        "alive": name in alive, "stats_s": round(time.monotonic() - started, 3),
                        "answered": answered, "handler_errors": counters.get("handler_errors", 0),
                        "rejected": counters.get("rejected", 0),
                        "bad_items": counters.get("bad_items", 0), "rss_mb": round(vm_rss_mb(pids[name])),
                        "errors": replies[0].json().get("errors", [])[-3:] if answered else []}
    graph = await bus.get(keys.GRAPH, timeout=30.0)
    report["planner"]["graph_ok"] = bool(graph) and graph[0].ok
    nodes = graph[0].json()["nodes"] if report["planner"]["graph_ok"] else []
    if len(nodes) >= 2:
        plan = await bus.get(f"{keys.PLAN}?start={nodes[0]['id']};goal={nodes[-1]['id']}", timeout=120.0)
        report["planner"]["plan_ok"] = bool(plan) and (plan[0].ok or not plan[0].text().startswith("internal"))
    else:
        report["planner"]["plan_ok"] = None
    report["planner"]["graph_nodes"] = len(nodes)
    return report


def run_phase(services: tuple[str, ...], log_dir: Path, feed) -> dict[str, dict]:
    """Start router + ``services``, run ``feed(bus)``, and report each service's health."""
    stack = Stack(["router", *services], f"tcp/127.0.0.1:{free_port()}", log_dir)
    stack.start(timeout=120.0)
    pids = {name: stack.child(name).process.pid for name in services}

    async def work(bus: Bus) -> dict:
        await feed(bus)
        await asyncio.sleep(5.0)  # the last messages reach their handlers
        return await check_health(bus, pids, stack, services)

    try:
        return stack.call(work)
    finally:
        stack.stop()


def run(per_type: int, out: Path | None) -> bool:
    started = time.monotonic()
    batches = {}
    for cls in m.ALL_MESSAGES:
        batches[cls] = generate(cls, per_type)
        progress(f"generated {len(batches[cls])} {cls.SCHEMA}")
    generated_s = time.monotonic() - started
    log_dir = Path(tempfile.mkdtemp(prefix="fuzz-messages-"))
    sent: dict[str, int] = {}
    # snapshots are query replies, verify requests/replies query payloads (the fleet's): not topics
    topics = {c: p for c, p in batches.items()
              if c not in (m.GraphSnapshot, m.CountsSnapshot, m.VerifyRequest, m.VerifyReply)}
    # Phase 1: every topic against router, planner, detector and SLAM.
    report = run_phase(SERVICES, log_dir / "topics", lambda bus: publish_topics(bus, topics, sent))
    # Phase 2: the snapshots, served to a planner whose slam and detector peers are this script (a real
    # peer's token would hide the token coming and going that makes the planner ask again).
    snapshots = run_phase(("planner",), log_dir / "snapshots", lambda bus: serve_snapshots(bus, batches, sent))
    report["planner (snapshots)"] = snapshots["planner"]
    elapsed = time.monotonic() - started
    planners = [r for name, r in report.items() if name.startswith("planner")]
    ok = all(r["same_process"] and r["alive"] and r["answered"] and r["handler_errors"] == 0
             for r in report.values()) and all(r["graph_ok"] and r["plan_ok"] is not False for r in planners)
    lines = [f"# Fuzz pass over every message type against the real services ({dt.date(2026, 12, 22)})", "",
             f"`python -m bench.bench_fuzz_messages --per-type {per_type}`; "
             f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"load {os.getloadavg()[0]:.1f} at the end; generation {generated_s:.0f} s, "
             f"whole run {elapsed:.0f} s. Logs: {log_dir}", "",
             "| schema | generated | sent or served |", "|---|---|---|"]
    lines += [f"| {cls.SCHEMA} | {len(batches[cls])} | {sent.get(cls.SCHEMA, 0)} |" for cls in m.ALL_MESSAGES]
    lines += ["", "| service | same process (no crash) | alive | stats answered in s | handler errors | rejected "
              "| bad snapshot items | RSS MB |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {name} | {r['same_process']} | {r['alive']} | {r['stats_s']} | {r['handler_errors']} | "
              f"{r['rejected']} | {r['bad_items']} | {r['rss_mb']} |" for name, r in report.items()]
    lines += [""] + [f"{name} after the pass: graph answered {report[name]['graph_ok']} "
                     f"({report[name]['graph_nodes']} keyframes), a plan answered {report[name]['plan_ok']}."
                     for name in report if name.startswith("planner")]
    lines += ["",
              "", f"**{'PASS' if ok else 'FAIL'}**: 0 crashes and 0 stuck services is the target."]
    for name, r in report.items():
        if r["errors"]:
            lines.append(f"- {name} last errors: {r['errors']}")
    text = "\n".join(lines) + "\n"
    print(text)
    if out is not None:
        out.write_text(text)
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-type", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results" / "fuzz-messages-2026-12-22.md")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    return 0 if run(args.per_type, None if args.no_write else args.out) else 1


if __name__ == "__main__":
    sys.exit(main())
