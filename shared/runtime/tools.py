"""What the command-line tools share with the services: the event loop, signals, a bus or one line why not."""

from __future__ import annotations

import asyncio
import signal
import sys
from collections.abc import Coroutine
from typing import Any

from shared.bus import Bus, router_unreachable
from shared.config import BusConfig


def stop_on_signals() -> asyncio.Event:
    """An event that SIGINT and SIGTERM set: for tools that run until stopped (call inside the loop)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    return stop


async def open_tool_bus(prog: str, config: BusConfig) -> Bus | None:
    """The bus of a command-line tool, or None after one line on stderr naming the router and why."""
    try:
        return await Bus.open(config)
    except Exception as exc:
        print(f"{prog}: {router_unreachable(config, exc)}", file=sys.stderr)
        return None


def run_async(main: Coroutine[Any, Any, int]) -> int:
    """Run a coroutine on uvloop (falls back to asyncio's loop where uvloop is missing)."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a declared dependency
        return asyncio.run(main)
    return uvloop.run(main)

