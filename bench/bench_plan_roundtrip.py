"""Benchmark: plan round trips over Zenoh on KITTI-scale maps, through a real router and planner.

Map: the ground-truth trajectory of KITTI odometry sequence 00 (3.7 km, the car revisits several streets).
A keyframe every ``--spacing`` metres of travelled distance; ``KeyframeEvent`` with the ground-truth pose,
``prev_id`` and the distance driven; ``EdgeCounts`` per edge from a seeded Poisson model whose rate has
hot spots (busy junctions); a ``LoopEvent`` wherever the route comes back within ``--loop-radius`` metres
of a keyframe more than ``--loop-separation`` metres of route earlier (the planner adds its own proximity
edges as well). Everything is published on the bus the way slam and the detector would, and the benchmark
waits until ``mopp/graph`` shows all of it.

Measured:

1. ``--queries`` random (seeded) start/goal pairs, one at a time: round trip of ``mopp/plan`` (p50, p99),
   the planner's own search time and the Pareto-set size (target p50 <= 50 ms, issue 3);
2. a ``--big-keyframes`` map (sequence 00 with denser keyframes) and ``--concurrent`` plan queries sent at
   once (``asyncio.gather`` of ``Bus.get``): all answered?, p50/p99 per query and wall time (issue 7).

Usage: ``.venv/bin/python -m bench.bench_plan_roundtrip [--queries 100 --big-keyframes 5000 --concurrent 200]``
Writes ``bench/results/plan-roundtrip-<date>.md`` and prints the same tables.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from scipy.spatial import cKDTree
from tqdm import tqdm

from mopp.testing import Stack, free_port
from shared import keys
from shared.bus import Bus
from shared.messages import EdgeCounts, KeyframeEvent, LoopEvent, pose_to_list

REPO_ROOT = Path(__file__).resolve().parents[1]

CONTROL = zenoh.Priority.INTERACTIVE_HIGH


def shared_root() -> Path | None:
    """The ../shared data folder ($MOPP_SHARED or beside the repository), or None."""
    root = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared"))
    return root if root.is_dir() else None


# --- the map ----------------------------------------------------------------------------------------


@dataclass
class KittiMap:
    """Keyframes picked from a ground-truth trajectory, with counts and loops, as bus messages."""

    poses: np.ndarray  # (K, 4, 4) camera-to-world of each keyframe
    frames: np.ndarray  # (K,) frame index of each keyframe
    steps: np.ndarray  # (K,) distance driven from the previous keyframe (0 for the first)
    counts: list[dict[str, int]]  # per edge k-1 -> k, k >= 1
    loops: list[tuple[int, int]] = field(default_factory=list)

    @property
    def size(self) -> int:
        return len(self.frames)

    def messages(self) -> list[tuple[str, bytes]]:
        """(key, payload) in the order slam and the detector would publish them."""
        out = []
        for k in range(self.size):
            prev = k - 1 if k else None
            event = KeyframeEvent(k, int(self.frames[k]), 0.1 * float(self.frames[k]), pose_to_list(self.poses[k]),
                                  prev, None if prev is None else int(self.frames[prev]), float(self.steps[k]), "00")
            out.append((keys.SLAM_KEYFRAME, event.encode()))
            if prev is not None:
                counts = EdgeCounts(prev, k, self.counts[k - 1], "tracked", int(self.frames[k] - self.frames[prev]), 0)
                out.append((keys.detector_edge(prev, k), counts.encode()))
        for a, b in self.loops:
            relative = np.linalg.inv(self.poses[a]) @ self.poses[b]
            distance = float(np.linalg.norm(self.poses[a][:3, 3] - self.poses[b][:3, 3]))
            out.append((keys.SLAM_LOOP, LoopEvent(a, b, pose_to_list(relative), 120, distance).encode()))
        return out


def read_kitti_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses of a KITTI ground-truth file (12 numbers per line)."""
    rows = np.loadtxt(path, dtype=float).reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows
    return poses


def resample_route(poses: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keyframes every ``spacing`` metres driven: (poses, frame indices, distance driven from the previous one).

    Positions are interpolated along the driven polyline (so spacings below one frame step are possible,
    e.g. 5000 keyframes on the 4541 frames of sequence 00); each keyframe takes the rotation and frame
    index of the frame just before it.
    """
    centres = poses[:, :3, 3]
    driven = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    marks = np.arange(0.0, driven[-1], spacing)
    frames = np.clip(np.searchsorted(driven, marks, side="right") - 1, 0, len(poses) - 2)
    alpha = ((marks - driven[frames]) / np.maximum(driven[frames + 1] - driven[frames], 1e-9))[:, None]
    picked = poses[frames].copy()
    picked[:, :3, 3] = (1 - alpha) * centres[frames] + alpha * centres[frames + 1]
    steps = np.concatenate([[0.0], np.diff(marks)])
    return picked, frames, steps


def vehicle_counts(positions: np.ndarray, steps: np.ndarray, rng: np.random.Generator,
                   hot_spots: int = 12) -> list[dict[str, int]]:
    """Poisson counts per edge: a low base rate per metre plus Gaussian hot spots (busy junctions)."""
    centres = positions[rng.choice(len(positions), size=hot_spots, replace=False)]
    d2 = ((positions[:, None, [0, 2]] - centres[None, :, [0, 2]]) ** 2).sum(axis=2)
    heat = np.exp(-d2 / (2 * 40.0**2)).sum(axis=1)  # ~40 m wide
    cars = rng.poisson((0.02 + 0.25 * heat[1:]) * steps[1:])
    trucks = rng.poisson((0.004 + 0.04 * heat[1:]) * steps[1:])
    return [{"car": int(c), "truck": int(t)} for c, t in zip(cars, trucks)]


def revisit_loops(positions: np.ndarray, steps: np.ndarray, radius: float,
                  separation: float) -> list[tuple[int, int]]:
    """(older, newer) pairs: ``newer`` is within ``radius`` m of ``older``, > ``separation`` m of route later."""
    route = np.cumsum(steps)
    tree = cKDTree(positions)
    loops = []
    for b, near in enumerate(tree.query_ball_point(positions, radius)):
        older = [a for a in near if route[b] - route[a] > separation]
        if older:
            a = min(older, key=lambda j: float(np.linalg.norm(positions[j] - positions[b])))
            loops.append((a, b))
    return loops


def build_map(poses: np.ndarray, spacing: float, seed: int, loop_radius: float, loop_separation: float) -> KittiMap:
    kf_poses, frames, steps = resample_route(poses, spacing)
    positions = kf_poses[:, :3, 3]
    rng = np.random.default_rng(seed)
    return KittiMap(kf_poses, frames, steps, vehicle_counts(positions, steps, rng),
                    revisit_loops(positions, steps, loop_radius, loop_separation))


# --- bus work -----------------------------------------------------------------------------------------


async def publish(bus: Bus, kmap: KittiMap, progress: bool) -> None:
    """Publish the map at a few thousand messages per second (control priority, reliable)."""
    messages = kmap.messages()
    publishers = {key: bus.publisher(key, priority=CONTROL) for key in (keys.SLAM_KEYFRAME, keys.SLAM_LOOP)}
    for publisher in publishers.values():
        await bus.wait_matching(publisher)
    for i, (key, payload) in enumerate(tqdm(messages, desc="publish", unit="msg", disable=not progress)):
        if key in publishers:
            publishers[key].put(payload)
        else:
            bus.put(key, payload, priority=CONTROL)
        if i % 200 == 199:
            await asyncio.sleep(0.01)


def graph_summary(graph: dict) -> dict[str, int]:
    kinds: dict[str, int] = {}
    for e in graph["edges"]:
        kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
    counted = sum(1 for e in graph["edges"] if e["kind"] == "odometry" and e["counts_known"])
    return {"nodes": len(graph["nodes"]), "counted": counted, **kinds}


async def wait_for_map(bus: Bus, kmap: KittiMap, timeout: float) -> dict[str, int]:
    """Poll ``mopp/graph`` until it holds every keyframe, count and loop; returns its summary."""
    deadline = time.monotonic() + timeout
    summary: dict[str, int] = {}
    while time.monotonic() < deadline:
        (reply,) = await bus.get(keys.GRAPH, timeout=30.0)
        summary = graph_summary(reply.json())
        if (summary["nodes"], summary["counted"], summary.get("loop", 0)) == (kmap.size, kmap.size - 1,
                                                                            len(kmap.loops)):
            return summary
        await asyncio.sleep(1.0)
    raise TimeoutError(f"the planner's graph is incomplete after {timeout:.0f} s: {summary}")


@dataclass
class Answer:
    ok: bool
    round_trip_ms: float
    search_ms: float = 0.0  # the Pareto search alone (planner's search_ms)
    server_ms: float = 0.0  # request parsed to reply built, inside the planner (elapsed_ms)
    reply_kb: float = 0.0
    pareto: int = 0
    error: str = ""


async def plan(bus: Bus, start: int, goal: int, timeout: float = 120.0) -> Answer:
    began = time.perf_counter()
    replies = await bus.get(f"{keys.PLAN}?start={start};goal={goal}", timeout=timeout)
    elapsed = 1000 * (time.perf_counter() - began)
    if len(replies) != 1 or not replies[0].ok:
        return Answer(False, elapsed, error=replies[0].text() if replies else "no reply")
    body = replies[0].json()
    return Answer(True, elapsed, body["search_ms"], body["elapsed_ms"], len(replies[0].payload) / 1024,
                  len(body["paths"]))


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def query_pairs(size: int, n: int, seed: int) -> list[tuple[int, int]]:
    rng = np.random.default_rng(seed)
    pairs = []
    while len(pairs) < n:
        a, b = (int(x) for x in rng.integers(0, size, 2))
        if a != b:
            pairs.append((a, b))
    return pairs


async def sequential_queries(bus: Bus, pairs: list[tuple[int, int]], progress: bool) -> tuple[Answer, list[Answer]]:
    warm = await plan(bus, *pairs[0])  # builds the compiled graph of this map version, loads the kernels
    answers = [await plan(bus, a, b) for a, b in tqdm(pairs, desc="plans", unit="query", disable=not progress)]
    return warm, answers


async def concurrent_queries(bus: Bus, pairs: list[tuple[int, int]]) -> tuple[Answer, list[Answer], float]:
    warm = await plan(bus, *pairs[0])
    began = time.perf_counter()
    answers = await asyncio.gather(*(plan(bus, a, b, timeout=300.0) for a, b in pairs))
    return warm, list(answers), time.perf_counter() - began


# --- running and reporting ---------------------------------------------------------------------------------


def run_stack(work, log_dir: Path):
    stack = Stack(["router", "planner"], f"tcp/127.0.0.1:{free_port()}", log_dir)
    stack.start(timeout=120.0)
    try:
        return stack.call(work)
    finally:
        stack.stop()


def stats_row(name: str, answers: list[Answer]) -> str:
    ok = [a for a in answers if a.ok]
    rt = [a.round_trip_ms for a in ok]
    sizes = [a.pareto for a in ok]
    return (f"| {name} | {len(ok)}/{len(answers)} | {percentile(rt, 50):.1f} | {percentile(rt, 99):.1f} | "
            f"{statistics.mean(rt) if rt else float('nan'):.1f} | "
            f"{percentile([a.server_ms for a in ok], 50):.1f} | {percentile([a.search_ms for a in ok], 50):.1f} | "
            f"{percentile([a.reply_kb for a in ok], 50):.0f} | "
            f"{statistics.mean(sizes) if sizes else float('nan'):.1f} | {max(sizes, default=0)} |")


def map_row(name: str, kmap: KittiMap, spacing: float, summary: dict[str, int], load_s: float) -> str:
    return (f"| {name} | {spacing:.2f} | {kmap.size} | {summary.get('odometry', 0)} | {summary.get('loop', 0)} | "
            f"{summary.get('proximity', 0)} | {sum(sum(c.values()) for c in kmap.counts)} | {load_s:.1f} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=Path, help="KITTI ground-truth poses (default ../shared/.../poses/00.txt)")
    parser.add_argument("--spacing", type=float, default=1.5, help="metres driven between keyframes")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--big-keyframes", type=int, default=5000, help="keyframes of the concurrency map (0: skip)")
    parser.add_argument("--concurrent", type=int, default=200)
    parser.add_argument("--loop-radius", type=float, default=2.0)
    parser.add_argument("--loop-separation", type=float, default=50.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    args = parser.parse_args(argv)
    progress = not args.no_progress
    poses_path = args.poses
    if poses_path is None:
        root = shared_root()
        if root is None:
            print("bench_plan_roundtrip: ../shared is absent; give --poses or set MOPP_SHARED", file=sys.stderr)
            return 2
        poses_path = root / "data" / "kitti-gt" / "poses" / "00.txt"
    poses = read_kitti_poses(poses_path)
    log_root = Path(tempfile.mkdtemp(prefix="mopp-bench-plan-"))

    small = build_map(poses, args.spacing, args.seed, args.loop_radius, args.loop_separation)
    print(f"map: {small.size} keyframes every {args.spacing} m, {len(small.loops)} loops, from {poses_path}")

    async def small_work(bus: Bus):
        began = time.perf_counter()
        await publish(bus, small, progress)
        summary = await wait_for_map(bus, small, timeout=300.0)
        load_s = time.perf_counter() - began
        warm, answers = await sequential_queries(bus, query_pairs(small.size, args.queries, args.seed), progress)
        return summary, load_s, warm, answers

    summary, load_s, warm, answers = run_stack(small_work, log_root / "small")
    map_rows = [map_row("sequential", small, args.spacing, summary, load_s)]
    query_rows = [stats_row(f"{args.queries} sequential plans, {small.size} keyframes", answers)]
    notes = [f"- first plan on the {small.size}-keyframe map (compiles the graph, loads kernels): "
             f"{warm.round_trip_ms:.0f} ms"]

    if args.big_keyframes:
        total = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
        big_spacing = total / args.big_keyframes * (1 + 1e-9)
        big = build_map(poses, big_spacing, args.seed, args.loop_radius, args.loop_separation)
        print(f"big map: {big.size} keyframes every {big_spacing:.2f} m, {len(big.loops)} loops")

        async def big_work(bus: Bus):
            began = time.perf_counter()
            await publish(bus, big, progress)
            summary = await wait_for_map(bus, big, timeout=600.0)
            load_s = time.perf_counter() - began
            print(f"sending {args.concurrent} concurrent plan queries ...", flush=True)
            return summary, load_s, *await concurrent_queries(bus, query_pairs(big.size, args.concurrent, args.seed))

        summary, load_s, big_warm, big_answers, wall = run_stack(big_work, log_root / "big")
        map_rows.append(map_row("concurrent", big, big_spacing, summary, load_s))
        query_rows.append(stats_row(f"{args.concurrent} concurrent plans, {big.size} keyframes", big_answers))
        notes.append(f"- first plan on the {big.size}-keyframe map: {big_warm.round_trip_ms:.0f} ms; "
                     f"{args.concurrent} concurrent plans answered in {wall:.2f} s wall "
                     f"({args.concurrent / wall:.0f} plans/s)")
        failed = [a.error for a in big_answers if not a.ok]
        if failed:
            notes.append(f"- {len(failed)} concurrent plans failed, e.g. {failed[0][:200]!r}")

    report = "\n".join([
        f"# Plan round trip over Zenoh ({dt.date.today().isoformat()})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs (shared), Python {platform.python_version()}, "
        f"zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else '1.10'}; real router + planner "
        "processes on loopback. Command: `.venv/bin/python -m bench.bench_plan_roundtrip "
        + " ".join(argv if argv is not None else sys.argv[1:]) + "`",
        "",
        "| map | spacing m | keyframes | odometry edges | loop edges | proximity edges | vehicles | load s |",
        "|---|---|---|---|---|---|---|---|",
        *map_rows,
        "",
        "| queries | answered | p50 ms | p99 ms | mean ms | planner p50 ms | search p50 ms | reply p50 KB "
        "| mean Pareto size | max Pareto size |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *query_rows,
        "",
        *notes,
        f"- target (issue 3): p50 <= 50 ms on the {args.spacing} m map",
        "- p50/p99/mean: round trip seen by the client (`Bus.get`); planner: request parsed to JSON reply built "
        "(`elapsed_ms`); search: the Pareto search alone (`search_ms`); reply: JSON size",
        "",
    ])
    print("\n" + report)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"plan-roundtrip-{dt.date.today().isoformat()}.md"
    path.write_text(report)
    print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
