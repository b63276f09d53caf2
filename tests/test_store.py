"""Durable state: the SQLite message store and the planner's recovery from it."""

from __future__ import annotations

import sqlite3

from services.planner.state import PlannerState
from shared.messages import EdgeCounts, KeyframeEvent, LoopEvent, PosesEvent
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
