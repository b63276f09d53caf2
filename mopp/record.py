"""``mopp record --out run.mcap``: the Foxglove bridge's channels into an MCAP file.

The same topics and schemas as ``mopp foxglove`` (see mopp/foxglove_bridge.py), written with
foxglove-sdk's MCAP writer, so Foxglove opens the file as it shows a live run, and ``mcap`` tools
(``mcap info run.mcap``) read it. Stops on Ctrl-C, after ``--duration`` seconds, or with
``--until-end`` once the replay has sent its end of sequence and the map has stopped changing.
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


def summary(bridge: FoxgloveBridge, path: Path) -> str:
    counts = ", ".join(f"{topic} {n}" for topic, n in bridge.counts.items())
    return f"recorded {path} ({path.stat().st_size / 1e6:.1f} MB): {counts}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not require_foxglove("mopp record"):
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
    try:
        recorder = Recorder(bus, args.out, image_every=args.image_every, jpeg_quality=args.jpeg_quality,
                            poll_s=args.poll, standing_plans=standing, keyspace=keyspace_from_args(args))
    except Exception as exc:
        bus.close()
        print(f"mopp record: cannot write {args.out}: {exc}", file=sys.stderr)
        return 1
    ended = asyncio.Event()
    end_inbox = bus.subscribe(recorder.bridge.keys.camera_end)

    async def watch_end() -> None:
        async for _sample in end_inbox:
            ended.set()

    watcher = asyncio.ensure_future(watch_end())
    started = time.monotonic()
    print(f"recording into {args.out}; Ctrl-C stops", flush=True)
    try:
        async with recorder as bridge:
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
    print(summary(bridge, Path(args.out)), flush=True)
    return 0
