"""Old against new: ``bench/bench_planner.py`` of two commits, interleaved in one run, medians side by side.

Run from the repository root::

    .venv/bin/python -m bench.compare_planner --old fbbd0a9 [--new HEAD] [--rounds 3] [--repeat 5]

``--old`` and ``--new`` are commits (``--new`` defaults to this working tree, uncommitted edits
included): each tree is exported with ``git archive`` into a temporary folder, so each compiles into its
own numba cache and edits made while the comparison runs cannot leak into it. Each round runs both trees' own
``bench/bench_planner.py --tc-cap 0 --skip-huge`` once, alternating which goes first, so that load on the
shared machine hits both alike. Per query it takes the median over the rounds of each run's median search
time, and writes ``bench/results/planner-ab-<date>.md`` with the ratio new/old. The Pareto sizes of both
must equal the expected ones (bench_planner exits non-zero otherwise).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
# The old tree lives in a temporary folder: point it at the data (MOPP_SHARED, else beside the checkout).
SHARED = Path(os.environ.get("MOPP_SHARED") or REPO_ROOT.parent / "shared")


def export_commit(commit: str | None, into: Path, name: str) -> Path:
    """The tree of ``commit`` (None: the working tree, tracked files as they are now) under ``into/name``."""
    archive = into / f"{name}.tar"
    if commit is None:  # a stash-like commit object of the working tree, without touching the index
        commit = subprocess.run(["git", "-C", str(REPO_ROOT), "stash", "create"], capture_output=True,
                                text=True, check=True).stdout.strip() or "HEAD"
    subprocess.run(["git", "-C", str(REPO_ROOT), "archive", "--format=tar", "-o", str(archive), commit],
                   check=True)
    tree = into / name
    with tarfile.open(archive) as tar:
        tar.extractall(tree, filter="data")
    return tree


def run_bench(tree: Path, repeat: int, out: Path, extra: list[str]) -> dict:
    """One ``bench_planner.py`` run inside ``tree``; its JSON result."""
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(tree), MOPP_SHARED=os.environ.get("MOPP_SHARED", str(SHARED)))
    command = [sys.executable, "bench/bench_planner.py", "--tc-cap", "0", "--skip-huge", "--repeat", str(repeat),
               "--out", str(out), *extra]
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"bench_planner failed in {tree} (rc {done.returncode}):\n{done.stdout[-2000:]}"
                         f"\n{done.stderr[-2000:]}")
    (result,) = out.glob("planner-*.json")
    data = json.loads(result.read_text())
    result.unlink()
    return data


# The benchmark instances have integer costs, so bench_planner only ever runs the bucket queue. This
# forces the other two variants (the same kernels serve float distances and all-paths mode).
VARIANT_SCRIPT = """
import json, statistics, sys, time
try:  # the planner's search package, or the flat layout of trees from before the split
    from services.planner.search import compiled as pareto_core
    from services.planner.search.costgraph import read_edges_csv
except ImportError:
    from services.planner import pareto_core
    from services.planner.costgraph import read_edges_csv
pareto_core.warm_up()
out = {}
for instance, s, t in QUERIES:
    g = read_edges_csv(f"{ROOT}/{instance}/edges.csv")
    si, ti = g.index_of(s), g.index_of(t)
    cpu = []
    for _ in range(REPEAT):  # the heuristic: one Dijkstra per objective
        c0 = time.thread_time()
        h = pareto_core.dijkstra_bounds(g.rev_indptr, g.rev_heads, g.rev_costs, ti)
        cpu.append(time.thread_time() - c0)
    out[f"{instance}|{s}|{t}|dijkstra"] = [statistics.median(cpu), float(h[h != float("inf")].sum())]
    for variant in ("staircase", "generic"):
        cpu, size = [], 0
        for _ in range(REPEAT):
            c0 = time.thread_time()
            size = len(pareto_core.search(g, si, ti, h=h, variant=variant).solutions)
            cpu.append(time.thread_time() - c0)
        out[f"{instance}|{s}|{t}|{variant}"] = [statistics.median(cpu), size]
print(json.dumps(out))
"""
VARIANT_QUERIES = [("road40", 569, 992), ("road40", 261, 1283), ("road80", 4075, 4578), ("grid30", 653, 193)]


def run_variants(tree: Path, repeat: int) -> dict[str, list[float]]:
    """Median search time and size per (query, forced variant) in ``tree``."""
    script = (VARIANT_SCRIPT.replace("QUERIES", repr(VARIANT_QUERIES)).replace("REPEAT", str(repeat))
              .replace("{ROOT}", str(SHARED / "bench" / "mosp")))
    env = dict(os.environ, PYTHONPATH=str(tree))
    done = subprocess.run([sys.executable, "-c", script], cwd=tree, env=env, capture_output=True, text=True,
                          check=False)
    if done.returncode != 0:
        raise SystemExit(f"variant run failed in {tree}:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", required=True, help="commit of the old code")
    parser.add_argument("--new", default=None, help="commit of the new code (default: the working tree)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=5, help="search runs per query inside each bench run")
    # CPU time, not wall time: bench_planner records both (search_s, search_cpu_s) in its JSON.
    parser.add_argument("--instances", default=None, help="comma-separated instance names (default: all)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    parser.add_argument("--name", default="planner-ab", help="result file: <out>/<name>-<date>.md")
    args = parser.parse_args(argv)
    extra = ["--instances", args.instances] if args.instances else []
    with tempfile.TemporaryDirectory(prefix="compare-planner-") as tmp:
        trees = {which: export_commit(commit, Path(tmp), which) for which, commit in
                 (("old", args.old), ("new", args.new))}
        times: dict[str, dict[tuple[str, int, int], list[float]]] = {"old": {}, "new": {}}
        sizes: dict[str, dict[tuple[str, int, int], int]] = {"old": {}, "new": {}}
        kinds: dict[tuple[str, int, int], str] = {}
        for number in range(args.rounds):
            order = ["old", "new"] if number % 2 == 0 else ["new", "old"]
            for which in order:
                data = run_bench(trees[which], args.repeat, Path(tmp) / f"out-{which}", extra)
                for row in data["rows"]:
                    key = (row["instance"], row["start"], row["goal"])
                    times[which].setdefault(key, []).append(row["search_cpu_s"])
                    sizes[which][key] = row["size"]
                    kinds[key] = row["kind"]
                for key, (seconds, size) in run_variants(trees[which], args.repeat).items():
                    instance, s, t, variant = key.split("|")
                    forced = (f"{instance}", int(s), int(t), variant)
                    times[which].setdefault(forced, []).append(seconds)
                    sizes[which][forced] = size
                    kinds[forced] = "heuristic" if variant == "dijkstra" else f"forced {variant}"
                print(f"round {number + 1}/{args.rounds}: {which} done", flush=True)
    text = report(args, times, sizes, kinds)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.name}-{datetime.date.today().isoformat()}.md"
    path.write_text(text)
    print(text)
    print(f"wrote {path}")
    return 0 if sizes["old"] == sizes["new"] else 1


def report(args: argparse.Namespace, times: dict, sizes: dict, kinds: dict) -> str:
    lines = [f"# Planner kernels: old ({args.old}) against new ({args.new or 'working tree'}), interleaved",
             "",
             f"`python -m bench.compare_planner --old {args.old}{' --new ' + args.new if args.new else ''} "
             f"--rounds {args.rounds} --repeat {args.repeat}`"
             f" on {os.cpu_count()} CPUs (shared machine; load at the end {os.getloadavg()[0]:.1f}). Each cell: "
             f"median over {args.rounds} interleaved runs of `bench/bench_planner.py --tc-cap 0 --skip-huge` "
             f"of that run's median search CPU time ({args.repeat} searches; heuristic excluded; CPU time of the "
             "search, because on the shared machine wall time mostly measures the other jobs).",
             "",
             "| instance | query | size old / new | variant | old CPU ms | new CPU ms | new / old |",
             "|---|---|---|---|---|---|---|"]
    ratios = []
    for key in sorted(times["new"], key=lambda k: (len(k), *map(str, k))):
        old, new = statistics.median(times["old"][key]), statistics.median(times["new"][key])
        ratios.append(new / old)
        lines.append(f"| {key[0]} | {key[1]}-{key[2]} | {sizes['old'][key]} / {sizes['new'][key]} | {kinds[key]} "
                     f"| {old * 1000:.2f} | {new * 1000:.2f} | {new / old:.2f} |")
    auto = [key for key in times["new"] if len(key) == 3]
    total_old = sum(statistics.median(times["old"][key]) for key in auto)
    total_new = sum(statistics.median(times["new"][key]) for key in auto)
    lines += ["", f"bench_planner queries (bucket queue): sum of the CPU medians old {total_old * 1000:.1f} ms, new "
                  f"{total_new * 1000:.1f} ms (new / old {total_new / total_old:.3f}). Median ratio over all rows, "
                  f"forced variants included: {statistics.median(ratios):.3f}. Rows 'forced staircase' and 'forced "
                  "generic' run the heap and the generic kernel on the same queries (median of the same repeats); "
                  "rows 'heuristic' time `dijkstra_bounds` alone (size column: the sum of its finite bounds)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
