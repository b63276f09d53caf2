"""Whole-process time of ``mopp pareto`` against the C++ LTMOA* binary, side by side in one run.

Run from the repository root, with the C++ peer built from its public source (Zhang et al.'s
MultiObjectiveSearch, ``mohs``; not part of this repository, never committed)::

    .venv/bin/python -m bench.bench_pareto_vs_ltmoa --peer /path/to/mohs [--runs 5] [--suffix -2]

The peer is not downloaded by this script or the repository: build it yourself from its public source (C++,
CMake, Release) and pass the binary. Without ``--peer`` the LTMOA* columns are the figures recorded by the
last run that had it (bench/results/pareto-vs-ltmoa-2026-12-22.md, another load), marked as such: the
ratios are then indicative only.

For each query every variant is a fresh process, started the way a user starts it, and the variants take
turns run after run, so load on the shared machine hits them alike:

- ``LTMOA*``: ``mohs -a LTMOA`` and ``mohs -a LTMOABucket`` (the peer with its bucket queue) on the
  instance written as three DIMACS ``.gr`` files (one per objective, both directions of every edge; the
  conversion is not timed). The faster of the two, query by query, is the bar.
- ``mopp pareto``: ``python -m mopp.cli pareto`` as installed: on these plain files the numpy-free path
  (services/planner/search/native.py: the C kernel from the cache, built here first, untimed, if it is not
  there yet: a user's first run builds it).
- ``mopp pareto, numpy kernels``: the same with ``MOPP_NATIVE=0``: the ahead-of-time numba build from the
  cache (also built first, untimed), the default before the numpy-free path.
- ``mopp pareto, JIT``: the same with ``MOPP_KERNELS=jit`` (numba kernels from numba's disk cache).
- the floors: ``python -c pass`` (the interpreter) and ``python -c 'import numpy'``, what any process that
  searches with numpy arrays pays first.

Every variant's Pareto-set size is checked against the others. Wall time and CPU time (user + system)
per process, medians of ``--runs``. Writes ``bench/results/pareto-vs-ltmoa-<date>.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
# LTMOA* whole process (wall s, CPU s: the faster of LTMOA and LTMOABucket, query by query) as recorded in
# bench/results/pareto-vs-ltmoa-2026-12-22.md (2 CPUs, load 14.2): the bar when no --peer is given.
RECORDED_PEER = {("road40", 1, 1600): (3.602, 0.866), ("road40", 261, 1283): (0.560, 0.137),
                 ("grid30", 1, 900): (1.416, 0.306), ("road80", 5916, 3795): (1.053, 0.222),
                 ("road80", 3660, 4418): (0.762, 0.219)}
QUERIES = (("road40", 1, 1600), ("road40", 261, 1283), ("grid30", 1, 900), ("road80", 5916, 3795),
           ("road80", 3660, 4418))
PEER_ALGORITHMS = ("LTMOA", "LTMOABucket")
SHARED = Path(os.environ.get("MOPP_SHARED") or REPO_ROOT.parent / "shared")


def timed(command: list[str], env: dict[str, str]) -> tuple[float, float, str]:
    """Wall time, CPU time (user + system) and stdout of one process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    done = subprocess.run(command, env=env, cwd=REPO_ROOT, capture_output=True, text=True, check=False)
    elapsed = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed (rc {done.returncode}): {done.stderr[-1500:]}")
    return elapsed, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), done.stdout


def write_dimacs(edges_csv: Path, folder: Path) -> list[Path]:
    """The instance as one DIMACS file per objective, every undirected edge as two arcs."""
    from shared.edgefile import read_edge_rows

    rows = read_edge_rows(edges_csv)
    arcs = [(u, v, c) for u, v, c in rows.edges] + [(v, u, c) for u, v, c in rows.edges]
    files = []
    for objective in range(rows.k):
        path = folder / f"{edges_csv.parent.name}-c{objective + 1}.gr"
        lines = [f"p sp {int(max(rows.us.max(), rows.vs.max()))} {len(arcs)}"]
        lines += [f"a {u} {v} {int(c[objective])}" for u, v, c in arcs]
        path.write_text("\n".join(lines) + "\n")
        files.append(path)
    return files


def peer_command(peer: Path, files: list[Path], start: int, goal: int, algorithm: str, out: Path) -> list[str]:
    return [str(peer), "-m", *map(str, files), "-s", str(start), "-g", str(goal), "-a", algorithm,
            "-o", str(out), "-t", "300"]


def peer_size(out: Path) -> int:
    """The number of solutions in the peer's last result line (name, s, t, generated, expanded, size, s)."""
    return int(out.read_text().strip().splitlines()[-1].split("\t")[5])


def ensure_native_build() -> str:
    """Build the numpy-free path's C kernel into the cache if it is not there (untimed); its folder."""
    from services.planner.search import native

    if native.kernel() is None:
        raise SystemExit(f"the native kernel did not build (see {native.build_folder()})")
    return str(native.build_folder())


def ensure_ahead_of_time_build() -> str:
    """Build the ahead-of-time kernels into the cache if they are not there (untimed); their folder."""
    from services.planner.search import aot, aot_build

    if aot.load() is None:
        print("building the ahead-of-time kernels (untimed) ...", flush=True)
        aot_build.main([])
    if aot.load() is None:
        raise SystemExit("the ahead-of-time build did not load")
    return str(aot.build_folder())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer", type=Path, help="the LTMOA* binary (mohs); default: its recorded figures")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    parser.add_argument("--suffix", default="", help="appended to the result file's name, e.g. -2")
    args = parser.parse_args(argv)
    build = f"native {ensure_native_build()}, numba {ensure_ahead_of_time_build()}"
    here = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    here.pop("MOPP_KERNELS", None)
    python = sys.executable
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-ltmoa-") as tmp:
        folder = Path(tmp)
        for instance, start, goal in QUERIES:
            edges = SHARED / "bench" / "mosp" / instance / "edges.csv"
            files = write_dimacs(edges, folder)
            pareto = [python, "-m", "mopp.cli", "pareto", "--edges", str(edges), "--plan", f"{start}:{goal}",
                      "--json"]
            variants = {f"LTMOA* ({a})": (peer_command(args.peer, files, start, goal, a, folder / f"{a}.out"), here)
                        for a in PEER_ALGORITHMS} if args.peer else {}
            variants["mopp pareto"] = (pareto, here)
            variants["mopp pareto, numpy kernels"] = (pareto, dict(here, MOPP_NATIVE="0"))
            variants["floor: python -c pass"] = ([python, "-c", "pass"], here)
            variants["floor: python -c 'import numpy'"] = ([python, "-c", "import numpy"], here)
            sizes = {}
            for name, (command, env) in variants.items():  # warm the page cache and numba's cache (untimed)
                _, _, stdout = timed(command, env)
                if name.startswith("floor"):
                    continue
                sizes[name] = len(json.loads(stdout)["paths"]) if "mopp" in name else peer_size(
                    folder / f"{name.split('(')[1][:-1]}.out")
            if len(set(sizes.values())) != 1:
                raise SystemExit(f"{instance} {start}->{goal}: Pareto-set sizes disagree: {sizes}")
            times: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
            for number in range(args.runs):
                for name in list(variants) if number % 2 == 0 else list(reversed(variants)):
                    wall_s, cpu_s, _ = timed(*variants[name])
                    times[name].append((wall_s, cpu_s))
            rows.append((instance, start, goal, sizes["mopp pareto"], times))
            print(f"{instance} {start}->{goal} done", flush=True)
    text = report(args, rows, build)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"pareto-vs-ltmoa-{datetime.date.today().isoformat()}{args.suffix}.md"
    path.write_text(text)
    print(text)
    print(f"wrote {path}")
    return 0


def report(args: argparse.Namespace, rows: list, build: str) -> str:
    def median(values: list[tuple[float, float]], which: int) -> float:
        return statistics.median(v[which] for v in values)

    peer = f"--peer {args.peer}" if args.peer else "(no --peer: LTMOA* = its recorded figures)"
    suffix = f" --suffix {args.suffix}" if args.suffix else ""
    lines = [f"# `mopp pareto` against the C++ LTMOA* binary, whole process, {datetime.date.today().isoformat()}",
             "",
             f"`python -m bench.bench_pareto_vs_ltmoa {peer} --runs {args.runs}{suffix}` on {os.cpu_count()} CPUs "
             f"(a shared machine; load {os.getloadavg()[0]:.1f} at the end). Each cell: median wall s / median "
             f"CPU s of {args.runs} interleaved fresh processes. The bar is the faster LTMOA* variant per query"
             + ("" if args.peer else ", as recorded in pareto-vs-ltmoa-2026-12-22.md (NOT measured in this run: "
                                     "another load; indicative only)")
             + f"; ratio = mopp pareto / bar (wall, and CPU). Builds: {build}.",
             "",
             "| query | Pareto size | " + ("" if args.peer else "LTMOA* (recorded) | ") + " | ".join(rows[0][4])
             + " | ratio wall | ratio CPU | numpy kernels ratio wall | numpy kernels ratio CPU |",
             "|---|---|" + "---|" * (len(rows[0][4]) + 4 + (0 if args.peer else 1))]
    for instance, start, goal, size, times in rows:
        cells = [f"{median(v, 0):.3f} / {median(v, 1):.3f}" for v in times.values()]
        peers = [v for name, v in times.items() if name.startswith("LTMOA*")]
        if peers:
            bar_wall, bar_cpu = min(median(v, 0) for v in peers), min(median(v, 1) for v in peers)
        else:
            bar_wall, bar_cpu = RECORDED_PEER[(instance, start, goal)]
            cells.insert(0, f"{bar_wall:.3f} / {bar_cpu:.3f}")
        ours, numpy_path = times["mopp pareto"], times["mopp pareto, numpy kernels"]
        lines.append(f"| {instance} {start}->{goal} | {size} | " + " | ".join(cells)
                     + f" | {median(ours, 0) / bar_wall:.2f} | {median(ours, 1) / bar_cpu:.2f} | "
                       f"{median(numpy_path, 0) / bar_wall:.2f} | {median(numpy_path, 1) / bar_cpu:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
