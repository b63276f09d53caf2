"""Planner benchmark: the compiled LTMOA* core against Tung & Chew (1992) and the fastest C++ peer.

Run from the repository root::

    .venv/bin/python -m bench.bench_planner [--repeat 5] [--tc-cap 60] [--skip-huge] [--measure-jit]

For every query of every instance in ``$MOPP_SHARED/bench/mosp`` (or ``<repo>/../shared/bench/mosp``):
Pareto size found and expected (table in docs/planner-search.md), the compiled search time (median
of ``--repeat`` runs, wall and CPU; graph load and the heuristic excluded, the heuristic reported on its
own; path rebuilding included), the whole ``pareto_paths`` call (Python result objects included), peak
memory of the search (RSS sampled every millisecond from a second thread, the core releases the GIL),
Tung & Chew's time (plain Python, stopped at ``--tc-cap`` seconds and shown as ``>cap``) and the ratios
to Tung & Chew and to the fastest C++ peer time in ``PEER_SECONDS``. The machine is shared: CPU time next
to wall time shows how much of a spread is other jobs. Writes ``bench/results/planner-<date>.md`` and
``.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from services.planner.search import compiled as pareto_core
from services.planner.search.baseline import tung_chew
from services.planner.search.costgraph import CostGraph, read_edges_csv
from services.planner.search.pareto import pareto_paths

REPO_ROOT = Path(__file__).resolve().parents[1]

# Exact Pareto sizes (docs/planner-search.md, "Benchmark instances and the bar").
EXPECTED = {
    ("road20", 1, 400): 103, ("road20", 390, 102): 177, ("road20", 194, 83): 67, ("road20", 31, 390): 45,
    ("road20", 47, 285): 64, ("road20", 209, 370): 4,
    ("grid30", 1, 900): 1271, ("grid30", 432, 109): 123, ("grid30", 653, 193): 158,
    ("grid30", 686, 522): 68, ("grid30", 553, 710): 23, ("grid30", 737, 628): 16,
    ("road40", 1, 1600): 1889, ("road40", 261, 1283): 529, ("road40", 569, 992): 217,
    ("road40", 863, 453): 60, ("road40", 295, 267): 33, ("road40", 1067, 1220): 13,
    ("road80", 1, 6400): 20421, ("road80", 5916, 3795): 642, ("road80", 3660, 4418): 478,
    ("road80", 4075, 4578): 382, ("road80", 2950, 1815): 54, ("road80", 3714, 3311): 5,
}
# Fastest C++ peer's search time in seconds (same page; graph load and heuristic excluded).
PEER_SECONDS = {
    ("road20", 1, 400): 0.0015, ("road20", 390, 102): 0.0018, ("grid30", 1, 900): 0.063,
    ("road40", 1, 1600): 0.134, ("road40", 261, 1283): 0.021, ("road40", 569, 992): 0.030,
    ("road80", 1, 6400): 17.4, ("road80", 5916, 3795): 0.022, ("road80", 3660, 4418): 0.037,
    ("road80", 4075, 4578): 0.025,
}
HUGE = {("road80", 1, 6400)}
INSTANCES = ("road20", "grid30", "road40", "road80")


def mosp_root() -> Path:
    root = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared")) / "bench" / "mosp"
    if not root.is_dir():
        raise SystemExit(f"bench_planner: {root} is absent (set MOPP_SHARED to the shared folder)")
    return root


def read_queries(path: Path) -> list[tuple[int, int]]:
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    return [(int(s), int(t)) for s, t in rows]


class PeakRss:
    """Peak resident memory above the level at entry, sampled every millisecond from a thread."""

    def __init__(self) -> None:
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE")

    def _rss(self) -> int:
        with open("/proc/self/statm") as stream:
            return int(stream.read().split()[1]) * self._page

    def __enter__(self) -> PeakRss:
        self._base = self._rss()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak_bytes = max(self.peak_bytes, self._rss() - self._base)
            self._stop.wait(0.001)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_bytes = max(self.peak_bytes, self._rss() - self._base)


def time_compiled(graph: CostGraph, s: int, t: int, repeat: int) -> dict[str, object]:
    """Median search time (heuristic given) over ``repeat`` runs, plus the heuristic and memory."""
    th = time.perf_counter()
    h = pareto_core.dijkstra_bounds(graph.rev_indptr, graph.rev_heads, graph.rev_costs, t)
    heuristic_s = time.perf_counter() - th
    walls, cpus = [], []
    run = None
    for _ in range(repeat):
        c0 = time.process_time()
        run = pareto_core.search(graph, s, t, h=h)
        cpus.append(time.process_time() - c0)
        walls.append(run.search_s)
    with PeakRss() as memory:
        pareto_core.search(graph, s, t, h=h)
    totals = []
    for _ in range(min(repeat, 3)):
        result = pareto_paths(graph, int(graph.node_ids[s]), int(graph.node_ids[t]), backend="compiled")
        totals.append(result.elapsed_s)
    return {
        "size": len(run.solutions),
        "kind": run.kind,
        "labels_expanded": run.labels_expanded,
        "pushed": run.stats[0],
        "search_s": statistics.median(walls),
        "search_cpu_s": statistics.median(cpus),
        "search_runs_s": walls,
        "heuristic_s": heuristic_s,
        "total_s": statistics.median(totals),
        "peak_rss_mb": memory.peak_bytes / 2**20,
    }


def time_tung_chew(graph: CostGraph, start: int, goal: int, cap: float) -> dict[str, object]:
    if cap <= 0:
        return {"tc_s": None, "tc_size": None, "tc_capped": None}
    result = tung_chew(graph, start, goal, time_limit_s=cap)
    return {"tc_s": result.elapsed_s, "tc_size": len(result.paths), "tc_capped": not result.complete}


def measure_jit() -> dict[str, float]:
    """warm_up() in fresh processes: with an empty numba cache (compile) and with the project's cache."""
    code = "import time; t=time.perf_counter(); from services.planner.search import compiled as pareto_core; " \
           "pareto_core.warm_up(); print(time.perf_counter()-t)"
    out = {}
    with tempfile.TemporaryDirectory() as empty_cache:
        for name, env in (("compile_s", {"NUMBA_CACHE_DIR": empty_cache}), ("cached_s", {})):
            done = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env={**os.environ, **env},
                                  capture_output=True, text=True, check=True)
            out[name] = float(done.stdout.strip().splitlines()[-1])
    return out


def fmt_s(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value * 1000:.1f} ms" if value < 1 else f"{value:.2f} s"


def row_cells(r: dict[str, object], cap: float) -> list[str]:
    peer = r["peer_s"]
    if r["tc_s"] is None:
        tc, tc_ratio = "-", "-"
    elif r["tc_capped"]:
        tc, tc_ratio = f">{cap:g} s", f">{cap / r['search_s']:.0f}x"
    else:
        tc, tc_ratio = fmt_s(r["tc_s"]), f"{r['tc_s'] / r['search_s']:.0f}x"
    ok = "ok" if r["size"] == r["expected"] else "WRONG"
    return [r["instance"], f"{r['start']}-{r['goal']}", str(r["size"]), f"{r['expected']} {ok}",
            fmt_s(r["search_s"]), fmt_s(r["search_cpu_s"]), fmt_s(r["heuristic_s"]), fmt_s(r["total_s"]),
            f"{r['peak_rss_mb']:.1f}", f"{r['labels_expanded']:,}", tc, tc_ratio,
            "-" if peer is None else fmt_s(peer), "-" if peer is None else f"{r['search_s'] / peer:.2f}"]


HEADER = ["instance", "query", "Pareto", "expected", "compiled (median)", "CPU", "heuristic",
          "pareto_paths total", "peak MB", "labels expanded", "Tung&Chew", "T&C / compiled", "C++ peer",
          "compiled / peer"]


def markdown(rows: list[dict[str, object]], args: argparse.Namespace, jit: dict[str, float] | None) -> str:
    lines = [
        f"# Planner benchmark, {datetime.date.today().isoformat()}",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared, noisy; load "
        f"average {args.load_before:.1f} at the start, {os.getloadavg()[0]:.1f} at the end), "
        f"Python {platform.python_version()}, numba {_numba_version()}.",
        f"Command: `.venv/bin/python -m bench.bench_planner {' '.join(sys.argv[1:])}`",
        f"Compiled: median of {args.repeat} runs ({args.repeat_huge} for road80 1-6400), search only "
        "(heuristic given, path rebuilding included); CPU = median process time of the same runs; "
        "total = whole `pareto_paths` call (heuristic, Python result objects). Peak MB = RSS above the "
        f"level before the search. Tung & Chew: plain Python, capped at {args.tc_cap:g} s.",
        "",
        "| " + " | ".join(HEADER) + " |",
        "|" + "---|" * len(HEADER),
    ]
    lines += ["| " + " | ".join(row_cells(r, args.tc_cap)) + " |" for r in rows]
    if jit:
        lines += ["", f"JIT: `warm_up()` in a fresh process takes {jit['compile_s']:.1f} s with an empty "
                      f"numba cache (compilation) and {jit['cached_s']:.2f} s with the cache (cache=True)."]
    return "\n".join(lines) + "\n"


def _numba_version() -> str:
    import numba

    return numba.__version__


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="compiled runs per query (median)")
    parser.add_argument("--repeat-huge", type=int, default=3, help="compiled runs for road80 1-6400")
    parser.add_argument("--tc-cap", type=float, default=60.0, help="Tung & Chew time cap per query, s "
                                                                     "(0: skip Tung & Chew)")
    parser.add_argument("--skip-huge", action="store_true", help="leave out road80 1-6400")
    parser.add_argument("--measure-jit", action="store_true", help="also time compilation in fresh processes")
    parser.add_argument("--instances", default=",".join(INSTANCES), help="comma-separated instance names")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    parser.add_argument("--tag", default="", help="suffix for the result file names (planner-<date>-<tag>)")
    args = parser.parse_args(argv)

    root = mosp_root()
    args.load_before = os.getloadavg()[0]
    warm = pareto_core.warm_up()
    print(f"warm_up (numba cache load or compile): {warm:.2f} s", flush=True)
    plan = [(name, s, t) for name in args.instances.split(",")
            for s, t in read_queries(root / name / "queries.csv")
            if not (args.skip_huge and (name, s, t) in HUGE)]
    rows: list[dict[str, object]] = []
    graphs: dict[str, CostGraph] = {}
    bench_start = time.perf_counter()
    for number, (name, start, goal) in enumerate(plan, start=1):
        if name not in graphs:
            graphs[name] = read_edges_csv(root / name / "edges.csv")
        graph = graphs[name]
        repeat = args.repeat_huge if (name, start, goal) in HUGE else args.repeat
        row: dict[str, object] = {"instance": name, "start": start, "goal": goal,
                                  "expected": EXPECTED.get((name, start, goal)),
                                  "peer_s": PEER_SECONDS.get((name, start, goal))}
        row.update(time_compiled(graph, graph.index_of(start), graph.index_of(goal), repeat))
        row.update(time_tung_chew(graph, start, goal, args.tc_cap))
        rows.append(row)
        elapsed = time.perf_counter() - bench_start
        eta = elapsed / number * (len(plan) - number)
        print(f"[{number}/{len(plan)}] {name} {start}-{goal}: {row['size']} paths (expected "
              f"{row['expected']}), compiled {fmt_s(row['search_s'])}, Tung&Chew "
              f"{'>cap' if row['tc_capped'] else fmt_s(row['tc_s'])}; elapsed {elapsed:.0f} s, "
              f"ETA ~{eta:.0f} s (Tung & Chew dominates)", flush=True)
    jit = measure_jit() if args.measure_jit else None
    text = markdown(rows, args, jit)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"planner-{datetime.date.today().isoformat()}{'-' + args.tag if args.tag else ''}"
    stem.with_suffix(".md").write_text(text)
    stem.with_suffix(".json").write_text(json.dumps({"rows": rows, "jit": jit, "warm_up_s": warm,
                                                     "argv": sys.argv[1:], "load_before": args.load_before,
                                                     "load_after": os.getloadavg()[0]}, indent=1))
    print(text)
    print(f"wrote {stem}.md and {stem}.json")
    wrong = [r for r in rows if r["expected"] is not None and r["size"] != r["expected"]]
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())
