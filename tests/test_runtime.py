"""shared/runtime/ with a real Zenoh router in this process: what a ServiceSpec declares is what happens.

The router is a Zenoh session in router mode (as ``mopp router`` runs it), on a free port; the service and
the test each open a client session to it. Nothing here is a stand-in: messages cross the router.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sqlite3

import pytest
import zenoh

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.keys import KeySpace
from shared.messages import EdgeCounts, EndOfSequence, GraphSnapshot, KeyframeEvent, LoopEvent, StereoFrame
from shared.runtime import (
    CatchUp,
    EndOfStream,
    FrameRecord,
    Listen,
    Publish,
    ServiceContext,
    ServiceSpec,
    Stream,
    apply_items,
    execute,
    read_frame_journal,
    recover_store,
    run_service,
)
from shared.runtime.main import _service_main
from shared.store import MessageStore

POSE = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0]
LOG = logging.getLogger("test.runtime")


def keyframe(i: int) -> KeyframeEvent:
    return KeyframeEvent(i, 10 * i, float(i), POSE, i - 1 if i else None, 10 * (i - 1) if i else None,
                         1.0 if i else 0.0)


@pytest.fixture
def router(endpoint):
    """A real Zenoh router listening on ``endpoint`` for the length of one test."""
    session = zenoh.open(BusConfig(mode="router", connect=[], listen=[endpoint]).to_zenoh())
    yield endpoint
    session.close()


def client(endpoint: str) -> BusConfig:
    return BusConfig(connect=[endpoint], connect_timeout_ms=5000)


async def eventually(condition, timeout: float = 5.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not condition():
        assert asyncio.get_running_loop().time() < deadline, "condition not met in time"
        await asyncio.sleep(0.02)


# --- apply_items / recover_store: the one decode-and-count loop --------------------------------------


def test_apply_items_hands_over_good_items_and_counts_bad_ones():
    got = []
    table = {"keyframe": (KeyframeEvent, got.append)}
    items = [("keyframe/0", keyframe(0).encode()), ("keyframe/1", b"\x00garbage"),
             ("keyframe/2", LoopEvent(0, 1, POSE, 50, 1.0).encode()), ("loop/0/1", b"x")]
    done = apply_items(items, table)
    assert [k.id for k in got] == [0]
    assert (done.applied, done.bad) == (1, 3)  # garbage, another schema, an unknown kind
    assert "keyframe/1" in done.errors[0] and "unknown item 'loop/0/1'" in done.errors[-1]
    assert apply_items(items, table, unknown_is_bad=False).bad == 2  # a peer's snapshot: unknown kinds skipped


def test_recover_store_replays_in_write_order_and_skips_a_corrupt_row(tmp_path):
    store = MessageStore(tmp_path / "s.sqlite")
    for i in range(3):
        store.put(f"keyframe/{i}", keyframe(i))
    store.close()
    with sqlite3.connect(tmp_path / "s.sqlite") as db:
        db.execute("UPDATE items SET payload = x'c1' WHERE slot = 'keyframe/1'")
    got = []
    done = recover_store(MessageStore(tmp_path / "s.sqlite"), {"keyframe": (KeyframeEvent, got.append)})
    assert [k.id for k in got] == [0, 2] and (done.applied, done.bad) == (2, 1)
    assert recover_store(None, {}).applied == 0  # memory only: nothing to recover


# --- a ServiceSpec executed against a real router -------------------------------------------------------


def test_a_spec_is_executed_over_a_real_router(router):
    async def scenario() -> None:
        service_bus, peer = await Bus.open(client(router)), await Bus.open(client(router))
        ctx = ServiceContext("test", service_bus, argparse.Namespace(), LOG)
        got, frames = [], []

        def on_keyframe(msg: KeyframeEvent) -> None:
            if msg.id == 13:
                raise RuntimeError("a handler bug")
            got.append(msg.id)

        async def on_frame(frame: StereoFrame) -> None:
            frames.append(frame.index)

        # a peer's snapshot queryable: two good keyframes, one broken item
        snapshot = GraphSnapshot([keyframe(0).encode(), b"\x00", keyframe(1).encode()], [])
        peer.serve(keys.SLAM_GRAPH, lambda request: _reply(request, snapshot.encode()))
        # the router must know the queryable before the service asks at start (declarations take a moment)
        for _ in range(50):
            if await service_bus.get(keys.SLAM_GRAPH, timeout=1.0):
                break
            await asyncio.sleep(0.1)
        spec = ServiceSpec(
            listen=[Listen(keys.SLAM_KEYFRAME, KeyframeEvent, on_keyframe)],
            streams=[Stream(keys.CAMERA_STEREO, StereoFrame, on_frame, 4, "frames_dropped")],
            answers={"test/echo": lambda request: request.reply(b"pong")},
            catch_up=[CatchUp(keys.SLAM_GRAPH, GraphSnapshot, items={"keyframe": (KeyframeEvent, on_keyframe)},
                              peers=("slam",))],
            publishes={keys.DETECTOR_EDGE_PATTERN: Publish()},
            stats=lambda: {"held": len(got)})
        running = asyncio.ensure_future(execute(ctx, spec))
        await asyncio.wait_for(ctx.ready.wait(), 10)
        # catch-up at start: good items applied, the broken one counted
        assert got == [0, 1] and ctx.stats.counters["bad_items"] == 1

        inbox = peer.subscribe(keys.DETECTOR_EDGE_PATTERN)
        await asyncio.sleep(0.3)  # let the router learn the subscribers
        for message in (keyframe(2), keyframe(13), keyframe(3)):
            peer.put(keys.SLAM_KEYFRAME, message.encode())
        peer.put(keys.SLAM_KEYFRAME, b"not a message")
        peer.put(keys.CAMERA_STEREO, StereoFrame("s", 5, 0.5, 1, 1, b"\x01", b"\x02").encode())
        await eventually(lambda: got[-1:] == [3] and frames == [5] and ctx.stats.counters["rejected"] == 1)
        assert ctx.stats.counters["handler_errors"] == 1  # the bug was logged, the next message handled
        assert any("a handler bug" in e for e in ctx.stats.last_errors)

        # the Outbox: a key under a declared pattern goes out at its priority
        ctx.send(keys.detector_edge(2, 3), EdgeCounts(2, 3, {"car": 1}, "tracked", 10, 0))
        sample = await asyncio.wait_for(inbox.get(), 5)
        assert sample.key == keys.detector_edge(2, 3)

        [reply] = await peer.get("test/echo", timeout=5)
        assert reply.payload == b"pong"
        assert ctx.stats_snapshot()["held"] == len(got)

        # a returning peer triggers the catch-up again (its liveliness token appears)
        before = ctx.stats.counters["catch_ups"]
        token = peer.declare_alive(keys.alive("slam"))
        await eventually(lambda: ctx.stats.counters["catch_ups"] > before and ctx.stats.counters["bad_items"] == 2)
        token.undeclare()

        ctx.stop.set()
        await asyncio.wait_for(running, 5)
        service_bus.close()
        peer.close()

    asyncio.run(scenario())



def test_a_copy_left_behind_without_any_liveliness_change_is_caught_up_by_the_digest_check(router):
    """Keyframes lost on the way (a link that came back without a liveliness event, docs/mesh.md) while the peer
    stays alive throughout: no liveliness put ever comes, so only the digest check can notice. It must catch up
    once the copy stays short of the peer's previous digest, and not while the copy is level with it."""
    from shared.runtime.catch_up import answer_snapshot

    async def scenario() -> None:
        service_bus, peer = await Bus.open(client(router)), await Bus.open(client(router))
        ctx = ServiceContext("test", service_bus, argparse.Namespace(), LOG)
        held: set[int] = set()
        snapshot = GraphSnapshot([keyframe(i).encode() for i in range(2)], [])
        peer.serve(keys.SLAM_GRAPH, answer_snapshot(lambda: snapshot))
        for _ in range(50):  # the router knows the queryable before the service's first catch-up
            if await service_bus.get(keys.SLAM_GRAPH, timeout=1.0):
                break
            await asyncio.sleep(0.1)
        spec = ServiceSpec(catch_up=[CatchUp(keys.SLAM_GRAPH, GraphSnapshot, peers=("slam",), check_s=0.3,
                                             items={"keyframe": (KeyframeEvent, lambda k: held.add(k.id))},
                                             have=lambda: {"keyframe": len(held)})])
        running = asyncio.ensure_future(execute(ctx, spec))
        await asyncio.wait_for(ctx.ready.wait(), 10)
        assert held == {0, 1}
        await asyncio.sleep(1.0)  # level with the peer: three checks, no catch-up
        assert ctx.stats.counters["catch_ups_behind"] == 0
        # the peer goes on to 6 keyframes whose live messages were all lost: nothing but the check can tell
        snapshot.keyframes.extend(keyframe(i).encode() for i in range(2, 6))
        await eventually(lambda: held == set(range(6)), timeout=5.0)
        assert ctx.stats.counters["catch_ups_behind"] == 1
        assert ctx.stats.counters["catch_ups"] == 0  # no liveliness event had anything to do with it
        ctx.stop.set()
        await asyncio.wait_for(running, 5)
        service_bus.close()
        peer.close()

    asyncio.run(asyncio.wait_for(scenario(), 30))


def test_a_digest_check_runs_its_catch_up_when_behind(router):
    """The fleet's check: behind a vehicle's digest, it runs its own whole catch-up (graph, place pages, counts)
    instead of the one snapshot query; level with the peer, it runs nothing."""
    from shared.runtime.catch_up import DigestCheck, answer_snapshot

    async def scenario() -> None:
        service_bus, peer = await Bus.open(client(router)), await Bus.open(client(router))
        ctx = ServiceContext("test", service_bus, argparse.Namespace(), LOG)
        held: set[int] = set()
        snapshot = GraphSnapshot([keyframe(i).encode() for i in range(3)], [])
        peer.serve(keys.SLAM_GRAPH, answer_snapshot(lambda: snapshot))
        ran: list[int] = []

        async def whole_catch_up() -> None:
            ran.append(len(snapshot.keyframes))
            held.update(range(len(snapshot.keyframes)))

        check = DigestCheck(ctx, keys.SLAM_GRAPH, lambda: {"keyframe": len(held)}, whole_catch_up)
        for _ in range(50):  # the router knows the queryable
            if await check.digest() is not None:
                break
            await asyncio.sleep(0.1)
        held.update(range(3))
        assert not await check.once() and not await check.once()  # level: nothing to do
        snapshot.keyframes.extend(keyframe(i).encode() for i in range(3, 7))
        assert not await check.once()  # the peer's digest grew, but its items may still be in flight
        assert await check.once() and ran == [7] and held == set(range(7))
        assert ctx.stats.counters["catch_ups_behind"] == 1
        service_bus.close()
        peer.close()

    asyncio.run(asyncio.wait_for(scenario(), 30))


def test_drain_waits_for_the_frames_an_end_overtook_and_stops_once_the_stream_is_idle(router):
    async def scenario() -> None:
        service_bus, peer = await Bus.open(client(router)), await Bus.open(client(router))
        ctx = ServiceContext("test", service_bus, argparse.Namespace(), LOG)
        frames: list[int] = []

        async def slow_frame(frame: StereoFrame) -> None:  # a detector-speed handler: frames queue up
            await asyncio.sleep(0.15)
            frames.append(frame.index)

        spec = ServiceSpec(streams=[Stream(keys.CAMERA_STEREO, StereoFrame, slow_frame, 10, "frames_dropped")])
        running = asyncio.ensure_future(execute(ctx, spec))
        await asyncio.wait_for(ctx.ready.wait(), 10)
        await asyncio.sleep(0.3)  # let the router learn the subscriber
        for i in range(5):
            peer.put(keys.CAMERA_STEREO, StereoFrame("s", i, 0.1 * i, 1, 1, b"\x01", b"\x02").encode())
        await eventually(lambda: frames[:1] == [0])
        # the end came now: frames 1-4 are still queued or in the handler
        assert await ctx.drain(keys.CAMERA_STEREO, lambda: len(frames) == 5, quiet_s=0.5, max_s=10)
        assert frames == [0, 1, 2, 3, 4]
        # nothing more comes: it returns after the quiet time, not the maximum, and says the goal was not reached
        start = asyncio.get_running_loop().time()
        assert not await ctx.drain(keys.CAMERA_STEREO, lambda: len(frames) == 6, quiet_s=0.3, max_s=10)
        assert asyncio.get_running_loop().time() - start < 2.0
        # max_s counts from the last frame handled, not from the end: five queued frames of 0.15 s each take
        # longer than max_s together, and the drain still waits for all of them (a loaded machine's detector)
        for i in range(5, 11):
            peer.put(keys.CAMERA_STEREO, StereoFrame("s", i, 0.1 * i, 1, 1, b"\x01", b"\x02").encode())
        await eventually(lambda: 5 in frames)
        assert await ctx.drain(keys.CAMERA_STEREO, lambda: len(frames) == 11, quiet_s=0.5, max_s=0.6)
        assert frames == list(range(11))

        ctx.stop.set()
        await asyncio.wait_for(running, 5)
        service_bus.close()
        peer.close()

    asyncio.run(scenario())

def test_end_of_stream_drains_runs_once_and_waits_until_something_started(router):
    """The published end: finish after the frames it overtook, once, and never before anything started."""
    async def scenario() -> None:
        service_bus, peer = await Bus.open(client(router)), await Bus.open(client(router))
        ctx = ServiceContext("test", service_bus, argparse.Namespace(), LOG, keys=KeySpace("car7"))
        frames: list[int] = []
        finished: list[tuple[int, list[int]]] = []

        async def slow_frame(frame: StereoFrame) -> None:
            await asyncio.sleep(0.1)
            frames.append(frame.index)

        end = EndOfStream(lambda msg: finished.append((msg.last_index, list(frames))),
                          reached=lambda msg: bool(frames) and frames[-1] >= msg.last_index,
                          started=lambda: bool(frames), peers=("replay",))
        spec = ServiceSpec(streams=[Stream(ctx.keys.camera_stereo, StereoFrame, slow_frame, 10)], end=end)
        running = asyncio.ensure_future(execute(ctx, spec))
        await asyncio.wait_for(ctx.ready.wait(), 10)
        await asyncio.sleep(0.3)  # let the router learn the subscribers
        peer.put(ctx.keys.camera_end, EndOfSequence("s", 0, 0).encode())  # nothing tracked yet: not an end
        await asyncio.sleep(0.3)
        assert finished == []
        for i in range(4):
            peer.put(ctx.keys.camera_stereo, StereoFrame("s", i, 0.1 * i, 1, 1, b"\x01", b"\x02").encode())
        await eventually(lambda: frames[:1] == [0])
        peer.put(ctx.keys.camera_end, EndOfSequence("s", 4, 3).encode())  # overtakes frames 1-3
        await eventually(lambda: len(finished) == 1)
        assert finished == [(3, [0, 1, 2, 3])]
        peer.put(ctx.keys.camera_end, EndOfSequence("s", 4, 3).encode())  # a repeat (the asked-for end) is ignored
        await asyncio.sleep(0.3)
        assert len(finished) == 1 and ctx.stats.counters["missed_ends_finished"] == 0

        ctx.stop.set()
        await asyncio.wait_for(running, 5)
        service_bus.close()
        peer.close()

    asyncio.run(scenario())


def test_a_missed_end_is_asked_for_at_start_and_one_already_finished_is_not_redone(router):
    async def scenario() -> None:
        service_bus, source = await Bus.open(client(router)), await Bus.open(client(router))
        space = KeySpace("car8")
        end_message = EndOfSequence("s", 10, 9)
        source.serve(space.camera_end, lambda request: _reply(request, end_message.encode()))
        for _ in range(50):  # the router must know the queryable before the service asks at start
            if await service_bus.get(space.camera_end, timeout=1.0):
                break
            await asyncio.sleep(0.1)
        contexts, finished = [], []
        for state_says_finished in (False, True):
            ctx = ServiceContext("test", service_bus, argparse.Namespace(), LOG, keys=space)
            end = EndOfStream(lambda msg: finished.append(msg.last_index), finished=lambda f=state_says_finished: f)
            running = asyncio.ensure_future(execute(ctx, ServiceSpec(end=end)))
            await asyncio.wait_for(ctx.ready.wait(), 10)  # the catch-up runs before the service is ready
            contexts.append(ctx)
            ctx.stop.set()
            await asyncio.wait_for(running, 5)
            await ctx.close()
        assert finished == [9]  # the first finished the missed end; the second had it in its state already
        assert [c.stats.counters["missed_ends_finished"] for c in contexts] == [1, 0]
        service_bus.close()
        source.close()

    asyncio.run(scenario())


def test_a_service_lives_in_its_namespace_only(router):
    seen: dict = {}

    async def scenario() -> int:
        async def build(ctx: ServiceContext) -> ServiceSpec:
            async def main() -> int:
                bus = await Bus.open(client(router))
                try:
                    for _ in range(50):
                        seen["alive"] = await bus.alive_keys("*/alive/*", 0.5)
                        if KeySpace("car9").alive("probe") in seen["alive"]:
                            break
                    seen["stats"] = [r.json()["service"] for r in await bus.get("car9/stats/probe", timeout=5)]
                    seen["default"] = await bus.get(keys.stats("probe"), timeout=1)
                finally:
                    bus.close()
                return 0

            seen["keys"] = ctx.keys
            return ServiceSpec(main=main)

        return await _service_main("probe", build, argparse.Namespace(namespace="car9"), client(router), LOG)

    assert asyncio.run(scenario()) == 0
    assert seen["keys"] == KeySpace("car9")
    assert seen["alive"] == ["car9/alive/probe"] and seen["stats"] == ["probe"] and seen["default"] == []


def test_a_bad_namespace_is_one_line_and_exit_code_2(capsys):
    with pytest.raises(SystemExit) as stopped:
        run_service("probe", lambda ctx: ServiceSpec(), ["--namespace", "car*"])
    assert stopped.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert "namespace 'car*' is not a valid key prefix" in lines[-1] and "Traceback" not in "".join(lines)


async def _reply(request, payload: bytes) -> None:
    request.reply(payload)


def test_a_whole_service_declares_liveliness_answers_stats_and_exits_with_its_code(router):
    seen: dict = {}

    async def scenario() -> int:
        finished = asyncio.Event()

        async def build(ctx: ServiceContext) -> ServiceSpec:
            async def main() -> int:  # a finite service (the replay): its code is the process's
                await finished.wait()
                return 3

            ctx.stats.count("work", 2)
            stored = apply_items([("keyframe/0", b"bad")], {"keyframe": (KeyframeEvent, print)})
            return ServiceSpec(main=main, recovered=stored)

        async def observe() -> None:
            bus = await Bus.open(client(router))
            try:
                for _ in range(50):
                    seen["alive"] = await bus.alive_keys(keys.ALIVE_PATTERN, 0.5)
                    if keys.alive("probe") in seen["alive"]:
                        break
                [stats] = await bus.get(keys.stats("probe"), timeout=5)
                seen["stats"] = stats.json()
            finally:
                bus.close()
                finished.set()

        watcher = asyncio.ensure_future(observe())
        code = await _service_main("probe", build, argparse.Namespace(), client(router), LOG)
        await watcher
        return code

    assert asyncio.run(scenario()) == 3
    assert keys.alive("probe") in seen["alive"]
    counters = seen["stats"]["counters"]
    assert seen["stats"]["service"] == "probe"
    assert counters["work"] == 2 and counters["unreadable_stored_items"] == 1


def test_a_crashing_build_ends_the_service_with_code_1(router):
    def build(ctx: ServiceContext) -> ServiceSpec:
        raise ValueError("cannot build")

    assert asyncio.run(_service_main("broken", build, argparse.Namespace(), client(router), LOG)) == 1


def test_the_frame_record_keeps_runs_and_a_journal_that_outlives_the_process(tmp_path):
    journal = tmp_path / "slam.frames"
    record = FrameRecord(journal)
    for index in [0, 1, 2, 5, 6, 9, 3]:  # 3 out of order: the runs stay exact
        record.add("00", index)
    record.add("07", 4)
    assert record.intervals == {"00": [[0, 3], [5, 6], [9, 9]], "07": [[4, 4]]}
    # no close(): what a process killed with -9 leaves behind; a restarted process appends to it
    again = FrameRecord(journal)
    again.add("00", 12)
    with journal.open("a") as torn:
        torn.write("00 7")  # a last line cut short (of "00 71", say) is not a frame
    assert read_frame_journal(journal) == {"00": {0, 1, 2, 3, 5, 6, 9, 12}, "07": {4}}
    assert FrameRecord().intervals == {}  # without a state directory: in memory only
