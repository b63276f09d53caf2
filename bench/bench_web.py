"""Benchmark of ``mopp web`` on a KITTI-scale map: graph poll cost, page render, two clicks to a big Pareto set.

Map: KITTI 00's ground truth, a keyframe every ``--spacing`` m, counts and loops as in
bench_plan_roundtrip.py (published to a real router + planner). Then a real ``mopp web`` process and
headless Chromium (bench/browser.py):

1. ``LiveView.refresh_graph`` in-process: median time of a poll that finds the same version (the
   steady cost while nothing changes) and the graph reply's size;
2. page load until every keyframe is drawn (median of ``--loads`` loads);
3. ``--queries`` pairs of keyframes (seeded): two clicks until the table holds the whole Pareto set and
   the routes are painted (median, max) with the set sizes and the planner's own share.

    .venv/bin/python bench/bench_web.py [--spacing 1.5 --queries 5]   # writes bench/results/web-DATE.md
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.bench_plan_roundtrip import build_map, publish, read_kitti_poses, shared_root, wait_for_map
from bench.browser import Browser, find_chromium
from mopp.testing import Stack, free_port, open_bus, wait_for_line
from mopp.web.server import LiveView

REPO_ROOT = Path(__file__).resolve().parents[1]

CENTRE = """(() => {{ const r = document.querySelector('#layer-nodes circle[data-id="{id}"]').getBoundingClientRect();
  return [r.left + r.width / 2, r.top + r.height / 2]; }})()"""


# Resolves after the next two animation frames: the first one paints what the DOM now holds.
PAINTED = "new Promise(done => requestAnimationFrame(() => requestAnimationFrame(() => done(true))))"


async def poll_cost(endpoint: str, polls: int) -> tuple[float, int]:
    bus = await open_bus(endpoint)
    try:
        view = LiveView(bus)
        await view.refresh_graph()
        times = []
        for _ in range(polls):
            began = time.perf_counter()
            await view.refresh_graph()
            times.append(1000 * (time.perf_counter() - began))
        return statistics.median(times), len(view.graph_bytes)
    finally:
        bus.close()


async def browse(url: str, nodes: int, pairs: list[tuple[int, int]], loads: int, shot: Path) -> dict:
    load_ms, click_ms, sizes, planner_ms = [], [], [], []
    with tempfile.TemporaryDirectory() as profile:
        async with Browser(find_chromium(), free_port(), Path(profile)) as browser:
            for _ in range(loads):
                began = time.perf_counter()
                await browser.navigate(url)
                await browser.wait_for(f"document.querySelectorAll('#layer-nodes circle').length === {nodes}", 120)
                load_ms.append(1000 * (time.perf_counter() - began))
            for start, goal in pairs:
                await browser.evaluate("document.querySelector('#routes tbody').replaceChildren()")
                points = [await browser.evaluate(CENTRE.format(id=n)) for n in (start, goal)]
                began = time.perf_counter()
                for x, y in points:
                    await browser.click(x, y)
                rows = await browser.wait_for(
                    "(() => { const n = document.querySelectorAll('#routes tbody tr').length;"
                    " const p = document.querySelectorAll('#layer-paths .path').length;"
                    " return n && n === p ? n : 0; })()", 120)
                await browser.evaluate(PAINTED)  # the DOM is there; wait until it is on screen too
                click_ms.append(1000 * (time.perf_counter() - began))
                sizes.append(rows)
                planner_ms.append(await browser.evaluate("state.plan.elapsed_ms"))
            await browser.screenshot(shot)
    return {"load_ms": load_ms, "click_ms": click_ms, "sizes": sizes, "planner_ms": planner_ms}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=Path)
    parser.add_argument("--spacing", type=float, default=1.5)
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--loads", type=int, default=3)
    parser.add_argument("--polls", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if find_chromium() is None:
        print("bench_web: no chromium (apt-get install -y chromium)", file=sys.stderr)
        return 2
    poses_path = args.poses
    if poses_path is None:
        root = shared_root()
        if root is None:
            print("bench_web: ../shared is absent; give --poses", file=sys.stderr)
            return 2
        poses_path = root / "data" / "kitti-gt" / "poses" / "00.txt"
    kmap = build_map(read_kitti_poses(poses_path), args.spacing, args.seed, 2.0, 50.0)
    import numpy as np

    rng = np.random.default_rng(args.seed)
    pairs = [tuple(int(v) for v in rng.choice(kmap.size, 2, replace=False)) for _ in range(args.queries)]
    stack = Stack(["router", "planner"], f"tcp/127.0.0.1:{free_port()}", Path(tempfile.mkdtemp(prefix="mopp-web-")))
    stack.start(timeout=120)
    web = None
    try:
        async def load(bus):
            await publish(bus, kmap, progress=False)
            return await wait_for_map(bus, kmap, timeout=300)
        summary = stack.call(load)
        poll_ms, graph_bytes = asyncio.run(poll_cost(stack.endpoint, args.polls))
        port = free_port()
        web = subprocess.Popen([sys.executable, "-m", "mopp.cli", "web", "--port", str(port), "--connect",
                                stack.endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        wait_for_line(web, "MOPP web page on")
        shot = REPO_ROOT / "bench" / "results" / f"web-kitti00-{dt.date.today()}.png"
        seen = asyncio.run(browse(f"http://127.0.0.1:{port}/", kmap.size, pairs, args.loads, shot))
    finally:
        if web is not None:
            web.terminate()
            web.wait(10)
            web.stdout.close()
        stack.stop()
    lines = [f"# mopp web on KITTI 00 ({dt.date.today()})", "",
             f"Map: {kmap.size} keyframes every {args.spacing} m, {summary.get('loop', 0)} loops, "
             f"{summary.get('proximity', 0)} proximity edges (bench/bench_plan_roundtrip.py's map). Headless "
             "Chromium, a real router, planner and `mopp web`; shared 2-core machine, load average "
             f"{os.getloadavg()[0]:.1f} at the end.", "",
             "| what | figure |", "|---|---|",
             f"| `mopp/graph` reply | {graph_bytes / 1e6:.2f} MB |",
             f"| one poll of an unchanged map (fetch + parse + version check), median of {args.polls} | "
             f"{poll_ms:.1f} ms |",
             f"| page load until all {kmap.size} keyframes are drawn, median of {args.loads} | "
             f"{statistics.median(seen['load_ms']):.0f} ms |",
             f"| two clicks until the whole Pareto set is in the table and painted on the map, median / max of "
             f"{len(pairs)} | {statistics.median(seen['click_ms']):.0f} / {max(seen['click_ms']):.0f} ms |",
             f"| Pareto set sizes drawn | {', '.join(map(str, seen['sizes']))} |",
             f"| two clicks to the drawn set, per pair | {', '.join(f'{v:.0f}' for v in seen['click_ms'])} ms |",
             f"| of which the planner's own time (elapsed_ms) | "
             f"{', '.join(f'{v:.0f}' for v in seen['planner_ms'])} ms |",
             "", f"Pairs (start, goal): {pairs}. Screenshot: `{shot.relative_to(REPO_ROOT)}`."]
    text = "\n".join(lines) + "\n"
    print(text)
    (REPO_ROOT / "bench" / "results" / f"web-{dt.date.today()}.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
