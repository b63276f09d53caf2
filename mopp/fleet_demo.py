"""``mopp demo --vehicles N``: one synthetic town, N overlapping drives, one merged map, a plan across them.

1. renders (or reuses) the synthetic town's drive, as ``mopp demo`` does (``--seed``, ``--poses``);
2. splits it into N consecutive parts that overlap by ``--overlap`` frames (:func:`split_drive`), so each
   vehicle shares a street with the next; the drive's own revisits add more shared streets;
3. starts a router serving every namespace, the fleet service and a planner in ``mopp/fleet``, and per vehicle
   ``car1``..``carN`` a SLAM and a detector in ``mopp/<car>``;
4. replays the N parts at the same time, each on its vehicle's namespace, at ``--rate`` (docs/fleet.md says
   which rate two cores hold);
5. prints the merged map against the truth (one rigid alignment for the whole merged map, so a vehicle put in
   the wrong place shows), the landmarks against the town's vehicles, and a plan from the first vehicle's
   first keyframe to the last vehicle's last one: streets only the other one drove. Writes pictures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mopp.cli import format_plan_table
from mopp.client import PlanError, PlannerClient
from mopp.supervisor import StartupError, Supervisor
from shared.bus import Bus
from shared.config import BusConfig
from shared.keyframe_id import format_id, label_of, split_id
from shared.keys import KeySpace, fleet_namespace, vehicle_namespace
from shared.log import fields

FLEET_RATE = 0.3  # the replay rate 3 drives hold on 2 shared cores (docs/fleet.md, measured)
FRAME_STRIDE = 10_000_000  # services/fleet/republish.py: a vehicle's frames in the merged map


def split_drive(frames: int, n: int, overlap: int) -> list[tuple[int, int]]:
    """N consecutive ``[start, end)`` frame ranges covering ``frames``, each overlapping the next.

    >>> split_drive(300, 3, 20)
    [(0, 120), (80, 220), (180, 300)]
    """
    if n < 1 or frames < n:
        raise ValueError(f"cannot split {frames} frames into {n} drives")
    edges = [round(k * frames / n) for k in range(n + 1)]
    return [(max(0, edges[k] - overlap), min(frames, edges[k + 1] + overlap)) for k in range(n)]


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago (the OS picked it)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def vehicle_names(n: int) -> list[str]:
    return [f"car{k + 1}" for k in range(n)]


def fleet_supervisors(n: int, endpoint: str, out: Path, log, classes: str) -> list[Supervisor]:
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    names = vehicle_names(n)
    every = ",".join([fleet_namespace(), *(vehicle_namespace(v) for v in names)])
    fleet = Supervisor.for_services(["router", "planner", "fleet"], endpoint, log, env=env, restart=False,
                                    log_dir=str(out / "logs" / "fleet"), keys=KeySpace(fleet_namespace()),
                                    extra_args={"router": ["--namespace", every],
                                                # named in order, so that car1 is label a, car2 b, ...
                                                "fleet": ["--vehicles", ",".join(names)]})
    cars = [Supervisor.for_services(["detector", "slam"], endpoint, log, env=env, restart=False,
                                    log_dir=str(out / "logs" / name), keys=KeySpace(vehicle_namespace(name)),
                                    extra_args={"detector": ["--classes", classes]}) for name in names]
    return [fleet, *cars]


@dataclass
class FleetRun:
    """What one fleet run left: the fleet planner's map, the fleet's summary and counters, each SLAM's."""

    graph: dict
    summary: dict
    fleet_stats: dict
    slam_stats: dict[str, dict]
    endpoint: str


async def fleet_run(root: Path, sequence: str, parts: list[tuple[int, int]], rate: float, out: Path, log,
                    classes: str = "car,truck", timeout: float = 600.0,
                    timings: dict[str, float] | None = None,
                    then: Callable[[Bus, FleetRun], Awaitable[None]] | None = None) -> FleetRun:
    """Start the fleet and one stack per part, replay the parts at once, wait for the merged map (then run
    ``then`` on the live stack)."""
    timings = {} if timings is None else timings
    endpoint = free_endpoint()
    n = len(parts)
    supervisors = fleet_supervisors(n, endpoint, out, log, classes)
    t0 = time.perf_counter()
    for supervisor in supervisors:
        supervisor.start_all()
    try:
        for supervisor in supervisors:
            await supervisor.wait_alive(180.0)
        timings["services_up_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
        replays = [subprocess.Popen([sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence",
                                     sequence, "--start", str(a), "--end", str(b), "--rate", str(rate),
                                     "--namespace", vehicle_namespace(name), "--no-progress", "--connect", endpoint],
                                    env=env) for name, (a, b) in zip(vehicle_names(n), parts)]
        codes = await asyncio.gather(*(asyncio.to_thread(r.wait) for r in replays))
        if any(codes):
            raise StartupError(f"a replay failed (exit codes {codes})")
        timings["replay_s"] = time.perf_counter() - t1
        bus = await Bus.open(BusConfig(connect=[endpoint]))
        try:
            t2 = time.perf_counter()
            graph, summary = await wait_for_merged_map(bus, n, log, timeout)
            timings["merged_after_replay_s"] = time.perf_counter() - t2
            fleet_stats = (await PlannerClient(bus, KeySpace(fleet_namespace())).stats("fleet", timeout_s=5.0))
            slam_stats = {}
            for name in vehicle_names(n):
                got = (await PlannerClient(bus, KeySpace(vehicle_namespace(name))).stats("slam", timeout_s=5.0))
                slam_stats[name] = got["slam"].to_json() if "slam" in got else {}
            run = FleetRun(graph, summary, fleet_stats["fleet"].to_json() if "fleet" in fleet_stats else {},
                           slam_stats, endpoint)
            if then is not None:
                await then(bus, run)
            return run
        finally:
            bus.close()
    finally:
        for supervisor in reversed(supervisors):
            supervisor.stop_all()


async def run_fleet_demo(root: Path, sequence: str, frames: int, args: argparse.Namespace, out: Path, log,
                         timings: dict[str, float]) -> int:
    n = args.vehicles
    parts = split_drive(frames, n, args.overlap)
    rate = args.rate if args.rate is not None else FLEET_RATE
    print(f"{n} vehicles, frames {parts}, replay rate {rate}")
    plans: dict[str, dict] = {}

    async def plan_across(bus: Bus, run: FleetRun) -> None:
        start, goal = cross_query(run.graph)
        try:
            reply = await PlannerClient(bus, KeySpace(fleet_namespace())).plan({"start": start, "goal": goal},
                                                                               timeout_s=60.0)
            plans["plan"] = reply.as_sent()
        except PlanError as exc:
            print(f"mopp demo: the fleet's planner did not answer: {exc}", file=sys.stderr)

    try:
        run = await fleet_run(root, sequence, parts, rate, out, log, args.classes, args.timeout, timings, plan_across)
    except StartupError as exc:
        print(f"mopp demo: {exc}", file=sys.stderr)
        return 1
    if "plan" not in plans:
        return 1
    plan = plans["plan"]
    start, goal = cross_query(run.graph)
    (out / "fleet-graph.json").write_text(json.dumps(run.graph))
    (out / "fleet-plan.json").write_text(json.dumps(plan, indent=1))
    print(merged_against_truth(run.graph, run.summary, root, sequence))
    print(f"plan from {format_id(start)} ({vehicle_of(run.summary, start)}) to {format_id(goal)} "
          f"({vehicle_of(run.summary, goal)}):")
    print(format_plan_table(plan))
    from mopp.fleet_plot import draw_fleet_map
    from mopp.plot import draw_plan

    names = {v["label"]: name for name, v in run.summary["vehicles"].items()}
    print(f"pictures: {draw_fleet_map(run.graph, out / 'fleet-map.png', names, true_track(root, sequence))}, "
          f"{draw_plan(run.graph, plan, out / 'fleet-plan.png')}")
    return 0 if plan["paths"] else 1


async def wait_for_merged_map(bus: Bus, n: int, log, timeout: float) -> tuple[dict, dict]:
    """The fleet planner's map once every vehicle's SLAM finished, its counts arrived and the map stood still."""
    client = PlannerClient(bus, KeySpace(fleet_namespace()))
    deadline = time.monotonic() + timeout
    version, stable_since, graph = None, time.monotonic(), None
    while time.monotonic() < deadline:
        changed = await client.changed_graph(version)
        if changed is not None:
            graph, version, stable_since = changed.body, changed.version, time.monotonic()
        finished = 0
        for name in vehicle_names(n):
            car = PlannerClient(bus, KeySpace(vehicle_namespace(name)))
            stats = (await car.stats("slam", timeout_s=3.0)).get("slam")
            finished += bool(stats and stats.counters.get("sequences_finished"))
        if graph is not None and finished == n and time.monotonic() - stable_since > 5.0:
            odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
            if odometry and all(e["counts_known"] for e in odometry):
                break
        await asyncio.sleep(1.0)
    if graph is None:
        raise SystemExit("mopp demo: the fleet's planner has no map (see the logs)")
    replies = [r for r in await bus.get(KeySpace(fleet_namespace()).fleet_summary, timeout=5.0) if r.ok]
    summary = replies[0].json() if replies else {"vehicles": {}}
    log.info("merged map", extra=fields(keyframes=len(graph["nodes"]), summary=summary))
    return graph, summary


def vehicle_of(summary: dict, kf_id: int) -> str:
    label = label_of(kf_id)
    return next((name for name, v in summary.get("vehicles", {}).items() if v["label"] == label), str(label))


def cross_query(graph: dict) -> tuple[int, int]:
    """The first vehicle's first keyframe, and the last vehicle's keyframe farthest from anything the first
    vehicle drove (a street only the other one drove)."""
    position = {n["id"]: np.array(n["position"])[[0, 2]] for n in graph["nodes"]}
    ids = sorted(position)
    labels = sorted({str(label_of(i)) for i in ids})
    first = [i for i in ids if label_of(i) == labels[0]]
    last = [i for i in ids if label_of(i) == labels[-1]]
    driven = np.array([position[i] for i in first])
    goal = max(last, key=lambda i: float(np.linalg.norm(driven - position[i], axis=1).min()))
    return first[0], goal


def true_track(root: Path, sequence: str) -> np.ndarray:
    poses = np.loadtxt(root / "poses" / f"{sequence}.txt").reshape(-1, 3, 4)
    return poses[:, [0, 2], 3]


def merged_against_truth(graph: dict, summary: dict, root: Path, sequence: str) -> str:
    """Keyframe ATE of the merged map after ONE rigid alignment, per vehicle; fragments; landmarks vs truth."""
    from mopp.map_truth import distinct_truth, map_totals
    from services.slam.evaluation import absolute_trajectory_error

    truth = np.loadtxt(root / "poses" / f"{sequence}.txt").reshape(-1, 3, 4)
    rows = []
    for node in graph["nodes"]:
        label, _ = split_id(node["id"])
        frame = node["frame_index"] % FRAME_STRIDE
        if frame < len(truth):
            rows.append((str(label), frame, node))
    estimate = np.array([_pose(node) for _, _, node in rows])
    ground = np.array([np.vstack([truth[frame], [0, 0, 0, 1]]) for _, frame, _ in rows])
    ate = absolute_trajectory_error(estimate, ground)
    lines = [f"merged map: {len(rows)} keyframes of {len(summary.get('vehicles', {}))} vehicles, "
             f"{len({v['fragment'] for v in summary.get('vehicles', {}).values()})} fragment(s); keyframe ATE "
             f"(one SE(3) alignment) {ate.rmse:.2f} m RMSE, max {ate.max:.2f} m"]
    aligned = ate.scale * estimate[:, :3, 3] @ np.asarray(ate.rotation).T + np.asarray(ate.translation)
    for label in sorted({r[0] for r in rows}):
        mask = np.array([r[0] == label for r in rows])
        error = np.linalg.norm(aligned[mask] - ground[mask, :3, 3], axis=1)
        name = next((n for n, v in summary.get("vehicles", {}).items() if v["label"] == label), label)
        lines.append(f"  {name} ({label}): {mask.sum()} keyframes, error RMSE {np.sqrt((error ** 2).mean()):.2f} m")
    vehicles_json = root / "sequences" / sequence / "vehicles.json"
    if vehicles_json.exists() and graph.get("places"):
        truth_counts = distinct_truth(json.loads(vehicles_json.read_text()))
        counted = map_totals(graph["places"])
        lines.append("landmarks (distinct, per class): " + ", ".join(
            f"{c} {counted.get(c, 0)} (truth {truth_counts[c]})" for c in truth_counts))
    return "\n".join(lines)


def _pose(node: dict) -> np.ndarray:
    """The 4x4 pose of a graph node (its 12 numbers, or its position alone when the reply has only that)."""
    pose = np.eye(4)
    if "pose" in node:
        pose[:3, :4] = np.reshape(node["pose"], (3, 4))
    else:
        pose[:3, 3] = node["position"]
    return pose


__all__ = ["FLEET_RATE", "cross_query", "run_fleet_demo", "split_drive"]
