"""Two vehicles, one fleet map, one planner on it: a plan between keyframes of two different vehicles.

Real processes on a real router: a SLAM in ``mopp/car1`` and one in ``mopp/car2``, each fed by its own replay
of the KITTI 06 mini clip (skipped when ../shared is absent), car1 frames 0-34 and car2 frames 14-50, so they
share 20 frames of street and car2 drives 16 frames further; the fleet service and an unmodified planner in
``mopp/fleet``. The fleet must find the shared street (place descriptors, verification by the owner's SLAM),
merge the two maps, and the planner must plan from car1's first keyframe to car2's last one, a street only car2
drove. The router is one here; the meshed routers are the mesh test's (docs/fleet.md).

The fleet starts only after both replays are done: it must catch up keyframes, loops, poses and place
descriptors (``<v>/slam/places``) from the vehicles' queryables. Then the test lies on the bus the way a
perceptual alias would: car2 "publishes" one more keyframe, 1 m past its last one, whose place descriptor is a
copy of car1's first keyframe's. Car1's real SLAM verifies that copy (its own features: hundreds of inliers),
so a wrong inter-vehicle loop of ~40 m enters through the real path; the robust back end must turn it off and
the merged map must not bend. A malformed and a non-finite descriptor are refused and counted too, and so is
a non-finite relative pose from a lying owner (a fake car3 whose verify answers carry NaN).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from mopp.testing import Stack
from shared.config import BusConfig
from shared.keyframe_id import label_of, labeled_id
from shared.keys import KeySpace
from shared.messages import (
    GraphSnapshot,
    KeyframeEvent,
    PlaceDescriptor,
    PlacesSnapshot,
    PosesEvent,
    VerifyReply,
    VerifyRequest,
    decode,
    pose_from_list,
    pose_to_list,
)
from tests.conftest import require_shared

pytestmark = [pytest.mark.integration]

FLEET, CAR1, CAR2, CAR3 = (KeySpace(f"mopp/{name}") for name in ("fleet", "car1", "car2", "car3"))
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


def summary_of(fleet: Stack) -> dict:
    replies = [r for r in fleet.get(FLEET.fleet_summary, timeout=3.0) if r.ok]
    return replies[0].json() if replies else {}


def merged_positions(fleet: Stack) -> dict[int, np.ndarray]:
    """The fleet's merged keyframe positions (its ``mopp/fleet/slam/graph``), by fleet id."""
    snapshot = decode(GraphSnapshot, next(r for r in fleet.get(FLEET.slam_graph) if r.ok).payload)
    poses = decode(PosesEvent, snapshot.poses)
    return {i: pose_from_list(p)[:3, 3] for i, p in zip(poses.ids, poses.poses)}


def car1_place(fleet: Stack, last: bool = False) -> PlaceDescriptor:
    """Car1's first (or last) keyframe's place descriptor, from its ``slam/places``."""
    snapshot = decode(PlacesSnapshot, next(r for r in fleet.get(CAR1.slam_places) if r.ok).payload)
    return (max if last else min)((decode(PlaceDescriptor, p) for p in snapshot.places), key=lambda p: p.keyframe)


def forge_alias(fleet: Stack) -> tuple[int, int]:
    """Car2's fake keyframe 1 m past its last one, with car1's first place: the fleet ids of the wrong pair."""
    first = car1_place(fleet)
    graph = decode(GraphSnapshot, next(r for r in fleet.get(CAR2.slam_graph) if r.ok).payload)
    last = max((decode(KeyframeEvent, k) for k in graph.keyframes), key=lambda k: k.id)
    pose = pose_from_list(last.pose)
    pose[:3, 3] += pose[:3, 2]  # 1 m along the camera's optical axis: odometry says "just past the last one"
    fake = last.id + 100
    event = KeyframeEvent(fake, last.frame_index + 1, last.timestamp + 0.1, pose_to_list(pose), last.id,
                          last.frame_index, 1.0, last.sequence)
    alias = PlaceDescriptor("car2", fake, last.frame_index + 1, first.words, first.n, first.keypoints,
                            first.descriptors)
    nan = PlaceDescriptor("car2", fake + 1, last.frame_index + 2, first.words, first.n,
                          np.full(2 * first.n, np.nan, np.float32).tobytes(), first.descriptors)

    async def send(bus) -> None:
        bus.put(CAR2.slam_keyframe, event.encode())
        await asyncio.sleep(0.3)
        for payload in (b"not a descriptor", nan.encode(), alias.encode()):
            bus.put(CAR2.slam_descriptor, payload)
        await asyncio.sleep(0.5)

    fleet.call(send)
    return labeled_id("a", first.keyframe), labeled_id("b", fake)


def lie_as_car3(session: zenoh.Session, fleet: Stack, place: PlaceDescriptor) -> int:
    """A fake vehicle car3 that holds a copy of ``place`` and answers every verify with a NaN pose; then car2
    "sees" that place too, so the fleet asks car3. Returns the fleet's relative_poses_refused afterwards."""
    def on_query(query) -> None:
        request = decode(VerifyRequest, query.payload.to_bytes())
        nan = VerifyReply(request.candidate, request.place().keyframe, True, "verified", 300, 280, [math.nan] * 12)
        query.reply(CAR3.slam_verify, nan.encode())  # encode() does not validate: the lie reaches the wire

    held = [session.declare_queryable(CAR3.slam_verify, on_query),
            session.liveliness().declare_token(CAR3.alive("slam"))]
    deadline, refused = time.monotonic() + 15, 0
    while "car3" not in summary_of(fleet).get("vehicles", {}) and time.monotonic() < deadline:
        time.sleep(0.3)
    copy = dataclasses.replace(place, vehicle="car3", keyframe=0)
    session.put(CAR3.slam_descriptor, copy.encode())
    time.sleep(0.5)
    session.put(CAR2.slam_descriptor, dataclasses.replace(place, vehicle="car2", keyframe=500).encode())
    while time.monotonic() < deadline:
        refused = summary_of(fleet)["refused"]["relative_poses_refused"]
        if refused:
            break
        time.sleep(0.3)
    for item in held:
        item.undeclare()
    return refused


def test_a_late_fleet_merges_two_vehicles_and_rejects_a_wrong_loop_injected_on_the_bus(endpoint, tmp_path):
    root = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    base = Stack(["router", "planner"], endpoint, tmp_path / "base", keys=FLEET,
                 extra_args={"router": ["--namespace", "mopp/fleet,mopp/car1,mopp/car2"]})
    fleet = Stack(["fleet"], endpoint, tmp_path / "fleet", keys=FLEET)
    cars = [Stack(["slam"], endpoint, tmp_path / keys.namespace.replace("/", "-"), keys=keys) for keys in (CAR1, CAR2)]
    replays: list[subprocess.Popen] = []
    base.start(timeout=120)
    # Stands for each vehicle's own receivers (detector, planner), there all along: SLAM never sees its
    # keyframes' listeners return, so it does not republish when the fleet comes; the fleet must ask.
    receivers = zenoh.open(BusConfig(connect=[endpoint]).to_zenoh())
    try:
        receivers.declare_subscriber("mopp/*/slam/keyframe", lambda sample: None)
        for car in cars:
            car.start(timeout=120)
        replays = [start_replay(root, endpoint, keys) for keys in (CAR1, CAR2)]
        for replay in replays:
            output, _ = replay.communicate(timeout=120)
            assert replay.returncode == 0, output
        fleet.start(timeout=120)  # after the vehicles: everything it merges comes from their queryables
        graph = merged_graph(fleet)
        ids = sorted(n["id"] for n in graph["nodes"])
        car1 = [i for i in ids if label_of(i) == "a"]
        car2 = [i for i in ids if label_of(i) == "b"]
        assert car1[0] == labeled_id("a", 0) and len(car2) >= 2
        cross = [e for e in graph["edges"] if label_of(e["a"]) != label_of(e["b"])]
        assert cross, "the merged map has no edge between the two vehicles' keyframes"
        reply = base.plan({"start": car1[0], "goal": car2[-1]})
        assert reply["paths"], reply
        nodes = reply["paths"][0]["nodes"]
        assert nodes[0] == car1[0] and nodes[-1] == car2[-1] and {label_of(n) for n in nodes} == {"a", "b"}
        assert not any("graph republished" in car.logs() for car in cars)  # so the places came by catch-up
        stats = fleet.stats("fleet")["counters"]
        assert stats.get("descriptors", 0) >= len(ids), stats  # every keyframe's place, caught up
        assert stats.get("inter_loops_accepted", 0) >= 3 and not stats.get("relative_poses_refused"), stats

        before = merged_positions(fleet)
        wrong = forge_alias(fleet)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and list(wrong) not in summary_of(fleet).get("inter_loops_rejected", []):
            time.sleep(0.5)
        summary = summary_of(fleet)
        assert list(wrong) in summary["inter_loops_rejected"], (summary, fleet.logs())
        after = merged_positions(fleet)
        assert wrong[1] in after  # the fake keyframe is in the map, its wrong loop is not
        moved = max(float(np.linalg.norm(after[i] - before[i])) for i in before)
        assert moved < 0.05, f"the wrong loop bent the merged map by {moved:.3f} m"
        alias_m = float(np.linalg.norm(after[wrong[1]] - after[wrong[0]]))
        assert alias_m > 5.0, f"the injected loop was not wrong enough to test anything ({alias_m:.1f} m)"
        rejected = sum(n for k, n in summary["rejected"].items() if k.endswith("car2/slam/descriptor"))
        assert rejected >= 2, summary  # the malformed and the non-finite descriptor, refused and counted
        assert lie_as_car3(receivers, fleet, car1_place(fleet, last=True)) >= 1, fleet.logs("fleet")
        moved = max(float(np.linalg.norm(merged_positions(fleet)[i] - before[i])) for i in before)
        assert moved < 0.05, f"the lying owner's loops bent the merged map by {moved:.3f} m"
        assert not any({e["a"], e["b"]} == set(wrong) for e in base.graph()["edges"]), "the planner got the wrong loop"
    finally:
        for replay in replays:
            if replay.poll() is None:
                replay.kill()
        fleet.stop()
        for car in cars:
            car.stop()
        receivers.close()
        base.stop()
