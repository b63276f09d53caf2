"""The camera-rate fault test as a long job: its result, with the machine's load, into bench/results/.

``tests/integration/test_faults.py::test_kill_each_service_at_camera_rate_on_a_long_drive`` replays the
640-frame synthetic ``long`` drive at 1.0x twice (undisturbed, then with the planner, detector, SLAM and
router each killed -9 once) and compares the two maps (its docstring says exactly what). It takes ~5 minutes
on a quiet 2-core machine, over the suite's budget, so ``.ci/run`` skips it; this script runs it (pytest, with
``MOPP_LONG_JOBS=1``), reads the summary the test writes, and records the outcome, the load before and after
(1-minute load average) and the summary's table in ``bench/results/faults-camera-rate-<date>.md``.

Usage: ``.venv/bin/python -m bench.bench_faults_camera_rate``
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
TEST = "tests/integration/test_faults.py::test_kill_each_service_at_camera_rate_on_a_long_drive"


def run_job(summary_path: Path, timeout_s: float) -> tuple[int, float, str]:
    """Run the test once; (pytest's exit code, seconds, the tail of its output)."""
    env = dict(os.environ, MOPP_LONG_JOBS="1", MOPP_FAULTS_SUMMARY=str(summary_path))
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", TEST], cwd=REPO_ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout_s, check=False)
    return done.returncode, time.monotonic() - started, (done.stdout + done.stderr)[-3000:]


def report(code: int, seconds: float, loads: tuple[float, float], summary: dict, tail: str) -> str:
    verdict = "PASSED" if code == 0 else f"FAILED (pytest exit {code})"
    lines = [f"# Camera-rate fault test, a long job ({dt.date.today().isoformat()})", "",
             f"`python -m bench.bench_faults_camera_rate` (runs `{TEST}`); {platform.machine()}, "
             f"{os.cpu_count()} cores, {platform.processor() or 'cpu'}; 1-minute load {loads[0]:.1f} before, "
             f"{loads[1]:.1f} after; {seconds:.0f} s.", "", f"**{verdict}**", ""]
    if summary:
        keyframes = summary.get("keyframes", ["?", "?"])
        lines += ["| | undisturbed | faulted |", "|---|---|---|",
                  f"| run (s) | {summary.get('undisturbed_s')} | {summary.get('faulted_s')} |",
                  f"| keyframes | {keyframes[0]} | {keyframes[1]} |"]
        unseen = summary.get("unseen", {})
        for service in ("slam", "detector"):
            cells = [", ".join(unseen.get(run, {}).get(service, [])) or "none" for run in ("undisturbed", "faulted")]
            lines.append(f"| frames {service} did not process | {cells[0]} | {cells[1]} |")
        replays = summary.get("replays", ["", ""])
        lines.append(f"| replay (frames, skipped, held back) | {replays[0]} | {replays[1]} |")
        lines += ["", "| kill | at frame sent | at s | back after s |", "|---|---|---|---|"]
        lines += [f"| {k['service']} | {k['frames_sent']} | {k['at_s']} | {k['back_after_s']} |"
                  for k in summary.get("kills", [])]
        plans = summary.get("plans", {})
        lines += ["", f"SLAM identical before frame {summary.get('slam_identical_before_frame')} "
                  f"({summary.get('keyframes_identical')} keyframes compared exactly); "
                  f"{summary.get('edges_compared')} detector edges compared exactly, "
                  f"{len(summary.get('edges_not_compared', []))} not (frames unseen by one detector); "
                  f"plans equal: {plans.get('equal')}, differing where an edge differs: "
                  f"{len(plans.get('differing_where_edges_differ', []))}.", ""]
    if code != 0:
        lines += ["Output (tail):", "", "```", tail.strip()[-2500:], "```", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds before the job is given up")
    parser.add_argument("--out", type=Path, default=None, help="the results file (default bench/results/...)")
    args = parser.parse_args(argv)
    out = args.out or REPO_ROOT / "bench" / "results" / f"faults-camera-rate-{dt.date.today().isoformat()}.md"
    with tempfile.TemporaryDirectory(prefix="faults-camera-rate-") as tmp:
        summary_path = Path(tmp) / "summary.json"
        before = os.getloadavg()[0]
        code, seconds, tail = run_job(summary_path, args.timeout)
        after = os.getloadavg()[0]
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    text = report(code, seconds, (before, after), summary, tail)
    out.write_text(text)
    print(text)
    return 0 if code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
