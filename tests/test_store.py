"""Durable state: the SQLite message store and the planner's recovery from it."""

from __future__ import annotations

import dataclasses
import logging
import math
import sqlite3

import pytest

from services.planner.map.graph import GraphSettings
from services.planner.map.state import PlannerState
from services.planner.requests import parse_plan_request, run_plan
from shared.messages import CountsSnapshot, EdgeCounts, GraphSnapshot, KeyframeEvent, LoopEvent, PosesEvent
from shared.runtime import apply_items
from shared.store import MessageStore


def pose(x: float, z: float) -> list[float]:
    return [1.0, 0, 0, x, 0, 1.0, 0, 0, 0, 0, 1.0, z]


def feed(state: PlannerState) -> None:
    for i in range(6):
        state.on_keyframe(KeyframeEvent(i, 10 * i, float(i), pose(0, 2.0 * i), i - 1 if i else None,
                                        10 * (i - 1) if i else None, 2.0 if i else 0.0))
    state.on_counts(EdgeCounts(0, 1, {"car": 1, "truck": 0}, "tracked", 10, 0))
    state.on_counts(EdgeCounts(0, 1, {"car": 3, "truck": 1}, "tracked", 10, 0, revision=1))
    state.on_loop(LoopEvent(0, 5, pose(0, 10.0), 120, 10.0))
    state.on_poses(PosesEvent(1, [5], [pose(0.5, 9.5)]))


def test_store_keeps_the_latest_message_per_slot_in_write_order(tmp_path):
    store = MessageStore(tmp_path / "s.sqlite")
    a = KeyframeEvent(1, 1, 0.0, pose(0, 0), None, None, 0.0)
    b = KeyframeEvent(2, 2, 0.0, pose(0, 1), 1, 1, 1.0)
    store.put("keyframe/1", a)
    store.put("keyframe/2", b)
    store.put("keyframe/1", a)  # rewritten: now after 2
    assert [slot for slot, _ in store.items()] == ["keyframe/2", "keyframe/1"]
    store.close()
    assert len(MessageStore(tmp_path / "s.sqlite")) == 2  # survives reopening


def test_planner_map_is_rebuilt_identically_from_disk(tmp_path):
    path = tmp_path / "planner.sqlite"
    live = PlannerState(store=MessageStore(path))
    feed(live)
    recovered = PlannerState(store=MessageStore(path))
    done = recovered.recover()
    assert done.bad == 0 and done.applied == 6 + 1 + 1 + 1  # keyframes, latest counts, loop, poses
    want, got = live.graph.to_json(), recovered.graph.to_json()
    for graph in (want, got):
        graph.pop("version")
    assert got == want
    assert got["edges"][0]["costs"] == {"distance": 2.0, "car": 3.0, "truck": 1.0}


def test_a_corrupt_row_is_skipped_and_reported(tmp_path):
    path = tmp_path / "planner.sqlite"
    live = PlannerState(store=MessageStore(path))
    feed(live)
    with sqlite3.connect(path) as db:
        db.execute("UPDATE items SET payload = x'00ff' WHERE slot = 'loop/0/5'")
    recovered = PlannerState(store=MessageStore(path))
    done = recovered.recover()
    assert done.bad == 1 and done.applied == 8
    assert not recovered.graph.loops and len(recovered.graph.keyframes) == 6


# --- a damaged state file (issue 14, item 3) --------------------------------------------------------


def damage(path, kind: str) -> None:
    data = path.read_bytes()
    if kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    else:  # garbage over the 100-byte SQLite header
        path.write_bytes(b"\xde\xad\xbe\xef" * 25 + data[100:])


@pytest.mark.parametrize("kind", ["truncated", "garbage header"])
def test_a_damaged_state_file_is_moved_aside_loudly_and_a_fresh_one_starts(tmp_path, kind, caplog):
    path = tmp_path / "planner.sqlite"
    live = PlannerState(store=MessageStore(path))
    for i in range(400):  # several pages, so that a truncation cuts the b-tree
        live.on_keyframe(KeyframeEvent(i, i, float(i), pose(0, i), i - 1 if i else None, i - 1 if i else None,
                                       1.0 if i else 0.0))
    live.store.close()
    damage(path, kind)
    with caplog.at_level(logging.ERROR):
        store = MessageStore.open(path, logging.getLogger("mopp.planner"))
    [record] = [r for r in caplog.records if r.levelno >= logging.ERROR]
    [moved] = tmp_path.glob("planner.sqlite.corrupt-*[0-9]Z")
    assert str(path) in record.getMessage() and moved.name in record.getMessage()
    assert "\n" not in record.getMessage()
    assert len(store) == 0  # empty: rebuilt from the peers' snapshots by the service
    store.put("keyframe/0", KeyframeEvent(0, 0, 0.0, pose(0, 0), None, None, 0.0))
    assert len(MessageStore.open(path)) == 1
    assert moved.read_bytes()[:4] == (b"\xde\xad\xbe\xef" if kind != "truncated" else b"SQLi")


def test_a_sound_state_file_opens_untouched(tmp_path, caplog):
    path = tmp_path / "planner.sqlite"
    feed(PlannerState(store=MessageStore(path)))
    with caplog.at_level(logging.WARNING):
        assert len(MessageStore.open(path)) == 9
    assert not caplog.records and not list(tmp_path.glob("*corrupt*"))


# --- single unreadable rows (issue 14, item 4) --------------------------------------------------------


def drive() -> tuple[list[KeyframeEvent], list[LoopEvent], PosesEvent, list[EdgeCounts]]:
    """Twelve keyframes round a block and back near the start, a loop 1-11, optimised poses, counts."""
    corners = [(0, 0), (10, 0), (20, 0), (20, 10), (20, 20), (10, 20), (0, 20), (0, 10), (0, 2)]
    points = corners + [(5, 10), (10, 10), (1, 0)]
    events = []
    for i, (x, z) in enumerate(points):
        distance = math.dist(points[i - 1], (x, z)) if i else 0.0
        events.append(KeyframeEvent(i, 10 * i, float(i), pose(x, z), i - 1 if i else None,
                                    10 * (i - 1) if i else None, distance))
    loops = [LoopEvent(1, 11, pose(0, 0), 80, 1.0)]
    poses = PosesEvent(2, [e.id for e in events], [pose(x + 0.1, z) for x, z in points])
    counts = [EdgeCounts(i, i + 1, {"car": (3 * i) % 5, "truck": i % 2}, "tracked", 10, 0)
              for i in range(len(points) - 1)]
    return events, loops, poses, counts


def fed_planner(store: MessageStore | None) -> PlannerState:
    state = PlannerState(GraphSettings(proximity_radius=3.0, proximity_min_separation=15.0), store)
    events, loops, poses, counts = drive()
    for event in events:
        state.on_keyframe(event)
    for count in counts:
        state.on_counts(count)
    for loop in loops:
        state.on_loop(loop)
    state.on_poses(poses)
    return state


def snapshots() -> tuple[GraphSnapshot, CountsSnapshot]:
    """What SLAM and the detector answer on mopp/slam/graph and mopp/detector/counts (SLAM's keyframes
    carry their latest optimised pose, as services/slam/service.py keeps them)."""
    events, loops, poses, counts = drive()
    optimised = dict(zip(poses.ids, poses.poses))
    events = [dataclasses.replace(e, pose=optimised[e.id]) for e in events]
    return (GraphSnapshot([e.encode() for e in events], [lp.encode() for lp in loops], poses.encode()),
            CountsSnapshot([c.encode() for c in counts]))


def plan_answers(state: PlannerState) -> dict:
    ids = sorted(state.graph.keyframes)
    answers = {}
    for start in ids:
        for goal in ids:
            reply = run_plan(state.graph, parse_plan_request({"start": str(start), "goal": str(goal)}, state.graph))
            answers[start, goal] = (reply["paths"], reply["complete"], reply["reason"], reply["pending_edges"])
    return answers


def dangling(graph) -> list:
    return [(e.a, e.b, e.kind) for e in graph.edges() if not {e.a, e.b} <= set(graph.keyframes)]


@pytest.mark.parametrize("slot", ["keyframe/5", "keyframe/0", "keyframe/11", "loop/1/11", "poses", "counts/5/6"])
def test_map_recovered_around_an_unreadable_row_plans_like_an_undisturbed_one(tmp_path, slot):
    undisturbed = plan_answers(fed_planner(None))
    path = tmp_path / "planner.sqlite"
    fed_planner(MessageStore(path)).store.close()
    with sqlite3.connect(path) as db:
        assert db.execute("UPDATE items SET payload = x'c1c1' WHERE slot = ?", (slot,)).rowcount == 1
    recovered = PlannerState(GraphSettings(proximity_radius=3.0, proximity_min_separation=15.0),
                             MessageStore.open(path))
    assert recovered.recover().bad == 1
    assert dangling(recovered.graph) == []  # consistent before any catch-up
    graph_snapshot, counts_snapshot = snapshots()
    for snapshot in (graph_snapshot, counts_snapshot):  # the catch-up the service does at start
        apply_items(snapshot.items(), recovered.items, unknown_is_bad=False)
    assert plan_answers(recovered) == undisturbed
    # and the store now holds the restored row again: a second restart needs no catch-up
    again = PlannerState(GraphSettings(proximity_radius=3.0, proximity_min_separation=15.0), MessageStore.open(path))
    assert again.recover().bad == 0 and plan_answers(again) == undisturbed


def test_write_order_carries_on_after_reopening(tmp_path):
    path = tmp_path / "s.sqlite"
    store = MessageStore(path)
    store.put("keyframe/1", KeyframeEvent(1, 1, 0.0, pose(0, 0), None, None, 0.0))
    store.put("poses", PosesEvent(1, [1], [pose(0, 0)]))
    store.close()
    reopened = MessageStore(path)
    reopened.put("keyframe/1", KeyframeEvent(1, 1, 0.0, pose(0, 1), None, None, 0.0))  # newest write: last
    assert [slot for slot, _ in reopened.items()] == ["poses", "keyframe/1"]
    assert len(reopened) == 2


def test_blobs_are_kept_apart_from_messages_and_replaced_per_slot(tmp_path):
    store = MessageStore(tmp_path / "s.sqlite")
    assert store.get_blob("features/0") is None
    store.put_blob("features/0", b"first")
    store.put_blob("features/0", bytearray(b"second"))
    assert store.get_blob("features/0") == b"second"
    assert store.items() == [] and len(store) == 0  # blobs are not replayed as messages
