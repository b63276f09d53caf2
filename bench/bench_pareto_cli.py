"""Whole-process time of ``mopp pareto``: the old code, the JIT kernels, the ahead-of-time build, the floors.

Run from the repository root (the ahead-of-time kernels must be in the cache:
``python -m services.planner.search.aot_build``)::

    .venv/bin/python -m bench.bench_pareto_cli [--old fbbd0a9] [--runs 7] [--query road40,1,1600]

Every variant is a fresh process started the way a user starts it (``python -m mopp.cli pareto ...``,
the table on stdout, thrown away), and the variants take turns, run after run, so that load on the shared
machine hits them alike. Wall time per process; medians of ``--runs``. Variants:

- ``old``: the commit ``--old`` (exported with ``git archive``; its numba cache is filled first, untimed);
- ``jit``: this tree with ``MOPP_KERNELS=jit`` (numba, kernels loaded from the disk cache);
- ``aot``: this tree with the ahead-of-time kernels (no numba at run time);
- floors: ``python -c pass``, ``import numpy``, ``import numba``, and this tree's imports for the command
  without the search (``--help`` of mopp pareto is not enough: it skips numpy).

Writes ``bench/results/pareto-cli-<date>.md``. The C++ peer (LTMOA*) is not on this machine; its figures
are the ones measured beside it (docs/planner-search.md): 0.134 s search for road40 1-1600, 0.06-0.4 s
whole-process over the benchmark queries.
"""

from __future__ import annotations

import argparse
import datetime
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.compare_planner import SHARED, export_commit

REPO_ROOT = Path(__file__).resolve().parents[1]
PEER_SEARCH_S = {("road40", 1, 1600): 0.134}


def wall(command: list[str], env: dict[str, str], cwd: Path) -> tuple[float, float]:
    """Wall time and CPU time (user + system) of one process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    done = subprocess.run(command, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True, check=False)
    elapsed = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed (rc {done.returncode}): {done.stderr[-1500:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return elapsed, cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", default="fbbd0a9", help="commit of the code before (default %(default)s)")
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--query", default="road40,1,1600", help="instance,start,goal")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    args = parser.parse_args(argv)
    instance, start, goal = args.query.split(",")
    edges = SHARED / "bench" / "mosp" / instance / "edges.csv"
    pareto = ["pareto", "--edges", str(edges), "--plan", f"{start}:{goal}"]
    python = sys.executable
    from services.planner.search import aot as pareto_aot

    if pareto_aot.load() is None:
        raise SystemExit("no fresh ahead-of-time build: run python -m services.planner.search.aot_build first")
    with tempfile.TemporaryDirectory(prefix="bench-pareto-cli-") as tmp:
        old_tree = export_commit(args.old, Path(tmp), "old")
        here = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
        old_env = dict(os.environ, PYTHONPATH=str(old_tree))
        variants = {
            "python -c pass": ([python, "-c", "pass"], here, REPO_ROOT),
            "python -c 'import numpy'": ([python, "-c", "import numpy"], here, REPO_ROOT),
            "python -c 'import numba'": ([python, "-c", "import numba"], here, REPO_ROOT),
            f"old ({args.old}) mopp pareto": ([python, "-m", "mopp.cli", *pareto], old_env, old_tree),
            "new mopp pareto, JIT kernels (MOPP_KERNELS=jit)": ([python, "-m", "mopp.cli", *pareto],
                                                                dict(here, MOPP_KERNELS="jit"), REPO_ROOT),
            "new mopp pareto, ahead-of-time kernels": ([python, "-m", "mopp.cli", *pareto], here, REPO_ROOT),
        }
        for command, env, cwd in variants.values():  # fill the numba caches (untimed)
            wall(command, env, cwd)
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
        for number in range(args.runs):
            names = list(variants) if number % 2 == 0 else list(reversed(variants))
            for name in names:
                times[name].append(wall(*variants[name]))
            print(f"run {number + 1}/{args.runs} done", flush=True)
    text = report(args, times)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"pareto-cli-{datetime.date.today().isoformat()}.md"
    path.write_text(text)
    print(text)
    print(f"wrote {path}")
    return 0


def report(args: argparse.Namespace, times: dict[str, list[tuple[float, float]]]) -> str:
    instance, start, goal = args.query.split(",")
    peer = PEER_SEARCH_S.get((instance, int(start), int(goal)))
    lines = [f"# `mopp pareto` whole-process time, {instance} {start}->{goal}",
             "",
             f"`python -m bench.bench_pareto_cli --old {args.old} --runs {args.runs} --query {args.query}` on "
             f"{os.cpu_count()} CPUs (shared machine, load {os.getloadavg()[0]:.1f} at the end). Wall time of "
             f"each fresh process, median and min of {args.runs} interleaved runs, and its CPU time (user + "
             "system; other jobs on the machine inflate wall time far more than CPU time).",
             "",
             "| what | wall median s | wall min s | CPU median s |",
             "|---|---|---|---|"]
    for name, values in times.items():
        walls, cpus = [w for w, _ in values], [c for _, c in values]
        lines.append(f"| {name} | {statistics.median(walls):.3f} | {min(walls):.3f} | "
                     f"{statistics.median(cpus):.3f} |")
    aot_runs = times["new mopp pareto, ahead-of-time kernels"]
    aot_wall, aot_cpu = statistics.median(w for w, _ in aot_runs), statistics.median(c for _, c in aot_runs)
    lines += ["", "C++ peer (LTMOA*), not runnable here, figures measured beside it: "
              f"search {peer if peer is not None else '?'} s on this query, 0.06-0.4 s whole-process over the "
              "benchmark queries. Its whole-process time on this query is at least its search time, so "
              f"the ahead-of-time `mopp pareto` (wall {aot_wall:.3f} s, CPU {aot_cpu:.3f} s) is "
              f"{aot_wall / peer:.1f}x (wall) / {aot_cpu / peer:.1f}x (CPU) that lower bound." if peer else ""]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
