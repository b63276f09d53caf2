"""``mopp record --out run.mcap`` and ``mopp record --ros2 DIR``: the bus into an MCAP file, a rosbag2, or both.

``--out``: the same topics and schemas as ``mopp foxglove`` (see mopp/foxglove_bridge.py), written with
foxglove-sdk's MCAP writer, so Foxglove opens the file as it shows a live run, and ``mcap`` tools
(``mcap info run.mcap``) read it. Each message is logged at its data stamp (a frame's, a keyframe's, the map's
latest keyframe's), so the file replays on the data's timeline.

``--ros2 DIR``: a rosbag2 (MCAP storage, ``metadata.yaml``, ROS 2 CDR) of the topics of ``mopp ros2 --camera``
(mopp/ros2.py: sensor_msgs/Image and CameraInfo, nav_msgs/Path per route, the map as a MarkerArray,
tf2_msgs/TFMessage on /tf and /tf_static), each logged at its data stamp, for ``ros2 bag play DIR``
(mopp/ros2_bag.py says how it is written; it has not been played in a real ROS 2 here).

Stops on Ctrl-C, after ``--duration`` seconds, or with ``--until-end`` once the replay has sent its end of
sequence and the map has stopped changing.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys
import time
from pathlib import Path

from mopp.client import keyspace_from_args, parse_standing
from mopp.foxglove_bridge import FoxgloveBridge, require_foxglove
from mopp.options.record import build_parser
from shared.bus import Bus
from shared.config import bus_config_from_args
from shared.log import setup_logging
from shared.runtime import open_tool_bus, run_async, stop_on_signals


class Recorder:
    """A bridge whose only sink is an MCAP file; ``async with Recorder(bus, path) as bridge``."""

    def __init__(self, bus: Bus, path: str | Path, **bridge_options) -> None:
        import foxglove

        self.path = Path(path)
        self.context = foxglove.Context()
        self.writer = foxglove.open_mcap(str(self.path), allow_overwrite=True, context=self.context)
        self.bridge = FoxgloveBridge(bus, self.context, **bridge_options)
        self.stop = asyncio.Event()
        self.task: asyncio.Task | None = None

    async def __aenter__(self) -> FoxgloveBridge:
        self.task = asyncio.ensure_future(self.bridge.run(self.stop))
        await asyncio.sleep(0.3)  # let the subscriptions reach the router before anything is sent
        return self.bridge

    async def __aexit__(self, *_exc) -> None:
        with contextlib.suppress(Exception):
            await self.bridge.refresh_graph()  # the final map
        self.stop.set()
        if self.task is not None:
            await self.task
        self.writer.close()


class Ros2Recorder:
    """The ROS 2 bridge with a rosbag2 as its only output; ``async with Ros2Recorder(bus, directory) as bridge``."""

    def __init__(self, bus: Bus, directory: str | Path, **bridge_options) -> None:
        from mopp.ros2 import Ros2Bridge
        from mopp.ros2_bag import Ros2Bag
        from shared.ros2_wire import typestore

        self.path = Path(directory)
        self.bag = Ros2Bag(self.path, typestore())
        self.bridge = Ros2Bridge(bus, zenoh=False, camera=True, bag=self.bag, **bridge_options)
        self.stop = asyncio.Event()
        self.task: asyncio.Task | None = None

    async def __aenter__(self):
        self.bag.__enter__()
        self.task = asyncio.ensure_future(self.bridge.run(self.stop))
        await asyncio.sleep(0.3)  # let the subscriptions reach the router before anything is sent
        return self.bridge

    async def __aexit__(self, *_exc) -> None:
        with contextlib.suppress(Exception):
            await self.bridge.refresh()  # the final map
        self.stop.set()
        if self.task is not None:
            await self.task
        self.bag.close()


def ros2_summary(recorder: Ros2Recorder) -> str:
    counts = ", ".join(f"{topic} {n}" for topic, n in sorted(recorder.bag.counts.items()))
    return f"recorded the rosbag2 {recorder.path}: {counts or 'nothing'}"


def summary(bridge: FoxgloveBridge, path: Path) -> str:
    counts = ", ".join(f"{topic} {n}" for topic, n in bridge.counts.items())
    return f"recorded {path} ({path.stat().st_size / 1e6:.1f} MB): {counts}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.out is None and args.ros2 is None:
        parser.error("give --out FILE.mcap, --ros2 DIR, or both")
    if args.out is not None and not require_foxglove("mopp record"):
        return 2
    if args.ros2 is not None:
        try:
            import rosbags  # noqa: F401 - the optional extra
        except ImportError:
            print("mopp record: --ros2 needs rosbags: pip install -e '.[ros2]'", file=sys.stderr)
            return 2
        if Path(args.ros2).exists():
            print(f"mopp record: {args.ros2} exists already; a rosbag2 is written into a new directory",
                  file=sys.stderr)
            return 2
    try:
        standing = parse_standing(args.plan)
    except ValueError as exc:
        print(f"mopp record: {exc}", file=sys.stderr)
        return 2
    setup_logging("record")
    return run_async(_record(args, standing))


async def _record(args: argparse.Namespace, standing: list[dict[str, object]]) -> int:
    stop = stop_on_signals()
    bus = await open_tool_bus("mopp record", bus_config_from_args(args))
    if bus is None:
        return 1
    options = {"poll_s": args.poll, "standing_plans": standing, "keyspace": keyspace_from_args(args)}
    recorders: list = []
    try:
        if args.out is not None:
            recorders.append(Recorder(bus, args.out, image_every=args.image_every, jpeg_quality=args.jpeg_quality,
                                      **options))
        if args.ros2 is not None:
            # One recorder asks the standing plans; the planner's announcement reaches both.
            recorders.append(Ros2Recorder(bus, args.ros2, image_every=args.image_every,
                                          **{**options, "standing_plans": [] if recorders else standing}))
    except Exception as exc:
        bus.close()
        print(f"mopp record: cannot write {args.out or args.ros2}: {exc}", file=sys.stderr)
        return 1
    ended = asyncio.Event()
    end_inbox = bus.subscribe(keyspace_from_args(args).camera_end)

    async def watch_end() -> None:
        async for _sample in end_inbox:
            ended.set()

    watcher = asyncio.ensure_future(watch_end())
    started = time.monotonic()
    print(f"recording into {' and '.join(str(r.path) for r in recorders)}; Ctrl-C stops", flush=True)
    try:
        async with contextlib.AsyncExitStack() as stack:
            bridges = [await stack.enter_async_context(r) for r in recorders]
            bridge = bridges[0]
            while not stop.is_set():
                if args.duration is not None and time.monotonic() - started >= args.duration:
                    break
                if args.until_end and ended.is_set() and bridge.graph is not None:
                    version = bridge.graph.get("version")
                    await asyncio.sleep(args.settle)
                    if bridge.graph.get("version") == version:
                        break
                    continue
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 0.2)
    finally:
        watcher.cancel()
        bus.close()
    for recorder in recorders:
        print(summary(recorder.bridge, recorder.path) if isinstance(recorder, Recorder) else ros2_summary(recorder),
              flush=True)
    return 0
