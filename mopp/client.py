"""The one planner client of the tools: the map, plans, standing plans and the services' counters.

Every tool that talks to a running stack (``mopp plan``, ``mopp status``, ``mopp export``, the web page,
the Foxglove and ROS 2 bridges, the demo, the test and bench stacks) goes through :class:`PlannerClient`,
so the queries are written once: the selectors by shared/plan.py, the keys by the
:class:`shared.keys.KeySpace` of one namespace, the replies read into the typed forms of shared/plan.py.

- :meth:`PlannerClient.graph` asks ``<ns>/graph``; with ``since`` the planner answers just the version
  when nothing changed (:attr:`shared.plan.GraphReply.unchanged`);
- :meth:`PlannerClient.plan` asks ``<ns>/plan`` of every planner replica (the first good answer wins; asked
  again while none answered, so a replica killed mid-query loses nothing) and raises :class:`PlanError` with
  one line for the user when no planner answers or the planner refuses;
- :meth:`PlannerClient.watch` is the one "poll the map, and when its version changed, hand it over and
  ask the standing plans again" loop;
- :meth:`PlannerClient.status` reads the liveliness tokens and every ``<ns>/stats/<service>``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import inspect
import logging
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import orjson

from mopp.options.vocabulary import add_namespace_argument
from shared.keys import PREFIX, KeySpace, service_of_alive_key
from shared.plan import GraphReply, PlanReply, ReplyError, StatsReply, graph_selector, plan_selector

if TYPE_CHECKING:  # the bus (Zenoh) is loaded by whoever opens one, not by a tool that reads a file
    from shared.bus import Bus, BusReply

log = logging.getLogger("mopp.client")
GRAPH_TIMEOUT_S = 5.0
PLAN_TIMEOUT_S = 30.0
STATUS_TIMEOUT_S = 2.0
RETRY_PAUSE_S = 0.2  # between two tries of a query no replica answered (a killed one's router tidying up)


class PlanError(RuntimeError):
    """A plan that was not answered (no planner, refused, unreadable); the message is one line for the user.

    ``refused`` is the planner's own message when it refused the request (None: no planner, or unreadable).
    """

    def __init__(self, message: str, refused: str | None = None) -> None:
        super().__init__(message)
        self.refused = refused


@dataclass
class Status:
    """The live services (liveliness tokens) and their counters; ``stats_permitted`` is False when services are
    alive but none answered its stats (the access rules hide them from this user)."""

    alive: list[str]
    stats: dict[str, StatsReply] = field(default_factory=dict)
    stats_permitted: bool = True
    skipped: list[str] = field(default_factory=list)  # why each unreadable stats reply was left out

    def to_json(self) -> dict[str, Any]:
        return {"alive": self.alive, "stats": {name: s.to_json() for name, s in self.stats.items()},
                "stats_permitted": self.stats_permitted}


Handler = Callable[..., "Awaitable[None] | None"]


async def _call(handler: Handler | None, *args: Any) -> None:
    if handler is None:
        return
    result = handler(*args)
    if inspect.isawaitable(result):
        await result


class PlannerClient:
    """Queries of one stack (the ``keys`` namespace) over an open :class:`shared.bus.Bus`."""

    def __init__(self, bus: Bus, keys: KeySpace | None = None, *, timeout_s: float = GRAPH_TIMEOUT_S,
                 plan_timeout_s: float = PLAN_TIMEOUT_S) -> None:
        self.bus = bus
        self.keys = keys or KeySpace()
        self.timeout_s = timeout_s
        self.plan_timeout_s = plan_timeout_s
        # Standing plans already said to wait (the keyframes they wait for) or refused (the planner's words):
        # each is logged once, not at every map change.
        self._waiting: dict[str, tuple[int, ...]] = {}
        self._refused: dict[str, str] = {}

    # --- the map -----------------------------------------------------------------------------

    async def graph(self, since: int | None = None, timeout_s: float | None = None) -> GraphReply | None:
        """The planner's map (``unchanged`` when it is still at version ``since``); None when no planner answered.

        Raises :class:`shared.plan.ReplyError` when the answer is not a graph.
        """
        # One replica answers (Zenoh's best match: the map is big, and each replica numbers its own versions);
        # asked again when the one it picked went away.
        replies = await self._ask_replicas(graph_selector(self.keys.graph, since), timeout_s or self.timeout_s,
                                           every_replica=False)
        if not replies or not replies[0].ok:
            return None
        return GraphReply.from_json(_json(replies[0], "graph reply"), payload=replies[0].payload)

    async def changed_graph(self, version: int | None) -> GraphReply | None:
        """The map if its version is not ``version`` any more (None: unchanged, or no planner answered)."""
        graph = await self.graph(since=version)
        if graph is None or graph.unchanged or graph.version == version:
            return None
        return graph

    # --- plans -------------------------------------------------------------------------------

    def plan_selector(self, request: Mapping[str, object]) -> str:
        """The selector of ``request`` (ValueError for an unknown parameter)."""
        return plan_selector(self.keys.plan, request)

    async def plan(self, request: Mapping[str, object], timeout_s: float | None = None) -> PlanReply:
        """The planner's answer to ``request`` (parameters of shared/plan.py ``PLAN_PARAMETERS``).

        Raises ValueError for an unknown parameter (before anything is sent) and :class:`PlanError` when no
        planner answers, the planner refuses (its message), or the answer is not a plan.
        """
        selector = self.plan_selector(request)
        replies = await self._ask_replicas(selector, timeout_s or self.plan_timeout_s)
        if not replies:
            raise PlanError(f"no planner answered {self.keys.plan} (is 'mopp up' running?)")
        if not replies[0].ok:
            raise PlanError(f"the planner refused the request: {replies[0].text()}", refused=replies[0].text())
        try:
            return PlanReply.from_json(_json(replies[0], "plan reply"), payload=replies[0].payload)
        except ReplyError as exc:
            raise PlanError(str(exc)) from None

    async def _ask_replicas(self, selector: str, timeout_s: float, every_replica: bool = True) -> list[BusReply]:
        """Ask the planner replicas (all at once with ``every_replica``: the first good answer wins); while none
        answered but a planner is still alive, ask again.

        A replica killed with -9 while it holds the query answers nothing, and its router ends the query
        early with no reply when it sees the session gone: the query then goes again to the replicas left,
        until one answers or ``timeout_s`` has passed. With no planner alive at all, the empty answer is
        returned at once (docs/mesh.md, "Planner replicas").
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            replies = await self.bus.get(selector, timeout=max(0.1, deadline - loop.time()),
                                         every_replica=every_replica)
            left = deadline - loop.time()
            if replies or left <= RETRY_PAUSE_S:
                return replies
            if not await self.bus.alive_keys(self.keys.alive("planner"), min(1.0, left)):
                return replies
            await asyncio.sleep(RETRY_PAUSE_S)

    # --- standing plans and graph changes ----------------------------------------------------

    async def refresh(self, version: int | None, *, on_graph: Handler | None = None,
                      standing: Sequence[Mapping[str, object]] = (), on_plan: Handler | None = None) -> int | None:
        """One poll: if the map is no longer at ``version``, ``on_graph(graph)`` then each standing plan.

        Returns the map's version now (``version`` when unchanged or no planner answered). ``on_plan(plan,
        request)`` gets each standing plan's answer; a refused one is logged. Handlers may be coroutines.
        """
        graph = await self.changed_graph(version)
        if graph is None:
            return version
        await _call(on_graph, graph)
        known = {node["id"] for node in graph.nodes}
        for request in standing:
            await self._standing_plan(request, on_plan, known)
        return graph.version

    async def watch(self, stop: asyncio.Event, *, on_graph: Handler | None = None,
                    standing: Sequence[Mapping[str, object]] = (), on_plan: Handler | None = None,
                    after_poll: Handler | None = None, poll_s: float = 1.0, version: int | None = None) -> None:
        """Poll the map (:meth:`refresh`) every ``poll_s`` until ``stop``: the one "poll the map, and when its
        version changed, hand it over and ask the standing plans again" loop of the tools.

        Each poll asks ``graph?since=<last version>``, so an unchanged city map costs one tiny reply.
        ``after_poll(changed)`` runs after every poll (the web page's status, the ROS 2 map resend). A failed
        poll (the bus away a while) is logged and retried at the next one; the last map is kept.
        """
        while not stop.is_set():
            before = version
            try:
                version = await self.refresh(version, on_graph=on_graph, standing=standing, on_plan=on_plan)
            except ReplyError as exc:
                log.warning("%s answered something that is not a graph: %s", self.keys.graph, exc)
            except Exception as exc:  # the bus may be down a while; try again at the next poll
                log.warning("graph refresh failed: %s", exc)
            try:
                await _call(after_poll, version != before)
            except Exception as exc:
                log.warning("%s failed: %s", getattr(after_poll, "__name__", "after_poll"), exc)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), poll_s)

    async def _standing_plan(self, request: Mapping[str, object], on_plan: Handler | None,
                             known: set[int] | None = None) -> None:
        """Ask one standing plan. While a keyframe it names is not on the map yet (a bridge started before the
        drive), it is not asked at all: no refusal, nothing on the planner's error counter, and one log line."""
        name = _describe(request)
        missing = missing_keyframes(request, known)
        if missing:
            if self._waiting.get(name) != missing:
                log.info("standing plan %s: waiting for keyframe %s (asked once it is on the map)", name,
                         ", ".join(str(n) for n in missing))
                self._waiting[name] = missing
            return
        self._waiting.pop(name, None)
        try:
            plan = await self.plan(request)
        except (PlanError, ValueError) as exc:
            if self._refused.get(name) != str(exc):
                log.warning("standing plan %s refused: %s", name, exc)
                self._refused[name] = str(exc)
            return
        self._refused.pop(name, None)
        await _call(on_plan, plan, request)

    # --- services ----------------------------------------------------------------------------

    async def alive(self, timeout_s: float = STATUS_TIMEOUT_S) -> list[str]:
        """The services whose liveliness token is on the bus, sorted."""
        return sorted(service_of_alive_key(k) for k in await self.bus.alive_keys(self.keys.alive_pattern, timeout_s))

    async def stats(self, service: str | None = None, timeout_s: float = STATUS_TIMEOUT_S,
                    skipped: list[str] | None = None) -> dict[str, StatsReply]:
        """The counters of every service (or of ``service``) that answered, by service name.

        Any client may answer a stats query: a reply that cannot be read is left out, and why (one line
        naming its key) is appended to ``skipped`` (logged when no list is given).
        """
        key = self.keys.stats(service) if service else self.keys.stats_pattern
        out: dict[str, StatsReply] = {}
        for reply in await self.bus.get(key, timeout=timeout_s, all_replies=True):
            if not reply.ok:
                continue
            try:
                stats = StatsReply.from_json(_json(reply, "stats reply"), key=reply.key)
            except ReplyError as exc:
                reason = f"{str(reply.key)[:120]} answered unreadable stats ({exc}); skipped"
                if skipped is None:
                    log.warning("%s", reason)
                else:
                    skipped.append(reason)
                continue
            out[stats.service] = stats
        return out

    async def status(self, timeout_s: float = STATUS_TIMEOUT_S) -> Status:
        alive = await self.alive(timeout_s)
        skipped: list[str] = []
        stats = await self.stats(timeout_s=timeout_s, skipped=skipped)
        # No reply at all while services are alive: the access rules hide the counters from this user.
        return Status(alive, stats, bool(stats) or not alive, skipped)


def _json(reply: BusReply, what: str) -> object:
    try:
        return orjson.loads(reply.payload)
    except orjson.JSONDecodeError:  # also not UTF-8, or nested past the parser's limit
        raise ReplyError(f"{what} from {str(reply.key or 'the bus')[:120]} is not JSON") from None


def missing_keyframes(request: Mapping[str, object], known: set[int] | None) -> tuple[int, ...]:
    """The keyframe ids ``request`` names as ``start``/``goal`` that are not in ``known`` (None: not checked).

    >>> missing_keyframes({"start": "3", "goal": "17"}, {1, 2, 3})
    (17,)
    >>> missing_keyframes({"start_xy": "1,2", "goal": "x"}, set())
    ()
    """
    if known is None:
        return ()
    ids = [str(request.get(role, "")).strip() for role in ("start", "goal")]
    return tuple(int(i) for i in ids if i.isascii() and i.isdigit() and len(i) < 19 and int(i) not in known)


def _describe(request: Mapping[str, object]) -> str:
    return ";".join(f"{k}={v}" for k, v in request.items())


def parse_standing(texts: Sequence[str] | None) -> list[dict[str, object]]:
    """``--plan START:GOAL`` options as plan requests; ValueError with one line for a malformed one.

    >>> parse_standing(["3:17"])
    [{'start': '3', 'goal': '17'}]
    """
    requests: list[dict[str, object]] = []
    for text in texts or []:
        start, sep, goal = text.partition(":")
        if not sep or not start or not goal:
            raise ValueError(f"--plan takes START:GOAL keyframe ids, got {text[:40]!r}")
        requests.append({"start": start, "goal": goal})
    return requests


# --- the tools' --namespace (the flag itself: mopp/options/vocabulary.py, light for --help) --------------


def keyspace_from_args(args: argparse.Namespace) -> KeySpace:
    return KeySpace(getattr(args, "bus_namespace", PREFIX))


__all__ = ["PlanError", "PlannerClient", "Status", "add_namespace_argument", "keyspace_from_args", "parse_standing"]
