"""The live ROS 2 camera source: frames through ``mopp ros2cam`` at camera rate and flat out.

A driver built from rmw_zenoh's layout (mopp/ros2_camera_driver.py) publishes kitti-raw-0926
pairs (1242x375 mono8 Image + CameraInfo, with attachments) on a real router; ``python -m
services.ros2cam`` pairs them and publishes MOPP frames; a subscriber counts them and measures the delay
from the driver's put to the frame's arrival. Two runs: at 10 Hz (the camera's rate) and as fast as the
driver can put. Needs ../shared (MOPP_SHARED) and rosbags. Writes bench/results/ros2cam-DATE.md.

    .venv/bin/python bench/bench_ros2cam.py --frames 100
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

ROOT = Path(__file__).resolve().parents[1]


async def run_case(bus, source, frames: int, rate_hz: float, process) -> dict:
    from mopp import camera_bag
    from mopp.ros2_camera_driver import Driver
    from shared import keys
    from shared.messages import StereoFrame, decode
    from shared.ros2_wire import ADMIN_SPACE

    ts = camera_bag.store()
    inbox = bus.subscribe(keys.CAMERA_STEREO)
    driver = Driver(bus)
    while len([k for k in await bus.alive_keys(f"{ADMIN_SPACE}/0/**", 1.0) if "/MS/" in k]) < 4:
        if process.poll() is not None:
            raise SystemExit("bench_ros2cam: the camera exited")
        await asyncio.sleep(0.2)
    images = [source.read(i % len(source)) for i in range(min(frames, len(source)))]
    put_at: dict[int, float] = {}
    arrivals: list[tuple[float, float]] = []  # (frame stamp, arrival time)

    async def collect() -> None:
        async for sample in inbox:
            arrivals.append((decode(StereoFrame, sample.payload).timestamp, time.perf_counter()))

    collector = asyncio.ensure_future(collect())
    started = time.perf_counter()
    for i in range(frames):
        stamp = 1.7e9 + i / 10.0
        left, right = images[i % len(images)]
        for side, image in (("left", left), ("right", right)):
            driver.put(f"{side}_info", camera_bag.camera_info_msg(ts, stamp, f"camera_{side}", source.calibration,
                                                                    side == "right"))
            driver.put(side, camera_bag.image_msg(ts, stamp, f"camera_{side}", image))
        put_at[round(stamp * 10)] = time.perf_counter()
        if rate_hz > 0:
            await asyncio.sleep(max(0.0, started + (i + 1) / rate_hz - time.perf_counter()))
        else:
            await asyncio.sleep(0)
    sent_s = time.perf_counter() - started
    deadline = time.monotonic() + 10
    while len(arrivals) < frames - 1 and time.monotonic() < deadline:
        await asyncio.sleep(0.2)
    collector.cancel()
    stats = await bus.get(keys.stats("ros2cam"), timeout=3.0)
    counters = stats[0].json()["counters"] if stats and stats[0].ok else {}
    body = stats[0].json() if stats and stats[0].ok else {}
    unmatched, dropped = body.get("unmatched", "?"), body.get("dropped_in_inbox", "?")
    got = len(arrivals)
    delays = [1000 * (arrived - put_at[round(stamp * 10)]) for stamp, arrived in arrivals]
    return {"sent": frames, "got": got, "unmatched": unmatched, "dropped": dropped,
            "lost": counters.get("samples_lost", 0), "put_s": sent_s,
            "median_ms": statistics.median(delays) if delays else 0,
            "p90_ms": sorted(delays)[int(0.9 * len(delays))] if delays else 0}


def main() -> int:
    from mopp.testing import Stack, free_port
    from shared.sources.kitti import KittiSource

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    args = parser.parse_args()
    data = Path(os.environ.get("MOPP_SHARED", ROOT.parent / "shared")) / "data"
    source = KittiSource.open(data / "kitti-raw-0926" / "sequences" / "r0926", 0, 40)
    rows = ["| driver rate | pairs put | frames out | images unpaired | samples dropped (inbox full) | "
            "samples lost (attachment) | put time s | put -> frame ms (median) | p90 ms |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    load = os.getloadavg()
    for rate in (10.0, 0.0):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        stack = Stack(["router"], endpoint, Path(tempfile.mkdtemp(prefix="mopp-bench-ros2cam-")))
        stack.start()
        camera = subprocess.Popen([sys.executable, "-m", "services.ros2cam", "--connect", endpoint],
                                  stderr=subprocess.DEVNULL, cwd=ROOT)
        try:
            r = stack.call(lambda bus, rate=rate, camera=camera: run_case(bus, source, args.frames, rate, camera))
        finally:
            camera.terminate()
            camera.wait(10)
            stack.stop()
        label = f"{rate:g} Hz" if rate else "flat out"
        rows.append(f"| {label} | {r['sent']} | {r['got']} | {r['unmatched']} | {r['dropped']} | {r['lost']} | "
                    f"{r['put_s']:.1f} | {r['median_ms']:.1f} | "
                    f"{r['p90_ms']:.1f} |")
        print(rows[-1], flush=True)
    lines = [f"# Live ROS 2 camera source: frames through `mopp ros2cam` ({dt.date.today()})", "",
             f"`bench/bench_ros2cam.py --frames {args.frames}`: 1242x375 mono8 pairs from kitti-raw-0926 put by an "
             "rmw_zenoh-layout driver on a real router, paired and published by `python -m services.ros2cam`, "
             f"counted by a MOPP subscriber; all on this machine, load average before {load[0]:.1f} {load[1]:.1f} "
             f"{load[2]:.1f} (2 shared cores). The first pair waits for the second left stamp (the period).",
             "", *rows, ""]
    text = "\n".join(lines)
    print(text)
    results = ROOT / "bench" / "results" / f"ros2cam-{dt.date.today()}.md"
    results.write_text(text)
    print(f"written {results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
