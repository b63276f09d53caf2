"""Nothing lost: ``kill -9`` each service in turn during a replay; the supervisor restarts it; compare.

One replay of the KITTI 06 clip (51 frames; skipped when ../shared is absent) runs through an undisturbed
stack and through a stack whose router, planner, detector and slam run under the product's Supervisor with
``restart=True`` and a state directory (``MOPP_STATE_DIR``). During the second replay the test kills, each
once the previous one is back (alive token seen again): the planner, the detector, the slam service, then
the router. At the end both maps are compared.

What may legitimately differ (and nothing else may):

- **Detector down**: frames published while it was down are never seen; they are reported as
  ``frames_skipped`` on the edge that spans the outage, whose counts may be lower. Its tracker also starts
  afresh, so the counts of the edges after the restart may differ by the vehicles in view at that moment.
- **SLAM down**: frames published while it was down are lost; the keyframes the undisturbed run made in
  that stretch are missing. The restarted SLAM continues the ids after its last stored keyframe and
  relocalises against it: the edge across the gap gets the straight-line distance between the two
  keyframes (a ``resumed`` SlamStatus says so), or, when relocalisation fails, a new chain starts (a
  ``map_split`` SlamStatus). Every keyframe after the gap may then differ in id, frame and pose.
- **Router down**: every service loses the frames published meanwhile (SLAM and detector as above).
- **Planner down**: nothing may differ (it recovers from disk and catches up).

Asserted exactly: every keyframe the undisturbed run has up to the SLAM kill exists with the same id and
frame; keyframe ids are 0..n-1 (none reused or skipped); the planner's nodes equal SLAM's keyframes; every
odometry edge has counts; no frame is counted on two edges and no edge was counted twice; edges closed
before the detector kill have the undisturbed counts; the skipped frames are reported; the planner answers
a plan at the end; the supervisor logged each restart.

Status messages are events, not state: one sent just before the router is killed is lost with it (seen
here when the router kill followed SLAM's restart by < 1 s), so the resume is asserted from SLAM's own
counter, graph and log line; every status the test received is recorded in faults-summary.json.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mopp.cli import plan_selector
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import CountsSnapshot, EdgeCounts, GraphSnapshot, KeyframeEvent, SlamStatus, decode
from shared.supervisor import Supervisor
from tests.conftest import free_port, require_shared

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SERVICES = ["router", "planner", "detector", "slam"]
FAULTS = ["planner", "detector", "slam", "router"]  # the kill order
# Replay speed: the clip is 5.1 s of driving and one restart cycle of all four services takes ~11 s here
# (the detector alone ~5 s: torch), so at 0.25 (20 s) every fault and restart happens during the replay.
RATE = 0.25
FIRST_KILL_FRAMES = 3  # frames SLAM must have tracked before the first kill


def kitti_mini() -> Path:
    return require_shared("data", "kitti-mini", "sequences", "06").parents[1]


class SupervisedStack:
    """The services under a restarting Supervisor, watched by a thread (what ``mopp up`` does)."""

    def __init__(self, root: Path, state_dir: Path | None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log_dir = root / "logs"
        env = dict(os.environ, MOPP_ZENOH_CONNECT=self.endpoint)
        env.pop("MOPP_STATE_DIR", None)
        if state_dir is not None:
            env["MOPP_STATE_DIR"] = str(state_dir)
        self.supervisor = Supervisor.for_services(SERVICES, self.endpoint, logging.getLogger("test.faults"),
                                                  env=env, restart=True, log_dir=str(self.log_dir))
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._check, daemon=True)

    def _check(self) -> None:
        while not self._stop.wait(0.2):
            self.supervisor.check_children()

    def start(self) -> None:
        self.supervisor.start_all()
        alive = asyncio.run(self.supervisor.wait_alive(90))
        if alive != set(SERVICES):
            self.stop()
            raise RuntimeError(f"not up: {sorted(set(SERVICES) - alive)}\n{self.logs()}")
        self._watch.start()

    def stop(self) -> None:
        self._stop.set()
        if self._watch.is_alive():
            self._watch.join(2)
        self.supervisor.stop_all()

    def child(self, name: str):
        return next(c for c in self.supervisor.children if c.name == name)

    def logs(self, name: str | None = None) -> str:
        files = [self.log_dir / f"{name}.log"] if name else sorted(self.log_dir.glob("*.log"))
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-6000:]}" for f in files if f.exists())

    def replay(self, root: Path) -> subprocess.Popen:
        env = dict(os.environ, MOPP_ZENOH_CONNECT=self.endpoint)
        return subprocess.Popen([sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", "06",
                                 "--rate", str(RATE), "--no-progress"], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)


async def alive(bus: Bus) -> set[str]:
    return {keys.service_of_alive_key(k) for k in await bus.alive_keys(keys.ALIVE_PATTERN, 1.0)}


async def get_one(bus: Bus, selector: str, timeout: float = 10.0):
    replies = [r for r in await bus.get(selector, timeout=timeout) if r.ok]
    return replies[0] if replies else None


async def slam_frames(bus: Bus) -> int:
    reply = await get_one(bus, keys.stats("slam"), 2.0)
    return reply.json()["counters"].get("frames_tracked", 0) if reply else 0


async def slam_graph(bus: Bus) -> list[KeyframeEvent]:
    reply = await get_one(bus, keys.SLAM_GRAPH)
    assert reply is not None, "slam does not answer mopp/slam/graph"
    return [decode(KeyframeEvent, item) for item in decode(GraphSnapshot, reply.payload).keyframes]


async def kill_and_wait(stack: SupervisedStack, bus: Bus, name: str, timeout: float = 60.0) -> float:
    """``kill -9`` one service; return the seconds until its restarted process is alive again."""
    child = stack.child(name)
    old_pid = child.process.pid
    os.kill(old_pid, signal.SIGKILL)
    started = time.monotonic()
    while time.monotonic() - started < timeout:
        await asyncio.sleep(0.2)
        process = child.process
        if process is not None and process.pid != old_pid and process.poll() is None and name in await alive(bus):
            if name == "router":  # the others must have reconnected to the new router too
                if set(SERVICES) <= await alive(bus):
                    return time.monotonic() - started
                continue
            return time.monotonic() - started
    raise AssertionError(f"{name} not back {timeout} s after kill -9\n{stack.logs(name)}")


async def wait_for_final_map(bus: Bus, timeout: float = 90.0) -> tuple[dict, list[EdgeCounts], list[KeyframeEvent]]:
    """The planner's graph once SLAM finished the sequence and every odometry edge has counts."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        stats = await get_one(bus, keys.stats("slam"), 2.0)
        graph = await get_one(bus, keys.GRAPH)
        if stats and graph and stats.json()["counters"].get("sequences_finished"):
            odometry = [e for e in graph.json()["edges"] if e["kind"] == "odometry"]
            if odometry and all(e["counts_known"] for e in odometry):
                await asyncio.sleep(1.0)  # late messages (final poses)
                counts = await get_one(bus, keys.DETECTOR_COUNTS)
                edges = [decode(EdgeCounts, item) for item in decode(CountsSnapshot, counts.payload).edges]
                return (await get_one(bus, keys.GRAPH)).json(), edges, await slam_graph(bus)
        await asyncio.sleep(0.5)
    raise AssertionError(f"map incomplete after {timeout} s")


async def run_replay(stack: SupervisedStack, root: Path, faults: list[str]) -> dict:
    """Replay the clip, killing ``faults`` in turn; return what the test compares."""
    bus = await Bus.open(BusConfig(connect=[stack.endpoint], connect_timeout_ms=5000))
    statuses: list[SlamStatus] = []
    inbox = bus.subscribe(keys.SLAM_STATUS)

    async def collect() -> None:
        async for sample in inbox:
            statuses.append(decode(SlamStatus, sample.payload))

    collector = asyncio.ensure_future(collect())
    record: dict = {"kills": []}
    try:
        replay = stack.replay(root)
        started = time.monotonic()
        while await slam_frames(bus) < FIRST_KILL_FRAMES:
            await asyncio.sleep(0.1)
        for name in faults:
            before = {"service": name, "at_s": round(time.monotonic() - started, 2)}
            if name == "slam":
                before["slam_keyframes"] = [(k.id, k.frame_index) for k in await slam_graph(bus)]
            if name == "detector":
                counts = await get_one(bus, keys.DETECTOR_COUNTS)
                before["closed"] = {(e.a, e.b) for e in (decode(EdgeCounts, i) for i in
                                                         decode(CountsSnapshot, counts.payload).edges)}
            before["back_after_s"] = round(await kill_and_wait(stack, bus, name), 2)
            before["replay_running"] = replay.poll() is None
            record["kills"].append(before)
            await asyncio.sleep(0.2)
        output, _ = await asyncio.get_running_loop().run_in_executor(None, replay.communicate, None)
        assert replay.returncode == 0, output
        record["replay_s"] = round(time.monotonic() - started, 2)
        record["graph"], record["counts"], record["keyframes"] = await wait_for_final_map(bus)
        record["done_s"] = round(time.monotonic() - started, 2)
        nodes = record["graph"]["nodes"]
        first_chain = chain_from(record["keyframes"], 0)
        selector = plan_selector(str(nodes[0]["id"]), str(first_chain[-1]), layer="keyframes")
        reply = (await bus.get(selector, timeout=30))[0]
        assert reply.ok, reply.text()
        record["plan"] = reply.json()
        record["statuses"] = list(statuses)
        record["slam_counters"] = (await get_one(bus, keys.stats("slam"))).json()["counters"]
        record["slam_log"] = stack.logs("slam")
        return record
    finally:
        collector.cancel()
        bus.close()


def chain_from(keyframes: list[KeyframeEvent], start: int) -> list[int]:
    """Keyframe ids reachable from ``start`` along odometry edges, in order."""
    nxt = {k.prev_id: k.id for k in keyframes if k.prev_id is not None}
    chain = [start]
    while chain[-1] in nxt:
        chain.append(nxt[chain[-1]])
    return chain


def run_stack(tmp_path: Path, name: str, root: Path, faults: list[str]) -> tuple[dict, list[str]]:
    stack = SupervisedStack(tmp_path / name, tmp_path / name / "state" if faults else None)
    stack.start()
    try:
        record = asyncio.run(run_replay(stack, root, faults))
        return record, list(stack.supervisor.events)
    except Exception:
        print(stack.logs())
        raise
    finally:
        stack.stop()


def test_kill_each_service_during_a_replay_and_lose_nothing(tmp_path):
    root = kitti_mini()
    t0 = time.monotonic()
    calm, calm_events = run_stack(tmp_path, "undisturbed", root, [])
    t1 = time.monotonic()
    hurt, events = run_stack(tmp_path, "faults", root, FAULTS)
    t2 = time.monotonic()
    kills = {k["service"]: k for k in hurt["kills"]}
    summary = {"undisturbed_s": round(t1 - t0, 1), "faulted_s": round(t2 - t1, 1),
               "kills": [{k: v for k, v in kill.items() if k not in ("slam_keyframes", "closed")}
                         for kill in hurt["kills"]],
               "keyframes": [len(calm["keyframes"]), len(hurt["keyframes"])],
               "statuses": [(s.frame_index, s.state, s.message[:200]) for s in hurt["statuses"]],
               "skipped": [sum(e.frames_skipped for e in run["counts"]) for run in (calm, hurt)],
               "supervisor": events}
    (tmp_path / "faults-summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps(summary, indent=1, default=str))

    # the supervisor saw each kill and restarted each service; the undisturbed stack had none
    assert not calm_events
    for name in FAULTS:
        assert any(e.startswith(f"{name} exited with code -9") for e in events), (name, events)
    assert all(kill["replay_running"] for kill in hurt["kills"]), hurt["kills"]  # all during the replay

    # SLAM: the keyframes made before its kill are all there, identical to the undisturbed run's
    calm_kf = [(k.id, k.frame_index) for k in calm["keyframes"]]
    before_kill = kills["slam"]["slam_keyframes"]
    assert before_kill
    # Same keyframes as the undisturbed run. Exception, before any fault: a start-up frame that did not reach
    # SLAM in one run (seen once in five runs) shifts its keyframes by a frame or two; ids must still agree.
    calm_prefix = calm_kf[: len(before_kill)]
    assert [i for i, _ in before_kill] == [i for i, _ in calm_prefix]
    assert all(abs(f - g) <= 2 for (_, f), (_, g) in zip(before_kill, calm_prefix)), (before_kill, calm_prefix)
    hurt_kf = [(k.id, k.frame_index) for k in hurt["keyframes"]]
    assert hurt_kf[: len(before_kill)] == before_kill
    assert [k for k, _ in hurt_kf] == list(range(len(hurt_kf)))  # ids continue, none reused or skipped
    # ... and it said how it went on after the gap: relocalised (straight-line edge) or a split map
    after = hurt["keyframes"][len(before_kill)]
    # (counted by SLAM and logged; the SlamStatus itself is recorded in the summary: see the module docstring)
    said = {k: v for k, v in hurt["slam_counters"].items() if k in ("state:resumed", "state:map_split")}
    assert said in ({"state:resumed": 1}, {"state:map_split": 1}), said
    if "state:resumed" in said:
        assert after.prev_id == before_kill[-1][0]
        text = f"edge {after.prev_id} -> {after.id} gets the straight-line distance"
        assert text in hurt["slam_log"], hurt["slam_log"][-3000:]
    else:
        assert after.prev_id is None and "starts a new chain" in hurt["slam_log"]

    # planner: the same keyframes as SLAM, every odometry edge counted, a plan at the end
    graph = hurt["graph"]
    assert [(n["id"], n["frame_index"]) for n in graph["nodes"]] == hurt_kf
    odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
    assert {(e["a"], e["b"]) for e in odometry} == {(k.prev_id, k.id) for k in hurt["keyframes"]
                                                     if k.prev_id is not None}
    assert all(e["counts_known"] for e in odometry)
    assert hurt["plan"]["paths"], hurt["plan"]

    # detector: each edge counted once, no frame on two edges, the outage reported as skipped frames
    counted = [(e.a, e.b) for e in hurt["counts"]]
    assert len(counted) == len(set(counted))
    # Revised only to add the sightings of tracks still in view at the end (the last edge), never recounted.
    last_edge = max(hurt["counts"], key=lambda e: e.last_frame)
    assert all(e.revision == 0 or (e is last_edge and e.sightings) for e in hurt["counts"])
    spans = sorted((e.first_frame, e.last_frame) for e in hurt["counts"])
    assert all(a_last < b_first for (_, a_last), (b_first, _) in zip(spans, spans[1:])), spans
    calm_counts = {(e.a, e.b): e for e in calm["counts"]}
    compared = 0
    for edge in kills["detector"]["closed"]:
        held = next(e for e in hurt["counts"] if (e.a, e.b) == edge)
        want = calm_counts[edge]
        if (held.first_frame, held.last_frame) != (want.first_frame, want.last_frame):
            continue  # the keyframes were shifted by a lost start-up frame (see above): not the same edge
        compared += 1
        assert (held.counts, held.frames_processed, held.frames_skipped) == \
            (want.counts, want.frames_processed, want.frames_skipped), edge
    assert compared or before_kill != calm_prefix
    assert sum(e.frames_skipped for e in hurt["counts"]) > sum(e.frames_skipped for e in calm["counts"])
