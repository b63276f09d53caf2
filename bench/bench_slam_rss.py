"""Benchmark: the slam service's resident memory over a long replay through a real stack.

A router, the slam service (with its loop-closing back end, a child process) and the replay of a long
KITTI-layout drive (default: the synthetic KITTI 00 route, 4541 frames) run as OS processes under the
product's Supervisor. Every ``--sample-s`` the VmRSS of the slam process and of its back-end child are read
from ``/proc`` together with slam's counters (``mopp/stats/slam``: frames tracked, keyframes).

Reported: RSS at 10 %, 25 %, 50 %, 75 % and 100 % of the frames tracked, and the growth from 25 % to the
end per 1000 frames (the first quarter holds the one-off costs: imports, ORB/numba set-up, allocator
pools). "Flat" means the front end keeps no per-frame or per-keyframe arrays: the map itself (a few hundred
bytes per keyframe event) still grows, and the back end's loop-closing database grows with the keyframes
by design (it must compare every new keyframe with all older ones).

``--code DIR`` runs the services from another checkout (e.g. the code before a change) so that two runs
compare side by side on the same machine.

Usage: ``PYTHONPATH=. .venv/bin/python bench/bench_slam_rss.py [--kitti /work/data/synth00 --rate 2]``
Writes ``bench/results/slam-rss-<date>[-label].md`` and ``.json`` and prints the same table.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import logging
import os
import platform
import socket
import statistics
import tempfile
import time
from pathlib import Path

from mopp.client import PlannerClient
from mopp.supervisor import Supervisor
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig

RESULTS = Path(__file__).resolve().parent / "results"


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MB (None when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def backend_pid(pid: int) -> int | None:
    """The back-end child of the slam process (not multiprocessing's resource tracker).

    Every thread's children are read: the back end is started from a worker thread."""
    try:
        kids = [int(p) for task in Path(f"/proc/{pid}/task").iterdir()
                for p in (task / "children").read_text().split()]
        for kid in kids:
            if b"resource_tracker" not in Path(f"/proc/{kid}/cmdline").read_bytes():
                return kid
    except OSError:
        return None
    return None


def free_endpoint() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


async def slam_stats(bus: Bus) -> dict:
    stats = (await PlannerClient(bus).stats("slam", timeout_s=2.0)).get("slam")
    return stats.to_json() if stats is not None else {}


async def sample(supervisor: Supervisor, endpoint: str, every_s: float, log: logging.Logger) -> list[dict]:
    """Samples until the replay has exited and slam finished the sequence."""
    slam = next(c for c in supervisor.children if c.name == "slam")
    replay = next(c for c in supervisor.children if c.name == "replay")
    bus = await Bus.open(BusConfig(connect=[endpoint], connect_timeout_ms=5000))
    samples: list[dict] = []
    started = time.monotonic()
    try:
        while True:
            stats = await slam_stats(bus)
            counters = stats.get("counters", {})
            backend = backend_pid(slam.process.pid)
            samples.append({"t_s": round(time.monotonic() - started, 1), "slam_mb": rss_mb(slam.process.pid),
                            "backend_mb": rss_mb(backend) if backend else None,
                            "frames": counters.get("frames_tracked", 0), "keyframes": counters.get("keyframes", 0),
                            "dropped": counters.get("frames_dropped_by_queue", 0),
                            # frames waiting in slam's inbox (None: code without the gauge)
                            "queued": stats.get("queued", {}).get(keys.CAMERA_STEREO)})
            if counters.get("sequences_finished"):
                return samples
            if replay.process.poll() not in (None, 0):
                raise RuntimeError(f"the replay failed with code {replay.process.returncode}")
            if len(samples) % 30 == 0:
                log.info("sample %s", samples[-1])
            await asyncio.sleep(every_s)
    finally:
        bus.close()


def at_fraction(samples: list[dict], fraction: float) -> dict:
    total = samples[-1]["frames"]
    return next(s for s in samples if s["frames"] >= fraction * total)


def window_median(samples: list[dict], low: float, high: float, key: str) -> float | None:
    """Median of ``key`` over the samples taken while frames ``low``..``high`` (fractions) were tracked.

    Medians, because a full frame queue (30 stereo pairs, 28 MB, when the tracker falls behind on a shared
    machine) lifts single samples for a few seconds; that is bounded, not growth."""
    total = samples[-1]["frames"]
    values = sorted(s[key] for s in samples
                    if low * total <= s["frames"] <= high * total and s.get(key) is not None)
    return round(statistics.median(values), 1) if values else None


def summarise(samples: list[dict]) -> dict:
    rows = {f"{int(100 * f)} %": at_fraction(samples, f) for f in (0.1, 0.25, 0.5, 0.75, 1.0)}
    windows = {name: {key: window_median(samples, low, high, key) for key in ("slam_mb", "backend_mb", "queued")}
               for name, low, high in (("20-30 %", 0.2, 0.3), ("45-55 %", 0.45, 0.55), ("90-99 %", 0.9, 0.99))}
    frames = max(1, int(0.7 * samples[-1]["frames"]))  # from the middle of 20-30 % to the middle of 90-99 %
    growth = {key: None if windows["20-30 %"][key] is None or windows["90-99 %"][key] is None else
              round((windows["90-99 %"][key] - windows["20-30 %"][key]) * 1000 / frames, 2)
              for key in ("slam_mb", "backend_mb")}
    return {"rows": rows, "median_windows": windows, "growth_mb_per_1000_frames": growth,
            "peak_slam_mb": max(s["slam_mb"] or 0 for s in samples)}


def report(args: argparse.Namespace, samples: list[dict], summary: dict) -> str:
    lines = [f"# slam RSS over a long replay ({args.label or 'this checkout'})", "",
             f"- date: {dt.datetime.now(dt.UTC).isoformat(timespec='seconds')}; machine: {platform.machine()}, "
             f"{os.cpu_count()} CPUs (shared)",
             f"- dataset: {args.kitti} sequence {args.sequence}, replay --rate {args.rate}, code: {args.code or '.'}",
             f"- frames tracked: {samples[-1]['frames']}, keyframes: {samples[-1]['keyframes']}, "
             f"dropped by slam's queue: {samples[-1]['dropped']}",
             "", "| point | frames | keyframes | slam RSS (MB) | back-end RSS (MB) |", "|---|---|---|---|---|"]
    for name, row in summary["rows"].items():
        backend = "-" if row["backend_mb"] is None else f"{row['backend_mb']:.1f}"
        lines.append(f"| {name} | {row['frames']} | {row['keyframes']} | {row['slam_mb']:.1f} | {backend} |")
    lines += ["", "| median over the frames | slam RSS (MB) | back-end RSS (MB) | frames queued in slam |",
              "|---|---|---|---|"]
    for name, window in summary["median_windows"].items():
        cells = ["-" if window[key] is None else str(window[key]) for key in ("slam_mb", "backend_mb", "queued")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    growth = summary["growth_mb_per_1000_frames"]
    lines += ["", f"Growth (median 20-30 % to median 90-99 %): slam {growth['slam_mb']} MB per 1000 frames, back end "
              f"{growth['backend_mb']} MB per 1000 frames; slam peak {summary['peak_slam_mb']:.1f} MB."]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", default="/work/data/synth00", help="KITTI-layout root (default %(default)s)")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--end", type=int, help="frame after the last one (default: all)")
    parser.add_argument("--rate", type=float, default=2.0, help="replay speed, 1 = real time (default %(default)s)")
    parser.add_argument("--sample-s", type=float, default=1.0)
    parser.add_argument("--code", help="run the services from this checkout (PYTHONPATH of the children)")
    parser.add_argument("--label", default="", help="suffix of the result files, e.g. 'before'")
    parser.add_argument("--from-json", metavar="FILE", help="only re-summarise a saved run (its .json)")
    args = parser.parse_args()
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text())
        args = argparse.Namespace(**{**saved["args"], "from_json": args.from_json})
        return write_results(args, saved["samples"])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    log = logging.getLogger("bench.slam_rss")
    endpoint = free_endpoint()
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    if args.code:
        # ``python -m`` puts the working folder first on sys.path: the children must start there, too
        env["PYTHONPATH"] = str(Path(args.code).resolve())
        os.chdir(args.code)
    replay = ["--kitti", args.kitti, "--sequence", args.sequence, "--rate", str(args.rate), "--wait-for", "slam",
              "--no-progress", "--no-verify", *(["--end", str(args.end)] if args.end else [])]
    with tempfile.TemporaryDirectory() as logs:
        supervisor = Supervisor.for_services(["router", "slam", "replay"], endpoint, log, restart=False,
                                             log_dir=logs, env=env, extra_args={"replay": replay})
        supervisor.start_all()
        try:
            samples = asyncio.run(sample(supervisor, endpoint, args.sample_s, log))
        except Exception:
            for name in ("slam", "replay"):
                print(f"--- {name}.log\n" + Path(logs, f"{name}.log").read_text(errors="replace")[-3000:])
            raise
        finally:
            supervisor.stop_all()
    return write_results(args, samples)


def write_results(args: argparse.Namespace, samples: list[dict]) -> int:
    summary = summarise(samples)
    text = report(args, samples, summary)
    print(text)
    RESULTS.mkdir(exist_ok=True)
    stem = (Path(args.from_json).stem if getattr(args, "from_json", None) else
            f"slam-rss-{dt.date.today().isoformat()}" + (f"-{args.label}" if args.label else ""))
    (RESULTS / f"{stem}.md").write_text(text)
    (RESULTS / f"{stem}.json").write_text(json.dumps({"args": vars(args), "summary": summary, "samples": samples},
                                                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
