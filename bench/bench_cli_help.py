"""Whole-process time of ``mopp COMMAND --help`` for every command, against the 0.5 s target.

Run from the repository root::

    .venv/bin/python -m bench.bench_cli_help [--runs 5] [--old 0799af4]

Each figure is a fresh process started as a user starts it (``python -m mopp.cli COMMAND --help``, output
thrown away). The commands, the floors and (with ``--old``) the same commands on an older commit take turns
run after run, so that load on the shared machine hits them alike; medians of ``--runs``. Floors:
``python -c pass`` and ``python -m mopp.cli --help`` (the dispatcher alone). Writes
``bench/results/cli-help-<date>.md`` with the load average, since on a shared machine the absolute figures
move with it and the ratios to the floor are the comparable part.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.compare_planner import export_commit
from mopp.cli import COMMANDS

REPO_ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 0.5


def timed_run(argv: list[str], tree: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    started = time.perf_counter()
    result = subprocess.run(argv, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, timeout=120)
    elapsed = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({result.returncode}): {result.stderr.strip()[-300:]}")
    return elapsed


def variants(old_tree: Path | None) -> dict[str, tuple[list[str], Path]]:
    python = sys.executable
    table: dict[str, tuple[list[str], Path]] = {
        "(python -c pass)": ([python, "-c", "pass"], REPO_ROOT),
        "(mopp --help)": ([python, "-m", "mopp.cli", "--help"], REPO_ROOT),
    }
    old_commands = (old_tree / "mopp" / "cli.py").read_text() if old_tree is not None else ""
    for name in COMMANDS:
        table[name] = ([python, "-m", "mopp.cli", name, "--help"], REPO_ROOT)
        if old_tree is not None and f'"{name}": (' in old_commands:  # a command the old commit has
            table[f"{name} @old"] = ([python, "-m", "mopp.cli", name, "--help"], old_tree)
    return table


def measure(table: dict[str, tuple[list[str], Path]], runs: int) -> dict[str, float]:
    times: dict[str, list[float]] = {name: [] for name in table}
    for run in range(runs):
        for name, (argv, tree) in table.items():
            times[name].append(timed_run(argv, tree))
        print(f"run {run + 1}/{runs} done", file=sys.stderr, flush=True)
    return {name: statistics.median(values) for name, values in times.items()}


def report(medians: dict[str, float], runs: int, old: str | None, load: str) -> str:
    floor = medians["(python -c pass)"]
    lines = [f"# `mopp COMMAND --help`, whole process ({datetime.date(2026, 12, 22).isoformat()})", "",
             f"Medians of {runs} interleaved runs; load average before the run: {load}; target {TARGET_S} s.",
             f"Command: `python -m bench.bench_cli_help --runs {runs}{f' --old {old}' if old else ''}`.", "",
             "| command | median s | x python -c pass | under 0.5 s |" + (" old s | old/new |" if old else ""),
             "|---|---:|---:|:---:|" + ("---:|---:|" if old else "")]
    for name, value in medians.items():
        if name.endswith(" @old"):
            continue
        row = f"| {name} | {value:.3f} | {value / floor:.1f} | {'yes' if value < TARGET_S else 'NO'} |"
        if old:
            before = medians.get(f"{name} @old")
            row += f" {before:.3f} | {before / value:.2f} |" if before else " | |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--old", help="also time this commit's commands, side by side")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results" / "cli-help-2026-12-22.md")
    args = parser.parse_args(argv)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    with tempfile.TemporaryDirectory() as scratch:
        old_tree = export_commit(args.old, Path(scratch), "old") if args.old else None
        medians = measure(variants(old_tree), args.runs)
    text = report(medians, args.runs, args.old, load)
    print(text)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
