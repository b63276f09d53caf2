"""What every MOPP service process shares: start-up, liveliness, counters, validated
subscriptions and a clean shutdown on SIGINT/SIGTERM.

A service is one coroutine ``serve(ctx)`` that declares what it listens to through ``ctx`` and
returns when ``ctx.stop`` is set (or never returns: it is cancelled on shutdown).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import time
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from shared import keys
from shared.bus import Bus, Inbox, Received, Request
from shared.config import BusConfig, add_bus_arguments, bus_config_from_args
from shared.log import fields, setup_logging
from shared.messages import Message, MessageError, decode
from shared.store import MessageStore

M = TypeVar("M", bound=Message)


@dataclass
class Stats:
    """Counters a service reports on ``mopp/stats/<service>`` (received, rejected, dropped, ...)."""

    counters: Counter = field(default_factory=Counter)
    last_errors: list[str] = field(default_factory=list)
    started: float = field(default_factory=time.time)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def reject(self, key: str, reason: str) -> None:
        self.counters["rejected"] += 1
        self.counters[f"rejected:{key}"] += 1
        self.last_errors = (self.last_errors + [f"{key}: {reason}"])[-10:]

    def snapshot(self) -> dict:
        return {"uptime_s": round(time.time() - self.started, 3), "counters": dict(self.counters),
                "last_errors": list(self.last_errors)}


@dataclass
class ServiceContext:
    """Handed to a service's ``serve``: its bus, arguments, counters, logger and stop event."""

    name: str
    bus: Bus
    args: argparse.Namespace
    log: logging.Logger
    stats: Stats = field(default_factory=Stats)
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    # Set by the service once it can do its job; only then is its liveliness token declared.
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    extra_stats: list[Callable[[], dict]] = field(default_factory=list)
    _tasks: list[asyncio.Task] = field(default_factory=list)

    def spawn(self, coro: Awaitable, name: str) -> asyncio.Task:
        """Run ``coro`` for the life of the service; a crash is logged and stops the service."""
        task = asyncio.ensure_future(coro)
        task.set_name(name)
        task.add_done_callback(self._task_done)
        self._tasks.append(task)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        if task.cancelled() or task.exception() is None:
            return
        self.log.error("task %s crashed", task.get_name(), exc_info=task.exception())
        self.stop.set()

    def decode(self, cls: type[M], sample: Received) -> M | None:
        """Decode a sample as ``cls``; a bad one is logged, counted and answered with None."""
        try:
            message = decode(cls, sample.payload)
        except MessageError as exc:
            self.stats.reject(sample.key, str(exc))
            self.log.warning("rejected message", extra=fields(key=sample.key, reason=str(exc)))
            return None
        self.stats.count(f"received:{cls.SCHEMA}")
        return message

    def listen(self, key: str, cls: type[M], handler: Callable[[M, Received], Awaitable[None] | None], *,
               maxsize: int = 0) -> Inbox:
        """Subscribe to ``key`` and call ``handler(message, sample)`` for each valid ``cls`` message.

        Messages are handled one at a time in arrival order. A handler that raises is logged and
        counted; the subscription carries on with the next message.
        """
        inbox = self.bus.subscribe(key, maxsize=maxsize)

        async def pump() -> None:
            async for sample in inbox:
                message = self.decode(cls, sample)
                if message is None:
                    continue
                try:
                    result = handler(message, sample)
                    if asyncio.iscoroutine(result):
                        await result
                except Exception as exc:
                    self.stats.count("handler_errors")
                    self.stats.last_errors = (self.stats.last_errors + [f"{key}: {exc!r}"])[-10:]
                    self.log.exception("handler failed", extra=fields(key=sample.key))

        self.spawn(pump(), f"listen {key}")
        return inbox

    async def messages(self, key: str, cls: type[M], *, maxsize: int = 0,
                       dropped_counter: str = "dropped") -> AsyncIterator[M]:
        """Valid ``cls`` messages on ``key``, one at a time, from a drop-oldest inbox of ``maxsize``.

        For streams a slow consumer may fall behind on (camera frames): what the inbox drops is
        counted under ``dropped_counter``, what fails validation is rejected and counted.
        """
        inbox = self.bus.subscribe(key, maxsize=maxsize)
        async for sample in inbox:
            self.stats.counters[dropped_counter] = inbox.dropped
            message = self.decode(cls, sample)
            if message is not None:
                yield message

    def on_peer_return(self, services: tuple[str, ...], action: Callable[[], Awaitable[None]]) -> None:
        """Run ``action`` whenever one of ``services`` (or the router) declares its liveliness again.

        Messages sent while a peer or the router was down are lost (Zenoh keeps no history), so a
        service re-reads what it depends on from the peer's snapshot queryable when the peer returns.
        """
        watched = set(services) | {"router"}

        async def watch() -> None:
            async for change in self.bus.watch_alive(keys.ALIVE_PATTERN):
                if change.is_put and keys.service_of_alive_key(change.key) in watched:
                    self.stats.count("catch_ups")
                    await action()

        self.spawn(watch(), "watch peers")

    def stats_snapshot(self) -> dict:
        snapshot = self.stats.snapshot()
        for extra in self.extra_stats:
            snapshot.update(extra())
        return {"service": self.name, **snapshot}


Serve = Callable[[ServiceContext], Awaitable[None]]
ENV_STATE_DIR = "MOPP_STATE_DIR"


def add_state_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state-dir", default=os.environ.get(ENV_STATE_DIR),
                        help=f"persist state in this folder and recover it on restart (env {ENV_STATE_DIR}; "
                             "default: memory only)")


def open_store(args: argparse.Namespace, service: str) -> MessageStore | None:
    """The service's durable store under ``--state-dir``, or None when state is kept in memory."""
    if not getattr(args, "state_dir", None):
        return None
    return MessageStore.open(Path(args.state_dir) / f"{service}.sqlite", logging.getLogger(f"mopp.{service}"))


def run_service(name: str, serve: Serve, argv: list[str] | None = None,
                add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                description: str | None = None) -> int:
    """Parse arguments, join the bus and run ``serve`` until SIGINT/SIGTERM. Returns an exit code."""
    parser = argparse.ArgumentParser(prog=f"mopp {name}", description=description)
    add_bus_arguments(parser)
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING, ERROR")
    if add_arguments:
        add_arguments(parser)
    args = parser.parse_args(argv)
    log = setup_logging(name, args.log_level)
    # Services wait for the router forever: start order must not matter.
    config = bus_config_from_args(args, connect_timeout_ms=-1)
    return run_async(_service_main(name, serve, args, config, log))


def run_async(main: Awaitable[int]) -> int:
    """Run a coroutine on uvloop (falls back to asyncio's loop where uvloop is missing)."""
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a declared dependency
        return asyncio.run(main)
    return uvloop.run(main)


async def _first_of(*aws: Awaitable) -> None:
    tasks = [asyncio.ensure_future(a) for a in aws]
    _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()


async def _service_main(name: str, serve: Serve, args: argparse.Namespace, config: BusConfig,
                        log: logging.Logger) -> int:
    log.info("starting", extra=fields(bus=config.describe()))
    bus = await Bus.open(config)
    ctx = ServiceContext(name=name, bus=bus, args=args, log=log)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, ctx.stop.set)

    async def answer_stats(request: Request) -> None:
        request.reply_json(ctx.stats_snapshot())

    bus.serve(keys.stats(name), answer_stats)
    code = 0
    try:
        main_task = ctx.spawn(serve(ctx), f"{name} serve")
        await _first_of(ctx.ready.wait(), ctx.stop.wait())
        if ctx.ready.is_set() and not ctx.stop.is_set():
            bus.declare_alive(keys.alive(name))
            log.info("ready")
        await ctx.stop.wait()
        if main_task.done() and not main_task.cancelled() and main_task.exception() is not None:
            code = 1
    finally:
        log.info("stopping")
        for task in ctx._tasks:
            task.cancel()
        with contextlib.suppress(Exception):
            await asyncio.gather(*ctx._tasks, return_exceptions=True)
        bus.close()
        log.info("stopped")
    return code
