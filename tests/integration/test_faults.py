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
before the detector kill have the undisturbed counts where both detectors processed the same frames of
them (a start-up frame is now and then lost to one of them; its frame record says so); the skipped
frames are reported; the planner answers a plan at the end; the supervisor logged each restart.

**At camera rate** (``test_kill_each_service_at_camera_rate_on_a_long_drive``, a long job outside the
suite's time budget: it runs with ``MOPP_LONG_JOBS=1`` or through bench/bench_faults_camera_rate.py, whose
last result is in bench/results/faults-camera-rate-*.md): the built-in ``long``
synthetic drive (640 frames, 64 s; rendered by ``mopp synth``, never skipped) at 1.0x, the planner, the
detector, SLAM and the router each killed once at a set share of the drive. "Provably unseen" comes from
each service's own frame record (``frames_seen`` and its journal, shared/runtime/frame_journal.py ``FrameRecord``), not
from timing; the summary (faults-camera-rate-summary.json, also printed) lists those frames per service
and run. Exact: SLAM's keyframes before the first frame one SLAM processed and the other did not; the
counts of every edge over whose frames (and the tracker's memory before them) both detectors processed
the same frames; each planner's map against what its SLAM and detector sent, and its plans against the
offline Pareto set of that map. The Pareto fronts over the keyframes both runs made alike agree (counts
exactly, distances within 5 %: the pose graph is optimised over other keyframes) unless an edge they
use carries other counts. Not trivial: each kill happened during the replay, was restarted and cost
frames; the map has >= 60 keyframes, >= 20 of them compared exactly, and >= 10 edges compared.

Neither run may lose frames to load: the replay waits while SLAM or the detector has 4 frames queued
(``--max-queued``; a killed one is not waited for), so what one run saw and the other did not comes from the
faults alone; and the KITTI clip's rate is divided by (1 + the machine's slowness) / 2
(``mopp.testing.slowness``), so the four kills and restarts, each slower on a loaded machine, still fall
inside the replay.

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
from dataclasses import dataclass
from pathlib import Path

import pytest

from mopp.supervisor import Supervisor
from mopp.testing import slowness
from services.planner.map.graph import cost_graph_from_json
from services.planner.search.pareto import pareto_paths
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import CountsSnapshot, EdgeCounts, GraphSnapshot, KeyframeEvent, SlamStatus, decode
from shared.plan import plan_selector
from shared.runtime import read_frame_journal, to_intervals
from tests.conftest import free_port, require_shared

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SERVICES = ["router", "planner", "detector", "slam"]
FAULTS = ["planner", "detector", "slam", "router"]  # the kill order
# Replay speed: the clip is 5.1 s of driving and one restart cycle of all four services takes ~11 s here
# (the detector alone ~5 s: torch), so at 0.25 (20 s) every fault and restart happens during the replay.
RATE = 0.25
FIRST_KILL_FRAMES = 3  # frames SLAM must have tracked before the first kill


@dataclass(frozen=True)
class Clip:
    """What is replayed and when the faults come: ``kill_at`` maps each service to the frames the replay
    must have sent before it is killed; without it each is killed as soon as the previous one is back."""

    root: Path
    sequence: str
    rate: float
    kill_at: dict[str, int] | None = None
    max_queued: int = 4  # the replay waits for SLAM and the detector (--max-queued): load drops no frame

    @property
    def frames(self) -> int:
        return len((self.root / "sequences" / self.sequence / "times.txt").read_text().split())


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

    def replay(self, clip: Clip) -> subprocess.Popen:
        env = dict(os.environ, MOPP_ZENOH_CONNECT=self.endpoint)
        return subprocess.Popen([sys.executable, "-m", "services.replay", "--kitti", str(clip.root), "--sequence",
                                 clip.sequence, "--rate", str(clip.rate), "--no-progress",
                                 "--max-queued", str(clip.max_queued)], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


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


async def frames_sent(bus: Bus) -> int:
    reply = await get_one(bus, keys.stats("replay"), 2.0)
    return reply.json()["counters"].get("frames_sent", 0) if reply else 0


async def wait_before_kill(bus: Bus, clip: Clip, name: str, first: bool) -> None:
    if clip.kill_at is not None:
        while await frames_sent(bus) < clip.kill_at[name]:
            await asyncio.sleep(0.1)
    elif first:
        while await slam_frames(bus) < FIRST_KILL_FRAMES:
            await asyncio.sleep(0.1)


async def frames_seen_now(bus: Bus, name: str, sequence: str) -> set[int]:
    """The frames the running ``name`` process has processed (its stats' ``frames_seen``)."""
    reply = await get_one(bus, keys.stats(name))
    runs = reply.json().get("frames_seen", {}).get(sequence, []) if reply else []
    return {i for a, b in runs for i in range(a, b + 1)}


async def run_replay(stack: SupervisedStack, clip: Clip, faults: list[str]) -> dict:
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
        replay = stack.replay(clip)
        started = time.monotonic()
        for number, name in enumerate(faults):
            await wait_before_kill(bus, clip, name, number == 0)
            before = {"service": name, "at_s": round(time.monotonic() - started, 2),
                      "frames_sent": await frames_sent(bus)}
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
        record["replay_done"] = next((line.split(" replay done ", 1)[1] for line in output.splitlines()
                                      if " replay done " in line), "")  # frames, skipped, held_back (pacing)
        record["graph"], record["counts"], record["keyframes"] = await wait_for_final_map(bus)
        record["done_s"] = round(time.monotonic() - started, 2)
        nodes = record["graph"]["nodes"]
        first_chain = chain_from(record["keyframes"], 0)
        selector = plan_selector(keys.PLAN, {"start": nodes[0]["id"], "goal": first_chain[-1], "layer": "keyframes"})
        reply = (await bus.get(selector, timeout=30))[0]
        assert reply.ok, reply.text()
        record["plan"] = reply.json()
        if clip.kill_at is not None:  # plans from the first keyframe to every third one, to compare the runs
            record["plans"] = {}
            for goal in first_chain[3::3]:
                request = {"start": nodes[0]["id"], "goal": goal, "layer": "keyframes"}
                answer = (await bus.get(plan_selector(keys.PLAN, request), timeout=30))[0]
                assert answer.ok, answer.text()
                record["plans"][goal] = answer.json()
        record["statuses"] = list(statuses)
        record["slam_counters"] = (await get_one(bus, keys.stats("slam"))).json()["counters"]
        record["slam_log"] = stack.logs("slam")
        record["seen_now"] = {name: await frames_seen_now(bus, name, clip.sequence) for name in ("slam", "detector")}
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


def run_stack(tmp_path: Path, name: str, clip: Clip, faults: list[str]) -> tuple[dict, list[str]]:
    state_dir = tmp_path / name / "state" if faults else None
    stack = SupervisedStack(tmp_path / name, state_dir)
    stack.start()
    try:
        record = asyncio.run(run_replay(stack, clip, faults))
        # What each service processed over all its processes: the journals under the state directory
        # survive kill -9 (shared/runtime/frame_journal.py FrameRecord); without one, the one process's own stats.
        record["seen"] = {service: (read_frame_journal(state_dir / f"{service}.frames").get(clip.sequence, set())
                                    if state_dir else record["seen_now"][service]) for service in ("slam", "detector")}
        return record, list(stack.supervisor.events)
    except Exception:
        print(stack.logs())
        raise
    finally:
        stack.stop()


def test_kill_each_service_during_a_replay_and_lose_nothing(tmp_path):
    # Slower on a loaded machine: the four kills and restarts must all fall inside the replay. Measured, the
    # cycle of all four took ~11 s quiet, ~22 s at load 7 (where the 20 s replay ended first) and 37 s at load
    # 14 (slowness 7): it grows about half as fast as the slowness, so the rate is divided by (1 + slowness) / 2.
    clip = Clip(kitti_mini(), "06", RATE / ((1 + slowness()) / 2))
    t0 = time.monotonic()
    calm, calm_events = run_stack(tmp_path, "undisturbed", clip, [])
    t1 = time.monotonic()
    hurt, events = run_stack(tmp_path, "faults", clip, FAULTS)
    t2 = time.monotonic()
    kills = {k["service"]: k for k in hurt["kills"]}
    summary = {"undisturbed_s": round(t1 - t0, 1), "faulted_s": round(t2 - t1, 1), "rate": clip.rate,
               "replays": [calm["replay_done"], hurt["replay_done"]],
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
    compared = unseen_memory = 0
    for edge in kills["detector"]["closed"]:
        held = next(e for e in hurt["counts"] if (e.a, e.b) == edge)
        want = calm_counts[edge]
        if (held.first_frame, held.last_frame) != (want.first_frame, want.last_frame):
            continue  # the keyframes were shifted by a lost start-up frame (see above): not the same edge
        # A count depends on the edge's frames and on the tracker's memory before them (a car first seen on an
        # earlier edge is counted where it becomes countable), so both detectors must have processed every
        # frame up to the edge's last; one that dropped an earlier frame (its frame record says so) is unseen.
        memory = set(range(0, held.last_frame + 1))
        if memory & hurt["seen"]["detector"] != memory & calm["seen"]["detector"]:
            unseen_memory += 1
            continue
        compared += 1
        assert (held.counts, held.frames_processed, held.frames_skipped) == \
            (want.counts, want.frames_processed, want.frames_skipped), edge
    lost_at_start = {0} - (calm["seen"]["detector"] & hurt["seen"]["detector"])
    assert compared or before_kill != calm_prefix or lost_at_start or unseen_memory, kills["detector"]["closed"]
    assert sum(e.frames_skipped for e in hurt["counts"]) > sum(e.frames_skipped for e in calm["counts"])


# --- the same at camera rate, on the long synthetic drive -----------------------------------------------------

# Frames the replay has sent before each kill, as shares of the 640-frame drive (64 s at 1.0x). SLAM and the
# router come late: every keyframe after SLAM's first lost frame may differ, so the early part carries the
# exact comparison; the detector comes back (~5-10 s: torch) long before SLAM is killed.
LONG_KILL_AT = {"planner": 0.10, "detector": 0.20, "slam": 0.55, "router": 0.75}
TRACKER_MEMORY = 30  # frames: a detector edge is compared only if both runs saw the same frames this far back
DISTANCE_TOLERANCE = 0.05  # relative: edge lengths come from a pose graph optimised over different keyframes
MIN_EXACT_KEYFRAMES = 20
MIN_EXACT_EDGES = 10
MIN_EQUAL_PLANS = 5  # fronts equal although other goals' fronts cross the detector's outage


@pytest.fixture(scope="module")
def long_drive(tmp_path_factory) -> Path:
    from mopp.synth import cli as synth_cli

    cache = Path(os.environ.get("MOPP_CACHE", tmp_path_factory.mktemp("synth")))
    root = cache / "synth-test-long"
    assert synth_cli.main(["--out", str(root), "--sequence", "00", "--seed", "0", "--route", "long", "--quiet"]) == 0
    return root


def runs_of(frames: set[int]) -> list[str]:
    """``{3, 4, 5, 9}`` as ``["3-5", "9"]``: the unseen frames, as the summary lists them."""
    return [f"{a}-{b}" if b > a else str(a) for a, b in to_intervals(sorted(frames))]


def first_difference(a: set[int], b: set[int], end: int) -> int:
    """The first frame one run's service processed and the other's did not (``end`` if none)."""
    return min(a ^ b, default=end)


def compare_keyframes(calm: dict, hurt: dict, exact_before: int) -> list[tuple[int, int, int | None]]:
    """SLAM's keyframes made before ``exact_before`` are identical in both runs (id, frame, predecessor)."""
    def made_before(run: dict) -> list[tuple[int, int, int | None]]:
        return [(k.id, k.frame_index, k.prev_id) for k in run["keyframes"] if k.frame_index < exact_before]

    assert made_before(hurt) == made_before(calm)
    return made_before(calm)


def edge_window(edge: EdgeCounts) -> range:
    return range(max(0, edge.first_frame - TRACKER_MEMORY), edge.last_frame + 1)


def compare_counts(calm: dict, hurt: dict) -> tuple[list[tuple[int, int]], list[dict]]:
    """Edge counts equal wherever both detectors processed the same frames over the edge and the tracker's
    memory before it; returns the spans compared and, for each other edge, why it was not."""
    calm_by_span = {(e.first_frame, e.last_frame): e for e in calm["counts"]}
    compared, not_compared = [], []
    for edge in hurt["counts"]:
        span = (edge.first_frame, edge.last_frame)
        want = calm_by_span.get(span)
        window = set(edge_window(edge))
        if want is None:
            not_compared.append({"span": span, "why": "no edge over the same frames in the undisturbed run"})
            continue
        unseen = {"undisturbed": runs_of(window - calm["seen"]["detector"]),
                  "faulted": runs_of(window - hurt["seen"]["detector"])}
        if (window & calm["seen"]["detector"]) != (window & hurt["seen"]["detector"]):
            not_compared.append({"span": span, "why": "frames unseen by one detector", "unseen": unseen})
            continue
        assert (edge.counts, edge.frames_processed, edge.frames_skipped) == \
            (want.counts, want.frames_processed, want.frames_skipped), (span, unseen)
        compared.append(span)
    return compared, not_compared


def assert_planner_holds_what_slam_and_the_detector_sent(run: dict) -> None:
    """Exact, in each run: the planner's map is SLAM's keyframes with the detector's counts on every edge."""
    graph = run["graph"]
    assert [(n["id"], n["frame_index"]) for n in graph["nodes"]] == [(k.id, k.frame_index) for k in run["keyframes"]]
    counts = {(e.a, e.b): e.counts for e in run["counts"]}
    odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
    chain = {(k.prev_id, k.id) for k in run["keyframes"] if k.prev_id is not None}
    assert {(e["a"], e["b"]) for e in odometry} == chain
    for e in odometry:
        assert e["counts_known"], e
        assert {c: e["costs"][c] for c in counts[(e["a"], e["b"])]} == counts[(e["a"], e["b"])], e


def assert_plans_match_offline(run: dict) -> None:
    """Exact, in each run: every plan the (restarted) planner answered is the offline Pareto set of its map."""
    for goal, plan in run["plans"].items():
        offline = pareto_paths(cost_graph_from_json(run["graph"], plan["objectives"]), run["graph"]["nodes"][0]["id"],
                               goal)
        assert [tuple(p["cost"]) for p in plan["paths"]] == [p.cost for p in offline.paths], goal


def map_before(graph: dict, frame_limit: int) -> dict:
    """The part of the map made of keyframes before ``frame_limit`` (where both runs have the same keyframes),
    without proximity edges: the planner adds those from the optimised positions, and the pose graph is
    optimised over other keyframes after the SLAM gap (one such edge from the start changes every front)."""
    nodes = [n for n in graph["nodes"] if n["frame_index"] < frame_limit]
    ids = {n["id"] for n in nodes}
    return {"nodes": nodes, "edges": [e for e in graph["edges"] if e["a"] in ids and e["b"] in ids
                                      and e["kind"] != "proximity"]}


def covers(front: list[tuple[float, ...]], other: list[tuple[float, ...]]) -> bool:
    """Each point of ``other`` is matched or beaten by one of ``front``: counts no higher, distance no longer
    than DISTANCE_TOLERANCE more (an epsilon-Pareto cover: distances differ by the pose-graph optimisation)."""
    return all(any(all(a <= b for a, b in zip(q[1:], p[1:])) and q[0] <= p[0] * (1 + DISTANCE_TOLERANCE)
                   for q in front) for p in other)


def compare_plans(calm: dict, hurt: dict, exact_before: int, goals: list[int]) -> dict:
    """Pareto fronts from the first keyframe to each goal over the part of the map both runs made alike:
    equal (counts exactly, distances within the tolerance, each front covering the other) unless one of
    the edges it uses carries other counts in the two runs (frames one detector did not see) or exists in
    one run only (a loop accepted in one run only)."""
    calm_map, hurt_map = map_before(calm["graph"], exact_before), map_before(hurt["graph"], exact_before)
    counts_of = {run: {(e["a"], e["b"], e["kind"]): {k: v for k, v in e["costs"].items() if k != "distance"}
                       for e in graph["edges"]} for run, graph in (("calm", calm_map), ("hurt", hurt_map))}
    calm_edges, hurt_edges = counts_of["calm"], counts_of["hurt"]
    assert {e for e in calm_edges if e[2] == "odometry"} == {e for e in hurt_edges if e[2] == "odometry"}
    # other counts, or an edge of one run only
    differing = {edge for edge in set(calm_edges) | set(hurt_edges) if calm_edges.get(edge) != hurt_edges.get(edge)}
    names = calm["plan"]["objectives"]
    assert names[0] == "distance"
    result = {"equal": 0, "differing_where_edges_differ": []}
    for goal in goals:
        fronts = [pareto_paths(cost_graph_from_json(graph, names), graph["nodes"][0]["id"], goal).paths
                  for graph in (calm_map, hurt_map)]
        costs = [[p.cost for p in front] for front in fronts]
        if covers(costs[0], costs[1]) and covers(costs[1], costs[0]):
            result["equal"] += 1
            continue
        used = {frozenset(step) for front in fronts for p in front for step in zip(p.nodes, p.nodes[1:])}
        # (an edge one front would take if it existed in its run too is "used" by the other front)
        uses_differing = [edge for edge in differing if frozenset(edge[:2]) in used]
        assert uses_differing, (goal, costs)  # the fronts differ although every edge they use agrees
        result["differing_where_edges_differ"].append({"goal": goal, "edges": sorted(uses_differing)})
    return result


LONG_JOBS = "MOPP_LONG_JOBS"  # =1: run the camera-rate job too (bench/bench_faults_camera_rate.py sets it)


@pytest.mark.skipif(os.environ.get(LONG_JOBS) != "1",
                    reason=f"a long job (2 x 64 s of camera and 8 restarts, ~5 min): {LONG_JOBS}=1, or run "
                           "bench/bench_faults_camera_rate.py, which records its result in bench/results/")
def test_kill_each_service_at_camera_rate_on_a_long_drive(tmp_path, long_drive):
    """At 1.0x on the 64 s synthetic drive, kill -9 each part once; equal to an undisturbed run except the
    frames each service provably did not process (its own frame record), which the summary lists."""
    frames = Clip(long_drive, "00", 1.0).frames
    assert frames >= 600  # at least a minute of camera at 10 Hz
    clip = Clip(long_drive, "00", 1.0, {name: int(share * frames) for name, share in LONG_KILL_AT.items()})
    t0 = time.monotonic()
    calm, calm_events = run_stack(tmp_path, "undisturbed", clip, [])
    t1 = time.monotonic()
    hurt, events = run_stack(tmp_path, "faults", clip, list(LONG_KILL_AT))
    t2 = time.monotonic()
    everything = set(range(frames))
    unseen = {run: {service: runs_of(everything - record["seen"][service]) for service in ("slam", "detector")}
              for run, record in (("undisturbed", calm), ("faulted", hurt))}
    exact_before = first_difference(calm["seen"]["slam"], hurt["seen"]["slam"], frames)
    summary = {"undisturbed_s": round(t1 - t0, 1), "faulted_s": round(t2 - t1, 1), "frames": frames,
               "load": round(os.getloadavg()[0], 1), "replays": [calm["replay_done"], hurt["replay_done"]],
               "kills": [{k: v for k, v in kill.items() if k not in ("slam_keyframes", "closed")}
                         for kill in hurt["kills"]],
               "unseen": unseen, "slam_identical_before_frame": exact_before,
               "keyframes": [len(calm["keyframes"]), len(hurt["keyframes"])], "supervisor": events}
    try:
        # the faults happened: each part killed once during the replay, restarted, back; none in the calm run
        assert not calm_events
        for name in LONG_KILL_AT:
            assert sum(e.startswith(f"{name} exited with code -9") for e in events) == 1, (name, events)
        assert all(kill["replay_running"] for kill in hurt["kills"]), hurt["kills"]
        assert [k["service"] for k in hurt["kills"]] == list(LONG_KILL_AT)
        # ... and cost frames: SLAM and the detector each missed frames after their kill (their own records)
        for service in ("slam", "detector"):
            killed_at = clip.kill_at[service]
            assert any(i >= killed_at for i in everything - hurt["seen"][service]), (service, unseen)

        # a real map: many keyframes, loops closed, a plan at the end
        assert len(calm["keyframes"]) >= 60 and len(hurt["keyframes"]) >= 60
        assert hurt["plan"]["paths"] and calm["plan"]["paths"]

        # exact: the planner of each run holds what its SLAM and detector sent (the planner kill lost nothing)
        for run in (calm, hurt):
            assert_planner_holds_what_slam_and_the_detector_sent(run)

        # exact: SLAM's keyframes are identical up to the first frame one SLAM processed and the other did not
        same = compare_keyframes(calm, hurt, exact_before)
        summary["keyframes_identical"] = len(same)
        assert len(same) >= MIN_EXACT_KEYFRAMES, (exact_before, unseen)
        hurt_ids = [k.id for k in hurt["keyframes"]]
        assert hurt_ids == list(range(len(hurt_ids)))  # after the gap the ids go on, none reused or skipped

        # exact: the counts of every edge both detectors saw alike (frames and the tracker's memory before)
        compared, not_compared = compare_counts(calm, hurt)
        summary["edges_compared"], summary["edges_not_compared"] = len(compared), not_compared
        assert len(compared) >= MIN_EXACT_EDGES, not_compared
        for run in (calm, hurt):  # each detector's books agree with its frame record
            for e in run["counts"]:
                processed = len(set(range(e.first_frame, e.last_frame + 1)) & run["seen"]["detector"])
                assert e.frames_processed <= processed and e.frames_processed + e.frames_skipped == \
                    e.last_frame - e.first_frame + 1, e
        for e in calm["counts"]:  # one process: exactly its record
            assert e.frames_processed == len(set(range(e.first_frame, e.last_frame + 1)) & calm["seen"]["detector"])

        # plans: the planners answered exactly their maps' Pareto sets; across the runs the fronts agree
        # over the keyframes both made alike, except where an edge's counts differ (unseen frames)
        for run in (calm, hurt):
            assert_plans_match_offline(run)
        goals = [k.id for k in calm["keyframes"] if 0 < k.frame_index < exact_before]
        summary["plans"] = compare_plans(calm, hurt, exact_before, goals)
        assert summary["plans"]["equal"] >= MIN_EQUAL_PLANS, summary["plans"]
    finally:
        text = json.dumps(summary, indent=1, default=str)
        (tmp_path / "faults-camera-rate-summary.json").write_text(text)
        if os.environ.get("MOPP_FAULTS_SUMMARY"):  # where the bench job reads it
            Path(os.environ["MOPP_FAULTS_SUMMARY"]).write_text(text)
        print(text)
