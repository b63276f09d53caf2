"""What one poll of an unchanged map costs: the whole ``mopp/graph`` against ``mopp/graph?since=V``.

Every tool polls the planner's map (docs/interfaces.md, "Polling, not subscribing"). Before issue 19 a poll
fetched the whole graph, parsed it and compared the version; now it asks ``graph?since=<version>`` and the
planner answers just the version while nothing changed (shared/plan.py, mopp/client.py). Both are measured
here side by side, interleaved, against one real router + planner holding a KITTI-scale map (KITTI 00's
ground truth, a keyframe every ``--spacing`` m, counts and loops as in bench/bench_plan_roundtrip.py).

    python -m bench.bench_graph_poll [--spacing 1.5 --polls 40]   # writes bench/results/graph-poll-DATE.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import orjson

from bench.bench_plan_roundtrip import build_map, publish, read_kitti_poses, shared_root, wait_for_map
from mopp.client import PlannerClient
from mopp.testing import Stack, free_port
from shared import keys
from shared.bus import Bus

REPO_ROOT = Path(__file__).resolve().parents[1]


async def full_poll(bus: Bus, version: int) -> int:
    """The poll as the tools did it before: the whole graph, parsed, its version compared."""
    (reply,) = await bus.get(keys.GRAPH, timeout=30.0)
    graph = orjson.loads(reply.payload)
    assert graph["version"] == version
    return len(reply.payload)


async def since_poll(client: PlannerClient, version: int) -> int:
    """The poll now: ``graph?since=version`` through the one client."""
    assert await client.changed_graph(version) is None
    replies = await client.bus.get(f"{keys.GRAPH}?since={version}", timeout=30.0)
    return len(replies[0].payload)


async def measure(bus: Bus, polls: int) -> dict[str, float]:
    client = PlannerClient(bus)
    graph = await client.graph()
    assert graph is not None
    full_ms, since_ms = [], []
    full_bytes = since_bytes = 0
    for _ in range(polls):  # interleaved, so both see the same load
        began = time.perf_counter()
        full_bytes = await full_poll(bus, graph.version)
        full_ms.append(1000 * (time.perf_counter() - began))
        began = time.perf_counter()
        assert await client.changed_graph(graph.version) is None
        since_ms.append(1000 * (time.perf_counter() - began))
    since_bytes = await since_poll(client, graph.version)
    return {"full_ms": statistics.median(full_ms), "since_ms": statistics.median(since_ms),
            "full_bytes": full_bytes, "since_bytes": since_bytes, "nodes": len(graph.nodes)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=Path, help="KITTI ground-truth poses (default: ../shared's sequence 00)")
    parser.add_argument("--spacing", type=float, default=1.5)
    parser.add_argument("--polls", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="results file (default bench/results/graph-poll-DATE.md)")
    args = parser.parse_args(argv)
    poses_path = args.poses
    if poses_path is None:
        root = shared_root()
        if root is None:
            print("bench_graph_poll: ../shared is absent; give --poses", file=sys.stderr)
            return 2
        poses_path = root / "data" / "kitti-gt" / "poses" / "00.txt"
    kmap = build_map(read_kitti_poses(poses_path), args.spacing, args.seed, 2.0, 50.0)
    stack = Stack(["router", "planner"], f"tcp/127.0.0.1:{free_port()}", Path(tempfile.mkdtemp(prefix="mopp-poll-")))
    stack.start(timeout=120)
    try:
        async def load(bus: Bus) -> dict[str, float]:
            await publish(bus, kmap, progress=False)
            await wait_for_map(bus, kmap, timeout=300)
            return await measure(bus, args.polls)

        figures = stack.call(load)
    finally:
        stack.stop()
    load_avg = os.getloadavg()[0]
    ratio = figures["full_ms"] / figures["since_ms"]
    lines = [
        f"# One poll of an unchanged map: `mopp/graph` against `mopp/graph?since=V` ({dt.date.today()})",
        "",
        f"Map: KITTI 00's ground truth, {figures['nodes']:.0f} keyframes every {args.spacing} m, counts and loops "
        f"(bench/bench_plan_roundtrip.py's map), on a real router and planner. {args.polls} polls of each, "
        f"interleaved; load average {load_avg:.1f} on {os.cpu_count()} cores at the end.",
        "",
        "| poll | reply | median time |",
        "|---|---|---|",
        f"| whole graph, parsed, version compared (before) | {figures['full_bytes'] / 1e6:.2f} MB | "
        f"{figures['full_ms']:.1f} ms |",
        f"| `graph?since=V` through mopp/client.py (now) | {figures['since_bytes']:.0f} B | "
        f"{figures['since_ms']:.2f} ms |",
        "",
        f"Ratio (before / now, same run): {ratio:.0f}x.",
        "",
        f"`python -m bench.bench_graph_poll --spacing {args.spacing} --polls {args.polls}`",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = args.out or REPO_ROOT / "bench" / "results" / f"graph-poll-{dt.date.today()}.md"
    out.write_text(text)
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
