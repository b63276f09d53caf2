"""The planner's query contract: plan parameters, the one selector encoder, and the typed replies.

The planner (``services/planner``) answers ``<namespace>/plan``, ``<namespace>/graph`` and, like every
service, ``<namespace>/stats/<service>``, all in JSON so that any Zenoh client (``z_get``) can read them.
This module is the one place that says what those queries take and what their replies hold, for the
planner and for every tool (``mopp/client.py``): the parameter names (:data:`PLAN_PARAMETERS`), how a
selector is written (:func:`selector`: every value percent-encoded, so no value can add or override a
parameter), and the replies as dataclasses with ``from_json``/``to_json`` (:class:`PlanReply`,
:class:`GraphReply`, :class:`StatsReply`). Reading a reply checks its shape and raises
:class:`ReplyError` with one line, so a tool never fails deep inside on a foreign answer.

>>> selector("mopp/plan", {"start": 3, "goal": 17, "objectives": "distance,car"})
'mopp/plan?start=3;goal=17;objectives=distance,car'
>>> selector("mopp/plan", {"start": "3;goal=9", "goal": "a b"})
'mopp/plan?start=3%3Bgoal%3D9;goal=a%20b'
>>> plan_parameters({"start": 1, "goal": 2, "colour": "red"})
Traceback (most recent call last):
...
ValueError: unknown parameter(s) 'colour'; use start, goal, start_xy, goal_xy, start_latlon, goal_latlon, \
objectives, max_paths, all_paths, layer, thin
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote

# Every parameter of a plan query, in the order a selector lists them. ``start``/``goal``: keyframe ids;
# ``*_xy``: map positions ``X,Z`` (metres) answered with the nearest keyframe; ``*_latlon``: WGS84
# positions ``LAT,LON`` for a geo-referenced map; ``objectives``: subset and order; ``max_paths``;
# ``all_paths``: every path sharing an optimal cost vector; ``layer``: ``places`` or ``keyframes``;
# ``thin``: at most N clearly different routes.
PLAN_PARAMETERS: tuple[str, ...] = ("start", "goal", "start_xy", "goal_xy", "start_latlon", "goal_latlon",
                                    "objectives", "max_paths", "all_paths", "layer", "thin")
LAYERS: tuple[str, ...] = ("places", "keyframes")
MAX_THIN = 1000  # the largest ``thin`` the planner takes (a bigger set is not "a few clearly different routes")
GRAPH_SINCE = "since"  # mopp/graph?since=V: just the version when the map is still at version V
QUOTED = 40  # characters of a bad name or value quoted back in an error


class ReplyError(ValueError):
    """A reply that does not have the contract's shape; the message says what is wrong, in one line."""


def _shown(text: object) -> str:
    text = str(text)
    return repr(text if len(text) <= QUOTED else text[:QUOTED] + "...")


def escape(value: object) -> str:
    """A selector value, percent-encoded: everything but letters, digits, ``_.-~`` and the list separator ``,``.

    ``;`` (Zenoh's parameter separator), ``&``, ``=``, ``%`` and blanks are escaped, so a value can never
    add or override a parameter; the receiver decodes after splitting (shared/bus.py ``split_parameters``).
    A string that was not valid UTF-8 (a command-line argument) reaches the receiver as its own bytes.

    >>> escape("car,truck"), escape("1;2&3=4 %")
    ('car,truck', '1%3B2%263%3D4%20%25')
    """
    return quote(str(value), safe=",", errors="surrogateescape")


def selector(key: str, params: Mapping[str, object]) -> str:
    """``key?name=value;...`` with every value escaped (:func:`escape`); None values are left out."""
    given = [(name, value) for name, value in params.items() if value is not None]
    if not given:
        return key
    return f"{key}?{';'.join(f'{escape(name)}={escape(value)}' for name, value in given)}"


def plan_parameters(request: Mapping[str, object]) -> dict[str, str]:
    """A plan request's parameters as strings in :data:`PLAN_PARAMETERS` order; ValueError for an unknown name.

    Lists (a JSON body's ``"objectives": ["distance", "car"]``) are joined with ``,``; None is left out.

    >>> plan_parameters({"goal": 17, "start": 3, "objectives": ["distance", "car"], "thin": None})
    {'start': '3', 'goal': '17', 'objectives': 'distance,car'}
    """
    getall = getattr(request, "getall", None)  # a multi-valued query (aiohttp's): the planner refuses repeats too
    repeated = sorted(str(name) for name in set(request) if getall is not None and len(getall(name)) > 1)
    if repeated:
        raise ValueError(f"parameter(s) given more than once: {', '.join(_shown(r) for r in repeated[:5])}; "
                         "give each once")
    unknown = sorted(str(name) for name in set(request) - set(PLAN_PARAMETERS))
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(_shown(u) for u in unknown[:5])}; "
                         f"use {', '.join(PLAN_PARAMETERS)}")
    out = {}
    for name in PLAN_PARAMETERS:
        value = request.get(name)
        if value is None:
            continue
        if isinstance(value, bool):
            value = int(value)
        out[name] = ",".join(str(v) for v in value) if isinstance(value, (list, tuple)) else str(value)
    return out


def plan_selector(key: str, request: Mapping[str, object]) -> str:
    """The selector of a plan query on ``key`` (``KeySpace.plan``); ValueError for an unknown parameter.

    >>> plan_selector("car1/plan", {"start": 3, "goal": 17, "layer": "keyframes"})
    'car1/plan?start=3;goal=17;layer=keyframes'
    """
    return selector(key, plan_parameters(request))


def graph_selector(key: str, since: int | None = None) -> str:
    """The selector of a graph query on ``key``; with ``since`` the planner answers just the version if unchanged.

    >>> graph_selector("mopp/graph", 12)
    'mopp/graph?since=12'
    """
    return selector(key, {GRAPH_SINCE: None if since is None else int(since)})


def graph_since(params: Mapping[str, str]) -> int | None:
    """The ``since`` version of a graph query's parameters (None: not given); ValueError when it is no integer.

    >>> graph_since({"since": "7"}), graph_since({})
    (7, None)
    """
    text = params.get(GRAPH_SINCE)
    if text is None:
        return None
    if not (text.isascii() and text.lstrip("-").isdigit() and len(text) <= 20):
        raise ValueError(f"since must be a graph version (an integer), got {_shown(text)}")
    return int(text)


# --- reading JSON replies ----------------------------------------------------------------------


def _mapping(body: object, what: str) -> dict[str, Any]:
    if not isinstance(body, dict):
        raise ReplyError(f"{what}: expected a JSON object, got {type(body).__name__}")
    return body


def _integer(body: Mapping[str, Any], name: str, what: str, default: object = ...) -> Any:
    value = body.get(name, default)
    if value is ...:
        raise ReplyError(f"{what}: missing {name!r}")
    if value is not default and (not isinstance(value, int) or isinstance(value, bool)):
        raise ReplyError(f"{what}: {name!r} must be an integer, got {_shown(value)}")
    return value


def _list(body: Mapping[str, Any], name: str, what: str) -> list:
    value = body.get(name, [])
    if not isinstance(value, list):
        raise ReplyError(f"{what}: {name!r} must be a list, got {type(value).__name__}")
    return value


def _numbers(value: object, what: str) -> list[float]:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              for v in value):
        raise ReplyError(f"{what} must be a list of numbers, got {_shown(value)}")
    return value


def _ids(value: object, what: str) -> list[int]:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ReplyError(f"{what} must be a list of integer ids, got {_shown(value)}")
    return value


# --- mopp/plan -----------------------------------------------------------------------------------


@dataclass
class PlanPath:
    """One Pareto-optimal path: keyframe ids, its cost vector (one number per objective), and on the place
    layer the places and road segments it uses (None on the keyframe layer)."""

    nodes: list[int]
    cost: list[float]
    places: list[int] | None = None
    segments: list[int] | None = None

    @classmethod
    def from_json(cls, body: object) -> PlanPath:
        item = _mapping(body, "plan path")
        places, segments = item.get("places"), item.get("segments")
        return cls(_ids(item.get("nodes"), "a path's nodes"), _numbers(item.get("cost"), "a path's cost"),
                   None if places is None else _ids(places, "a path's places"),
                   None if segments is None else _ids(segments, "a path's segments"))

    def to_json(self) -> dict[str, Any]:
        if self.places is None and self.segments is None:
            return {"nodes": self.nodes, "cost": self.cost}
        return {"nodes": self.nodes, "places": self.places, "segments": self.segments, "cost": self.cost}


@dataclass
class PlanReply:
    """The planner's answer to ``mopp/plan``: the (possibly thinned) Pareto set and how it was found.

    ``graph`` is the map's size and version at the time (``version``, ``nodes``, ``edges``, ...);
    ``thinned_from`` the size of the complete set when ``thin`` was asked; ``pending_edges`` the
    keyframe edges on these paths whose counts have not arrived (counted as 0). ``payload`` is the
    reply's bytes as received, when a client read it (so a tool can pass it on without re-encoding).

    >>> reply = PlanReply.from_json({"start": 1, "goal": 4, "objectives": ["distance", "car"],
    ...                              "layer": "keyframes", "paths": [{"nodes": [1, 4], "cost": [5.0, 0]}],
    ...                              "complete": True, "graph": {"version": 3}})
    >>> reply.paths[0].cost, reply.graph_version
    ([5.0, 0], 3)
    >>> PlanReply.from_json({"start": 1})
    Traceback (most recent call last):
    ...
    shared.plan.ReplyError: plan reply: missing 'goal'
    """

    start: int
    goal: int
    objectives: list[str]
    layer: str
    paths: list[PlanPath]
    complete: bool = True
    thinned_from: int | None = None
    reason: str | None = None
    pending_edges: list[list[int]] = field(default_factory=list)
    graph: dict[str, Any] = field(default_factory=dict)
    elapsed_ms: float = 0.0
    search_ms: float = 0.0
    labels_expanded: int = 0
    payload: bytes | None = field(default=None, repr=False, compare=False)

    @property
    def graph_version(self) -> int | None:
        return self.graph.get("version")

    @classmethod
    def from_json(cls, body: object, payload: bytes | None = None) -> PlanReply:
        what = "plan reply"
        reply = _mapping(body, what)
        objectives = _list(reply, "objectives", what)
        if not all(isinstance(o, str) for o in objectives):
            raise ReplyError(f"{what}: objectives must be names")
        layer = reply.get("layer", "keyframes")
        if layer not in LAYERS:
            raise ReplyError(f"{what}: layer must be one of {', '.join(LAYERS)}, got {_shown(layer)}")
        return cls(
            start=_integer(reply, "start", what), goal=_integer(reply, "goal", what), objectives=objectives,
            layer=layer, paths=[PlanPath.from_json(p) for p in _list(reply, "paths", what)],
            complete=bool(reply.get("complete", True)),
            thinned_from=_integer(reply, "thinned_from", what, None),
            reason=reply.get("reason") if isinstance(reply.get("reason"), str) else None,
            pending_edges=[_ids(e, "a pending edge") for e in _list(reply, "pending_edges", what)],
            graph=_mapping(reply.get("graph", {}), f"{what} graph"),
            elapsed_ms=float(reply.get("elapsed_ms", 0.0)), search_ms=float(reply.get("search_ms", 0.0)),
            labels_expanded=int(reply.get("labels_expanded", 0)), payload=payload)

    def as_sent(self) -> dict[str, Any]:
        """The reply as the planner sent it (every field, also those this build does not read), when a client
        received it; else :meth:`to_json`. What ``mopp plan --json`` prints and the tools pass on."""
        return json.loads(self.payload) if self.payload is not None else self.to_json()

    def to_json(self) -> dict[str, Any]:
        return {
            "start": self.start, "goal": self.goal, "objectives": list(self.objectives), "layer": self.layer,
            "paths": [p.to_json() for p in self.paths], "complete": self.complete,
            "thinned_from": self.thinned_from, "reason": self.reason, "pending_edges": self.pending_edges,
            "graph": self.graph, "elapsed_ms": self.elapsed_ms, "search_ms": self.search_ms,
            "labels_expanded": self.labels_expanded,
        }


@dataclass
class PlanAnnouncement:
    """What the planner publishes on ``<namespace>/planner/plans`` (``KeySpace.planner_plans``) for every plan it
    answered, whoever asked: the request's parameters as given and the reply sent. The ROS 2 and Foxglove bridges
    forward these, so a plan asked with ``mopp plan``, ``z_get``, the web page or Foxglove reaches every view.

    >>> a = PlanAnnouncement({"start": "1", "goal": "4"}, PlanReply(1, 4, ["distance"], "keyframes",
    ...                      [PlanPath([1, 4], [5.0])]))
    >>> b = PlanAnnouncement.from_json(json.loads(json.dumps(a.to_json())))
    >>> b.request, b.reply.paths[0].nodes
    ({'start': '1', 'goal': '4'}, [1, 4])
    >>> PlanAnnouncement.from_json({"plan": {}})
    Traceback (most recent call last):
    ...
    shared.plan.ReplyError: plan announcement: missing 'request'
    """

    request: dict[str, str]
    reply: PlanReply

    @classmethod
    def from_json(cls, body: object) -> PlanAnnouncement:
        what = "plan announcement"
        item = _mapping(body, what)
        if "request" not in item:
            raise ReplyError(f"{what}: missing 'request'")
        request = _mapping(item["request"], f"{what} request")
        return cls({str(k): str(v) for k, v in request.items()}, PlanReply.from_json(item.get("plan")))

    @staticmethod
    def json_of(request: Mapping[str, str], reply: Mapping[str, Any]) -> dict[str, Any]:
        """The wire form from a request's parameters and the reply as sent."""
        return {"request": dict(request), "plan": dict(reply)}

    @staticmethod
    def encode(request: Mapping[str, str], reply_payload: bytes) -> bytes:
        """What the planner publishes: the reply's JSON bytes as sent, wrapped without decoding them again (a
        400-path Pareto set is not serialised twice).

        >>> PlanAnnouncement.encode({"start": "1"}, b'{"paths": []}')
        b'{"request": {"start": "1"}, "plan": {"paths": []}}'
        """
        return b'{"request": ' + json.dumps(dict(request)).encode() + b', "plan": ' + bytes(reply_payload) + b"}"

    def to_json(self) -> dict[str, Any]:
        return self.json_of(self.request, self.reply.to_json())


# --- mopp/graph ----------------------------------------------------------------------------------


@dataclass
class GraphReply:
    """The planner's answer to ``mopp/graph``: the keyframe layer (``nodes``, ``edges`` with ``costs``), the
    place layer (``places``: its own ``nodes``, ``edges``, ``segments``) and the landmarks (``vehicles``).

    ``unchanged`` is the answer to ``mopp/graph?since=V`` when the map is still at version V: then only
    ``version`` is set (``{"version": V, "unchanged": true}`` on the wire), so polling a city map is nearly
    free. ``body`` is the reply as received (what the tools draw and export), ``payload`` its bytes.

    >>> GraphReply.from_json({"version": 5, "unchanged": True}).unchanged
    True
    >>> g = GraphReply.from_json({"version": 2, "nodes": [{"id": 1, "position": [0, 0, 0]}], "edges": []})
    >>> g.version, len(g.nodes), g.places
    (2, 1, None)
    """

    version: int
    nodes: list[dict[str, Any]] = field(default_factory=list)
    edges: list[dict[str, Any]] = field(default_factory=list)
    places: dict[str, Any] | None = None
    vehicles: list[dict[str, Any]] = field(default_factory=list)
    unchanged: bool = False
    body: dict[str, Any] = field(default_factory=dict, repr=False)
    payload: bytes | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_json(cls, body: object, payload: bytes | None = None) -> GraphReply:
        what = "graph reply"
        reply = _mapping(body, what)
        version = _integer(reply, "version", what)
        if reply.get("unchanged") is True:
            return cls(version, unchanged=True, body=reply, payload=payload)
        nodes = _list(reply, "nodes", what)
        for node in nodes:
            if not isinstance(node, dict) or not isinstance(node.get("id"), int):
                raise ReplyError(f"{what}: every node needs an integer 'id', got {_shown(node)}")
        edges = _list(reply, "edges", what)
        if not all(isinstance(e, dict) for e in edges):
            raise ReplyError(f"{what}: every edge must be an object")
        places = reply.get("places")
        return cls(version, nodes, edges, _mapping(places, f"{what} places") if places is not None else None,
                   [v for v in _list(reply, "vehicles", what) if isinstance(v, dict)], body=reply, payload=payload)

    @staticmethod
    def unchanged_json(version: int) -> dict[str, Any]:
        """The wire form of an unchanged map (what the planner answers to ``since=version``)."""
        return {"version": int(version), "unchanged": True}

    def to_json(self) -> dict[str, Any]:
        if self.unchanged:
            return self.unchanged_json(self.version)
        if self.body:
            return self.body
        out: dict[str, Any] = {"version": self.version, "nodes": self.nodes, "edges": self.edges}
        if self.places is not None:
            out["places"] = self.places
        if self.vehicles:
            out["vehicles"] = self.vehicles
        return out


# --- mopp/stats/<service> ------------------------------------------------------------------------


@dataclass
class StatsReply:
    """One service's answer to ``mopp/stats/<service>``: who (``service``, ``pid``), for how long (``uptime_s``),
    its counters (messages received, rejected per key as ``rejected:<key>``, dropped, ...) and whatever else the
    service reports (``frames_seen``, the planner's ``graph``, ...) in ``extra``.

    >>> s = StatsReply.from_json({"service": "planner", "pid": 7, "uptime_s": 1.5,
    ...                           "counters": {"received": 3, "rejected:mopp/slam/loop": 1}, "graph": {}})
    >>> s.service, s.summary_counters(), sorted(s.extra)
    ('planner', {'received': 3}, ['graph'])
    """

    service: str
    pid: int | None = None
    uptime_s: float | None = None
    counters: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, body: object, key: str | None = None) -> StatsReply:
        """Any bus client may answer a stats query, so the reply is read defensively: counters that are not
        plain values are dropped, and a reply that is not an object, or whose ``service`` or ``counters`` have
        the wrong type, is a :class:`ReplyError`."""
        what = "stats reply"
        reply = dict(_mapping(body, what))
        service = reply.pop("service", None)
        if service is None and key is not None:
            service = str(key).rsplit("/", 1)[-1]
        if not isinstance(service, str) or not service:
            raise ReplyError(f"{what}: 'service' must be a name, got {_shown(service)}")
        counters = reply.pop("counters", {})
        if not isinstance(counters, dict):
            raise ReplyError(f"{what}: counters must be an object")
        counters = {str(k): v for k, v in counters.items() if isinstance(v, (int, float, str, bool, type(None)))}
        service = service[:QUOTED * 3]
        pid, uptime = reply.pop("pid", None), reply.pop("uptime_s", None)
        return cls(service, pid if isinstance(pid, int) else None,
                   float(uptime) if isinstance(uptime, (int, float)) else None, counters, reply)

    def summary_counters(self) -> dict[str, int]:
        """The counters without the per-key details (``rejected:<key>``, ``dropped:<key>``)."""
        return {k: v for k, v in self.counters.items() if ":" not in k}

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"service": self.service}
        if self.pid is not None:
            out["pid"] = self.pid
        if self.uptime_s is not None:
            out["uptime_s"] = self.uptime_s
        return {**out, "counters": self.counters, **self.extra}


__all__ = [
    "GRAPH_SINCE", "LAYERS", "MAX_THIN", "PLAN_PARAMETERS", "GraphReply", "PlanAnnouncement", "PlanPath",
    "PlanReply", "ReplyError", "StatsReply", "escape", "graph_selector", "graph_since", "plan_parameters",
    "plan_selector", "selector",
]
