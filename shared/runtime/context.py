"""The :class:`ServiceContext` a service's ``build`` gets: its bus, keys, arguments, counters, logger and
stop event, and what it writes to (the Outbox of the state objects) and reads from (validated
subscriptions, drop-oldest streams)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import zenoh

from shared.bus import Bus, Inbox, Received, has_matching
from shared.keys import DEFAULT, KeySpace
from shared.log import fields
from shared.messages import Message, MessageError, decode
from shared.runtime.calls import call
from shared.runtime.counters import Stats
from shared.runtime.frame_journal import FrameRecord
from shared.runtime.spec import CONTROL, Handler, Listen, Publish, Stream

M = TypeVar("M", bound=Message)
DRAIN_LIMIT_S = 300.0  # the longest an end waits for the frames it overtook while they are still being handled


@dataclass
class ServiceContext:
    """Handed to a service's ``build``: its bus, arguments, counters, logger and stop event, and ``keys``,
    every key of its namespace (``--namespace``; two stacks with two namespaces share one router)."""

    name: str
    bus: Bus
    args: argparse.Namespace
    log: logging.Logger
    keys: KeySpace = DEFAULT
    stats: Stats = field(default_factory=Stats)
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    # Set once the service can do its job; only then is its liveliness token declared.
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    exit_code: int = 0
    publishers: dict[str, zenoh.Publisher] = field(default_factory=dict)
    stats_sources: list[Callable[[], dict]] = field(default_factory=list)
    _patterns: list[tuple[zenoh.KeyExpr, zenoh.Priority]] = field(default_factory=list)
    _queues: dict[str, Inbox] = field(default_factory=dict)  # the drop-oldest inboxes, for their depth
    _handling: set[str] = field(default_factory=set)  # streams whose handler is running right now
    _handled: dict[str, int] = field(default_factory=dict)  # messages each stream's handler has finished (drain)
    _tasks: list[asyncio.Task] = field(default_factory=list)
    _frames: FrameRecord | None = None

    def record_frame(self, sequence: str, index: int) -> None:
        """Note that this service processed camera frame ``index`` (see :class:`FrameRecord`)."""
        if self._frames is None:
            state_dir = getattr(self.args, "state_dir", None)
            journal = Path(state_dir) / f"{self.name}.frames" if state_dir else None
            if journal is not None:
                journal.parent.mkdir(parents=True, exist_ok=True)
            frames = self._frames = FrameRecord(journal)
            self.stats_sources.append(lambda: {"frames_seen": frames.intervals})
        self._frames.add(sequence, index)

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
        self.exit_code = 1
        self.stop.set()

    # --- output (the Outbox of the state objects) ----------------------------------------------

    def send(self, key: str, message: Message) -> None:
        """Publish on the declared publisher of ``key``, or put with the priority of the pattern it falls
        under (control priority for a key the spec did not declare)."""
        publisher = self.publishers.get(key)
        if publisher is not None:
            publisher.put(message.encode())
            return
        priority = next((p for pattern, p in self._patterns if pattern.includes(zenoh.KeyExpr(key))), CONTROL)
        self.bus.put(key, message.encode(), priority=priority)

    def has_listeners(self, key: str) -> bool:
        publisher = self.publishers.get(key)
        return publisher is None or has_matching(publisher)

    async def wait_for_listeners(self, key: str, timeout: float) -> bool:
        """Wait until ``key`` has a subscriber: a new session's first messages can be lost behind a router
        until it has learnt the subscribers (Zenoh routes a put only to subscribers it already knows)."""
        return await self.bus.wait_matching(self.publishers[key], timeout)

    # --- input ------------------------------------------------------------------------------------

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

    async def _handle(self, key: str, handler: Handler, message: Message) -> None:
        """Run a handler; one that raises is logged and counted, the service carries on."""
        try:
            await call(handler, message)
        except Exception as exc:
            self.stats.count("handler_errors")
            self.stats.error(f"{key}: {exc!r}")
            self.log.exception("handler failed", extra=fields(key=key))

    def listen(self, item: Listen) -> Inbox:
        inbox = self.bus.subscribe(item.key)

        async def pump() -> None:
            async for sample in inbox:
                message = self.decode(item.cls, sample)
                disagreement = None if message is None or item.agrees is None else item.agrees(sample.key, message)
                if disagreement is not None:
                    self.stats.reject(sample.key, disagreement)
                    self.log.warning("rejected message", extra=fields(key=sample.key, reason=disagreement))
                elif message is not None:
                    await self._handle(sample.key, item.handler, message)

        self.spawn(pump(), f"listen {item.key}")
        return inbox

    async def messages(self, key: str, cls: type[M], *, maxsize: int = 0,
                       dropped_counter: str = "dropped") -> AsyncIterator[M]:
        """Valid ``cls`` messages on ``key``, one at a time, from a drop-oldest inbox of ``maxsize``."""
        inbox = self.bus.subscribe(key, maxsize=maxsize)
        self._queues[key] = inbox
        async for sample in inbox:
            self.stats.counters[dropped_counter] = inbox.dropped
            message = self.decode(cls, sample)
            if message is not None:
                yield message

    def pending(self, key: str) -> int:
        """Messages waiting in the drop-oldest inbox of stream ``key`` (0 before it exists)."""
        inbox = self._queues.get(key)
        return 0 if inbox is None else inbox.pending()

    async def drain(self, key: str, reached: Callable[[], bool] | None = None, *, quiet_s: float = 0.5,
                    max_s: float = 10.0, limit_s: float = DRAIN_LIMIT_S, poll_s: float = 0.02) -> bool:
        """Wait for the messages of stream ``key`` still coming: until ``reached()``, or until the stream has been
        idle (nothing queued, no handler running) for ``quiet_s``, or ``max_s`` passed without one message
        handled (a stuck handler), at most ``limit_s`` in all (a flood that never ends). Returns ``reached()``.

        Why: an end of sequence is a control message and overtakes the frames (data priority) still queued here;
        a service that closes its books on it at once would count those frames as never seen. ``max_s`` counts
        from the last message handled, not from the end: on a loaded machine four queued frames took over 10 s
        to detect, and a fixed 10 s closed the last edge with its frames "skipped" that were processed after.
        """
        loop = asyncio.get_running_loop()
        quiet_since = started = loop.time()
        handled = self._handled.get(key, 0)
        deadline = started + max_s
        done = reached or (lambda: False)
        while not done() and loop.time() < min(deadline, started + limit_s):
            if self._handled.get(key, 0) != handled:
                handled, deadline = self._handled.get(key, 0), loop.time() + max_s
            if key in self._handling or self.pending(key):
                quiet_since = loop.time()
            elif loop.time() - quiet_since >= quiet_s:
                break
            await asyncio.sleep(poll_s)
        return done()

    def stream(self, item: Stream) -> None:
        async def pump() -> None:
            async for message in self.messages(item.key, item.cls, maxsize=item.maxsize,
                                               dropped_counter=item.dropped):
                self._handling.add(item.key)
                try:
                    await self._handle(item.key, item.handler, message)
                finally:
                    self._handling.discard(item.key)
                    self._handled[item.key] = self._handled.get(item.key, 0) + 1

        self.spawn(pump(), f"stream {item.key}")

    def declare_publishers(self, publishes: dict[str, Publish]) -> None:
        """Concrete keys get a declared publisher (matching status, no per-put key resolution); patterns (one
        key per edge) a priority for plain puts."""
        self.publishers = {key: self.bus.publisher(key, priority=how.priority,
                                                   drop_when_congested=how.drop_when_congested)
                           for key, how in publishes.items() if "*" not in key}
        self._patterns = [(zenoh.KeyExpr(key), how.priority) for key, how in publishes.items() if "*" in key]

    async def close(self) -> None:
        """Cancel every task of the service and wait for them; close the frame journal."""
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._frames is not None:
            self._frames.close()

    def stats_snapshot(self) -> dict:
        snapshot = self.stats.snapshot()
        # how many messages wait in each bounded inbox now (a full frame queue is 30 stereo pairs, ~28 MB)
        snapshot["queued"] = {key: inbox.pending() for key, inbox in self._queues.items()}
        for extra in self.stats_sources:
            snapshot.update(extra())
        return {"service": self.name, "pid": os.getpid(), **snapshot}
