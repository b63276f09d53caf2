"""What every MOPP service process shares, written once: start-up, liveliness, counters, validated
subscriptions, recovery and catch-up counting, and a clean shutdown on SIGINT/SIGTERM.

A service is a bus-free state object (its handlers take decoded messages, it writes through an
:class:`Outbox`) plus a :class:`ServiceSpec` that says what the runtime does for it:

- ``listen``: control topics; every valid message goes to its handler, in order, never dropped;
- ``streams``: high-rate topics (camera frames) through a drop-oldest inbox;
- ``answers``: queryables (snapshots for late joiners, plans);
- ``catch_up``: what it queries at start-up and again whenever a peer or the router returns
  (Zenoh keeps no history: what was sent while a peer was down is fetched from its snapshot);
- ``recovered``: what the state got back from its store (``--state-dir``), reported here;
- ``publishes``: the keys it sends on, declared as publishers with their priority.

``build(ctx) -> ServiceSpec`` makes the state and the spec; :func:`run_service` executes it. The
"decode each stored or caught-up item, count the bad ones" loop is :func:`apply_items`, used by every
service for its store and its catch-up.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import inspect
import logging
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import zenoh

from shared import keys
from shared.bus import Bus, Inbox, Received, Request
from shared.config import BusConfig, add_bus_arguments, bus_config_from_args
from shared.log import fields, setup_logging
from shared.messages import Message, MessageError, decode
from shared.store import MessageStore

M = TypeVar("M", bound=Message)
Handler = Callable[[Any], Awaitable[None] | None]
# kind of item (a store slot's first part, e.g. "keyframe" of "keyframe/12") -> its schema and handler
Items = dict[str, tuple[type[Message], Callable[[Any], Any]]]
CONTROL = zenoh.Priority.INTERACTIVE_HIGH  # keyframes, counts, ends: never behind camera frames


# --- the one decode-and-count loop ----------------------------------------------------------------


@dataclass
class Applied:
    """What :func:`apply_items` did: items handed to a handler, items that did not decode (with why)."""

    applied: int = 0
    bad: int = 0
    errors: list[str] = field(default_factory=list)

    def __iadd__(self, other: Applied) -> Applied:
        self.applied += other.applied
        self.bad += other.bad
        self.errors = (self.errors + other.errors)[-10:]
        return self


def apply_items(items: Iterable[tuple[str, bytes]], table: Items, *, unknown_is_bad: bool = True) -> Applied:
    """Decode each ``(kind, payload)`` with its schema from ``table`` and hand it to the handler.

    ``kind`` may be a whole store slot (``counts/3/4``): its first part picks the table entry. An item
    that does not decode is counted as bad and skipped, never trusted; so is one of an unknown kind when
    ``unknown_is_bad`` (a store holds only what its service wrote; a peer's snapshot may carry kinds this
    service does not need, which are skipped).
    """
    result = Applied()
    for kind, payload in items:
        entry = table.get(kind.split("/", 1)[0])
        if entry is None:
            if unknown_is_bad:
                result.bad += 1
                result.errors = (result.errors + [f"unknown item {kind!r}"])[-10:]
            continue
        cls, handler = entry
        try:
            message = decode(cls, payload)
        except MessageError as exc:
            result.bad += 1
            result.errors = (result.errors + [f"{kind}: {exc}"])[-10:]
            continue
        handler(message)
        result.applied += 1
    return result


def recover_store(store: MessageStore | None, table: Items) -> Applied:
    """Replay a service's store through ``table`` (nothing when state is kept in memory only)."""
    return Applied() if store is None else apply_items(store.items(), table)


# --- counters and what a state object writes to ----------------------------------------------------


@dataclass
class Stats:
    """Counters a service reports on ``mopp/stats/<service>`` (received, rejected, dropped, ...)."""

    counters: Counter = field(default_factory=Counter)
    last_errors: list[str] = field(default_factory=list)
    started: float = field(default_factory=time.time)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def error(self, text: str) -> None:
        self.last_errors = (self.last_errors + [text])[-10:]

    def reject(self, key: str, reason: str) -> None:
        self.counters["rejected"] += 1
        self.counters[f"rejected:{key}"] += 1
        self.error(f"{key}: {reason}")

    def snapshot(self) -> dict:
        return {"uptime_s": round(time.time() - self.started, 3), "counters": dict(self.counters),
                "last_errors": list(self.last_errors)}


class FrameRecord:
    """Which camera frames a service actually processed: run-length intervals per sequence, in memory (its
    stats, ``frames_seen``) and, with a state directory, appended to a journal that survives ``kill -9``.

    A frame published while the service (or its router) was down, or dropped by its inbox, is in no
    record: that is how a fault test tells the frames a service provably never saw, without timing. The
    journal is one ``"<sequence> <index>"`` line per frame, written with one unbuffered ``write`` each
    (the kernel keeps what was written when the process is killed; ~6 bytes a frame).
    """

    def __init__(self, journal: Path | None = None) -> None:
        self.intervals: dict[str, list[list[int]]] = {}
        self._journal = os.open(journal, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644) if journal else None

    def add(self, sequence: str, index: int) -> None:
        runs = self.intervals.setdefault(sequence, [])
        if runs and runs[-1][1] + 1 == index:
            runs[-1][1] = index
        elif not runs or index > runs[-1][1]:
            runs.append([index, index])
        else:  # out of order (never with one inbox per stream): keep the record exact all the same
            _insert_index(runs, index)
        if self._journal is not None:
            os.write(self._journal, f"{sequence} {index}\n".encode())

    def close(self) -> None:
        if self._journal is not None:
            os.close(self._journal)
            self._journal = None


def _insert_index(runs: list[list[int]], index: int) -> None:
    """Add ``index`` to sorted disjoint ``[first, last]`` runs in place, merging neighbours. Never walks the
    runs' frames: a hostile publisher's indices (0, 1e9, then 5) must not cost a loop over a billion."""
    pos = bisect.bisect_right(runs, index, key=lambda run: run[0])  # runs[pos - 1] starts at or before index
    if pos and runs[pos - 1][1] >= index:
        return
    joins_left = pos > 0 and runs[pos - 1][1] + 1 == index
    joins_right = pos < len(runs) and runs[pos][0] - 1 == index
    if joins_left and joins_right:
        runs[pos - 1][1] = runs.pop(pos)[1]
    elif joins_left:
        runs[pos - 1][1] = index
    elif joins_right:
        runs[pos][0] = index
    else:
        runs.insert(pos, [index, index])


def to_intervals(indices: Iterable[int]) -> list[list[int]]:
    """Sorted distinct ``indices`` as ``[first, last]`` runs."""
    runs: list[list[int]] = []
    for index in indices:
        if runs and runs[-1][1] + 1 == index:
            runs[-1][1] = index
        else:
            runs.append([index, index])
    return runs


def read_frame_journal(path: Path) -> dict[str, set[int]]:
    """The frames a :class:`FrameRecord` journal holds, per sequence; a last line without its newline (a
    write cut short, e.g. by a full disk) is not trusted."""
    seen: dict[str, set[int]] = {}
    for line in path.read_text(errors="replace").split("\n")[:-1]:
        sequence, _, index = line.partition(" ")
        if index.isdigit():
            seen.setdefault(sequence, set()).add(int(index))
    return seen


class Outbox(Protocol):
    """Where a state object sends its messages: the runtime's publishers, or a list in a unit test."""

    def send(self, key: str, message: Message) -> None: ...

    def has_listeners(self, key: str) -> bool: ...


# --- the declaration a service hands the runtime ---------------------------------------------------


@dataclass(frozen=True)
class Listen:
    """A control topic: every valid ``cls`` message on ``key`` goes to ``handler``, in arrival order.

    ``agrees(key, message)``, when given, checks a message against the key it came on (the key of a wildcard
    subscription names what the message is about) and returns why they disagree, or None; a message that
    disagrees is rejected like an invalid one.
    """

    key: str
    cls: type[Message]
    handler: Handler
    agrees: Callable[[str, Message], str | None] | None = None


@dataclass(frozen=True)
class Stream:
    """A high-rate topic through a drop-oldest inbox of ``maxsize``; drops are counted as ``dropped``."""

    key: str
    cls: type[Message]
    handler: Handler
    maxsize: int
    dropped: str = "dropped"


@dataclass(frozen=True)
class CatchUp:
    """Ask ``key`` at start-up and whenever one of ``peers`` (or the router) declares its liveliness again.

    A reply is decoded as ``cls``; with ``items`` it is a snapshot whose :meth:`items` go through
    :func:`apply_items` (kinds not in the table are skipped), otherwise the message goes to ``handler``.
    """

    key: str
    cls: type[Message]
    items: Items | None = None
    handler: Handler | None = None
    peers: tuple[str, ...] = ()
    timeout: float = 3.0

    def __post_init__(self) -> None:
        if (self.items is None) == (self.handler is None):
            raise ValueError(f"CatchUp({self.key}): give either items (a snapshot) or handler (one message)")


@dataclass(frozen=True)
class Publish:
    """How a declared key is sent: its priority, and whether congestion drops it (camera frames) instead of
    blocking the sender (everything else: keyframes, counts, status must not be lost)."""

    priority: zenoh.Priority = field(default_factory=lambda: CONTROL)
    drop_when_congested: bool = False


@dataclass
class ServiceSpec:
    """What the runtime does for one service (see the module docstring)."""

    listen: list[Listen] = field(default_factory=list)
    streams: list[Stream] = field(default_factory=list)
    answers: dict[str, Callable[[Request], Awaitable[None] | None]] = field(default_factory=dict)
    catch_up: list[CatchUp] = field(default_factory=list)
    publishes: dict[str, Publish] = field(default_factory=dict)  # key or pattern -> how it is sent
    recovered: Applied | None = None
    stats: Callable[[], dict] | None = None
    # runs after the publishers, subscriptions and queryables exist and before the first catch-up
    # (SLAM waits here until its keyframes have listeners)
    start: Callable[[], Awaitable[None]] | None = None
    tasks: dict[str, Callable[[], Awaitable[None]]] = field(default_factory=dict)
    # a finite service (the replay): its exit code ends the process when it returns
    main: Callable[[], Awaitable[int]] | None = None
    close: Callable[[], None] | None = None


async def every(seconds: float, action: Callable[[], Awaitable[None] | None]) -> None:
    """Run ``action`` (a function or a coroutine function) every ``seconds``, for the life of the service."""
    while True:
        await asyncio.sleep(seconds)
        await _call(action)


async def _call(handler: Callable, *args) -> Any:
    result = handler(*args)
    return await result if inspect.isawaitable(result) else result


@dataclass
class ServiceContext:
    """Handed to a service's ``build``: its bus, arguments, counters, logger and stop event."""

    name: str
    bus: Bus
    args: argparse.Namespace
    log: logging.Logger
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
    _tasks: list[asyncio.Task] = field(default_factory=list)
    _frames: FrameRecord | None = None

    def record_frame(self, sequence: str, index: int) -> None:
        """Note that this service processed camera frame ``index`` (see :class:`FrameRecord`)."""
        if self._frames is None:
            state_dir = getattr(self.args, "state_dir", None)
            journal = Path(state_dir) / f"{self.name}.frames" if state_dir else None
            if journal is not None:
                journal.parent.mkdir(parents=True, exist_ok=True)
            self._frames = FrameRecord(journal)
            self.stats_sources.append(lambda: {"frames_seen": self._frames.intervals})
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
        return publisher is None or bool(publisher.matching_status.matching)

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
            await _call(handler, message)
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
                    max_s: float = 10.0, poll_s: float = 0.02) -> bool:
        """Wait for the messages of stream ``key`` still coming: until ``reached()``, or until the stream has been
        idle (nothing queued, no handler running) for ``quiet_s``, at most ``max_s``. Returns ``reached()``.

        Why: an end of sequence is a control message and overtakes the frames (data priority) still queued here;
        a service that closes its books on it at once would count those frames as never seen.
        """
        loop = asyncio.get_running_loop()
        quiet_since = loop.time()
        deadline = quiet_since + max_s
        done = reached or (lambda: False)
        while not done() and loop.time() < deadline:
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

        self.spawn(pump(), f"stream {item.key}")

    async def catch_up(self, item: CatchUp) -> Applied:
        """One catch-up query: bad replies are rejected, bad snapshot items counted (``bad_items``)."""
        total = Applied()
        for reply in await self.bus.get(item.key, timeout=item.timeout):
            if not reply.ok:
                continue
            try:
                message = decode(item.cls, reply.payload)
            except MessageError as exc:
                self.stats.reject(item.key, str(exc))
                continue
            try:
                if item.items is None:
                    await _call(item.handler, message)
                    total.applied += 1
                    continue
                done = apply_items(message.items(), item.items, unknown_is_bad=False)
            except Exception as exc:
                self.stats.count("handler_errors")
                self.stats.error(f"{item.key}: {exc!r}")
                self.log.exception("catch-up failed", extra=fields(key=item.key))
                continue
            total += done
            if done.bad:
                self.stats.count("bad_items", done.bad)
                self.stats.error(f"{item.key}: {done.bad} bad item(s), e.g. {done.errors[-1]}")
            self.log.info("caught up", extra=fields(key=item.key, items=done.applied, bad=done.bad))
        return total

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

    def report_recovery(self, recovered: Applied) -> None:
        if recovered.applied:
            self.stats.count("recovered_items", recovered.applied)
        if recovered.bad:
            self.stats.count("unreadable_stored_items", recovered.bad)
            self.stats.error(f"store: {recovered.bad} unreadable item(s), e.g. {recovered.errors[-1]}")
        if recovered.applied or recovered.bad:
            self.log.info("state recovered from disk", extra=fields(items=recovered.applied,
                                                                    unreadable=recovered.bad))

    async def execute(self, spec: ServiceSpec) -> None:
        """Do what ``spec`` declares, in the order that loses nothing; returns when the service stops."""
        if spec.recovered is not None:
            self.report_recovery(spec.recovered)
        # concrete keys get a declared publisher (matching status, no per-put key resolution);
        # patterns (one key per edge) a priority for plain puts
        self.publishers = {key: self.bus.publisher(key, priority=how.priority,
                                                   drop_when_congested=how.drop_when_congested)
                           for key, how in spec.publishes.items() if "*" not in key}
        self._patterns = [(zenoh.KeyExpr(key), how.priority) for key, how in spec.publishes.items() if "*" in key]
        for item in spec.listen:
            self.listen(item)
        for key, answer in spec.answers.items():
            self.bus.serve(key, lambda request, answer=answer: _call(answer, request))
        if spec.stats is not None:
            self.stats_sources.append(spec.stats)
        if spec.start is not None:
            await spec.start()
        for item in spec.streams:
            self.stream(item)
        for name, task in spec.tasks.items():
            self.spawn(task(), name)
        for item in spec.catch_up:
            await self.catch_up(item)
            if item.peers:
                self.on_peer_return(item.peers, lambda item=item: self.catch_up(item))
        self.ready.set()
        try:
            if spec.main is not None:
                self.exit_code = await spec.main()
                self.stop.set()
            await self.stop.wait()
        finally:
            if spec.close is not None:
                spec.close()

    def stats_snapshot(self) -> dict:
        snapshot = self.stats.snapshot()
        # how many messages wait in each bounded inbox now (a full frame queue is 30 stereo pairs, ~28 MB)
        snapshot["queued"] = {key: inbox.pending() for key, inbox in self._queues.items()}
        for extra in self.stats_sources:
            snapshot.update(extra())
        return {"service": self.name, "pid": os.getpid(), **snapshot}


Build = Callable[[ServiceContext], "ServiceSpec | Awaitable[ServiceSpec]"]
ENV_STATE_DIR = "MOPP_STATE_DIR"


def add_state_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state-dir", default=os.environ.get(ENV_STATE_DIR),
                        help=f"persist state in this folder and recover it on restart (env {ENV_STATE_DIR}; "
                             "default: memory only)")


def state_dir_problem(args: argparse.Namespace) -> str | None:
    """Why ``--state-dir`` cannot hold state (it names a file, not a folder), or None."""
    state_dir = getattr(args, "state_dir", None)
    if state_dir and Path(state_dir).exists() and not Path(state_dir).is_dir():
        return f"--state-dir {str(state_dir)[:200]!r} is a file, not a folder: give a folder (it is created if missing)"
    return None


def open_store(args: argparse.Namespace, service: str) -> MessageStore | None:
    """The service's durable store under ``--state-dir``, or None when state is kept in memory."""
    if not getattr(args, "state_dir", None):
        return None
    return MessageStore.open(Path(args.state_dir) / f"{service}.sqlite", logging.getLogger(f"mopp.{service}"))


class ServiceConfigError(ValueError):
    """Configuration a service cannot run with; ``mopp <service>`` prints it in one line and exits 2."""


def run_service(name: str, build: Build, argv: list[str] | None = None,
                add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                description: str | None = None,
                check: Callable[[argparse.Namespace], Any] | None = None, epilog: str | None = None,
                one_per_bus: bool = False) -> int:
    """Parse arguments, join the bus, build the service and run its spec until SIGINT/SIGTERM.

    ``check(args)`` runs before the bus is joined (a bad dataset is reported before anything starts);
    it raises :class:`ServiceConfigError` and may return something ``build`` finds in ``ctx.prepared``.
    With ``one_per_bus`` the service refuses to start (one line, exit code 2) while another live instance
    of it answers on the bus (:func:`live_twin`). Returns an exit code.
    """
    parser = argparse.ArgumentParser(prog=f"mopp {name}", description=description, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(parser)
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING, ERROR")
    if add_arguments:
        add_arguments(parser)
    args = parser.parse_args(argv)
    log = setup_logging(name, args.log_level)
    try:
        problem = state_dir_problem(args)
        if problem:
            raise ServiceConfigError(problem)
        args.prepared = check(args) if check else None
    except ServiceConfigError as exc:
        print(f"mopp {name}: {exc}", file=sys.stderr, flush=True)
        return 2
    # Services wait for the router forever: start order must not matter. A finite job (the replay run by
    # hand) may set ``--router-timeout`` and fail in one line instead.
    wait_s = getattr(args, "router_timeout", None)
    config = bus_config_from_args(args, connect_timeout_ms=-1 if wait_s is None or wait_s < 0 else int(1000 * wait_s))
    return run_async(_service_main(name, build, args, config, log, one_per_bus))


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
        print(f"{prog}: cannot reach the router ({config.describe()}): {exc}", file=sys.stderr)
        return None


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


async def _serve(ctx: ServiceContext, build: Build) -> None:
    spec = await _call(build, ctx)
    await ctx.execute(spec)


TWIN_STATS_TIMEOUT_S = 2.0  # how long a live twin has to answer its stats query (it answers in ms when alive)


async def live_twin(bus: Bus, name: str, timeout: float = TWIN_STATS_TIMEOUT_S) -> dict | None:
    """The stats of another live instance of service ``name`` on this bus, or None.

    MOPP runs one instance of each stateful service per bus: two planners would both answer every plan
    query (Zenoh keeps one reply), two detectors would publish every edge twice. A liveliness token
    alone is no proof of a live twin: the token of a process killed with -9 lingers until the router
    notices its session is gone, and the supervisor restarts a killed service at once. So the twin must
    also answer its stats queryable within ``timeout``; a dead one cannot.
    """
    if not await bus.alive_keys(keys.alive(name), timeout=1.0):
        return None
    for reply in await bus.get(keys.stats(name), timeout=timeout):
        if not reply.ok:
            continue
        try:
            body = reply.json()
        except ValueError:
            continue
        if isinstance(body, dict) and body.get("service") == name:
            return body
    return None


def twin_refusal(name: str, twin: dict, config: BusConfig) -> str:
    """The one line a service prints when it refuses to start next to a live twin."""
    pid, uptime = twin.get("pid", "?"), twin.get("uptime_s", "?")
    return (f"mopp {name}: another {name} is already running on this bus ({config.describe()}; pid {pid}, "
            f"up {uptime} s): refusing to start a second one (one {name} per bus; stop the other first)")


async def _service_main(name: str, build: Build, args: argparse.Namespace, config: BusConfig,
                        log: logging.Logger, one_per_bus: bool = False) -> int:
    log.info("starting", extra=fields(bus=config.describe()))
    try:
        bus = await Bus.open(config)
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /", 1)[0]  # Zenoh appends its Rust source location
        print(f"mopp {name}: cannot reach the router ({config.describe()}): {reason}", file=sys.stderr, flush=True)
        return 1
    if one_per_bus:
        twin = await live_twin(bus, name)
        if twin is not None:
            print(twin_refusal(name, twin, config), file=sys.stderr, flush=True)
            bus.close()
            return 2
    ctx = ServiceContext(name=name, bus=bus, args=args, log=log)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, ctx.stop.set)

    async def answer_stats(request: Request) -> None:
        request.reply_json(ctx.stats_snapshot())

    bus.serve(keys.stats(name), answer_stats)
    try:
        main_task = ctx.spawn(_serve(ctx, build), f"{name} serve")
        await _first_of(ctx.ready.wait(), ctx.stop.wait())
        if ctx.ready.is_set() and not ctx.stop.is_set():
            bus.declare_alive(keys.alive(name))
            log.info("ready")
        await ctx.stop.wait()
        with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError, Exception):
            # let the spec's close() run (it is in the serve task's finally)
            main_task.cancel()
            await asyncio.wait_for(asyncio.shield(main_task), 10)
    finally:
        log.info("stopping")
        for task in ctx._tasks:
            task.cancel()
        with contextlib.suppress(Exception):
            await asyncio.gather(*ctx._tasks, return_exceptions=True)
        bus.close()
        if ctx._frames is not None:
            ctx._frames.close()
        log.info("stopped")
    return ctx.exit_code
