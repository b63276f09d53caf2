"""How fast each camera source delivers a rectified pair, against its camera period.

Reads every pair of each source (kitti-raw-0926 frames 0-39 as a KITTI folder, as a rectified MCAP bag and
as a raw SQLite bag made from them here; EuRoC mini with its rectification) ``--repeats`` times, side by
side in one run, and prints the median and worst time per pair, the opening time, and the share of the
camera period that reading takes. Needs ../shared (MOPP_SHARED) and rosbags. Writes
bench/results/sources-DATE.md.

    .venv/bin/python bench/bench_sources.py
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 40


def shared_data() -> Path:
    return Path(os.environ.get("MOPP_SHARED", ROOT.parent / "shared")) / "data"


def time_source(open_source, repeats: int) -> dict:
    started = time.perf_counter()
    source = open_source()
    opened_ms = 1000 * (time.perf_counter() - started)
    per_pair = []
    for _ in range(repeats):
        for i in range(len(source)):
            t0 = time.perf_counter()
            source.read(i)
            per_pair.append(1000 * (time.perf_counter() - t0))
    if hasattr(source, "close"):
        source.close()
    return {"frames": len(source), "open_ms": opened_ms, "median_ms": statistics.median(per_pair),
            "max_ms": max(per_pair), "period_ms": 1000 / source.rate_hz,
            "size": f"{source.calibration.width}x{source.calibration.height}"}


def main() -> int:
    from mopp.camera_bag import write_bag
    from shared.sources.euroc import EurocSource
    from shared.sources.kitti import KittiSource
    from shared.sources.rosbag import RosbagSource

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    data = shared_data()
    street = data / "kitti-raw-0926" / "sequences" / "r0926"
    kitti = KittiSource.open(street, 0, FRAMES)
    work = Path(tempfile.mkdtemp(prefix="mopp-bench-sources-"))
    write_bag(work / "rectified", kitti, FRAMES)
    write_bag(work / "raw", kitti, FRAMES, raw=True, storage="db3")
    cases = {
        f"KITTI folder (kitti-raw-0926, {FRAMES} frames)": lambda: KittiSource.open(street, 0, FRAMES),
        "ROS 2 bag, rectified mono8, MCAP": lambda: RosbagSource.open(work / "rectified"),
        "ROS 2 bag, raw mono8 + plumb_bob, SQLite (rectified on read)": lambda: RosbagSource.open(work / "raw"),
        "EuRoC mini (50 frames, rectified on read)": lambda: EurocSource.open(data / "euroc-v101-mini"),
    }
    load = os.getloadavg()
    rows = ["| source | size | frames | open ms | read ms/pair (median) | worst ms | camera period ms | share |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name, opener in cases.items():
        r = time_source(opener, args.repeats)
        rows.append(f"| {name} | {r['size']} | {r['frames']} | {r['open_ms']:.0f} | {r['median_ms']:.1f} | "
                    f"{r['max_ms']:.1f} | {r['period_ms']:.1f} | {100 * r['median_ms'] / r['period_ms']:.0f} % |")
    lines = [f"# Camera sources: time to read one rectified pair ({dt.date.today()})", "",
             f"`bench/bench_sources.py --repeats {args.repeats}`, one process, the cases run one after the other; "
             f"load average before: {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} (2 shared cores).", "", *rows, "",
             "share = median read time / camera period: what is left of each frame's time for the rest of the "
             "stack."]
    text = "\n".join(lines) + "\n"
    print(text)
    results = ROOT / "bench" / "results" / f"sources-{dt.date.today()}.md"
    results.write_text(text)
    print(f"written {results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
