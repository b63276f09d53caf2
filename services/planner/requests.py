"""Plan requests: from selector parameters to a validated request, and from a search to the reply.

Pure functions over the map (no bus): the service calls :func:`parse_plan_request` and
:func:`plan_reply`; tests call them directly.

Parameters of ``mopp/plan`` (``;`` or ``&`` between them):
``start``/``goal`` keyframe ids, or ``start_xy``/``goal_xy`` map positions ``X,Z`` (metres, the first
camera's x right / z forward), or ``start_latlon``/``goal_latlon`` WGS84 ``LAT,LON`` (degrees; needs the
map's georeference from GNSS fixes, docs/georeference.md), each answered with the nearest keyframe;
``objectives`` subset and order (default ``distance,car,truck``); ``max_paths`` (default unlimited);
``all_paths=1`` lists every path sharing an optimal cost vector; ``layer=places`` (default: the place
graph, each parked object counted once, docs/places.md) or ``layer=keyframes`` (the keyframe log of
passes, the reference method); ``thin=N`` returns at most N clearly different routes (thinning.py)
instead of the complete set.

Values arrive percent-decoded (shared/bus.py ``split_parameters``; ``mopp plan`` escapes every
value) and stripped of surrounding blanks. Refused with a short, quoted error rather than guessed:
a parameter given twice, numbers that are not plain ASCII (``1_0``, ``٣``, ``３``), positions that
are not finite (``nan``, ``inf``, ``1e400``), ``all_paths`` other than 1/true/yes/0/false/no.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass

from services.planner.map.graph import MapGraph, UnknownObjectiveError
from services.planner.search.costgraph import CostGraph
from services.planner.search.kernelset import Kernels
from services.planner.search.pareto import ParetoResult, pareto_paths
from services.planner.search.thinning import thin_routes
from shared.messages import MAX_POSITION_M
from shared.plan import LAYERS, MAX_THIN, PLAN_PARAMETERS, GraphReply, PlanPath, PlanReply, graph_since

MAX_PATHS_LIMIT = 1_000_000
QUOTE = 40  # characters of a bad value quoted back in an error message


def _shown(text: str) -> str:
    return repr(text if len(text) <= QUOTE else text[:QUOTE] + "...")


KNOWN_PARAMETERS = frozenset(PLAN_PARAMETERS)  # the one list, shared/plan.py
ENDPOINT_FORMS = ("", "_xy", "_latlon")
MAX_LATLON_OFF_MAP_M = 250.0  # a lat/lon farther than this from every keyframe is a typo, not a place on the map
# ASCII only: Python's int()/float() also take "1_0", Arabic-Indic or full-width digits, which a
# selector should never mean silently.
INTEGER = re.compile(r"-?[0-9]+")
NUMBER = re.compile(r"[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?")
FLAGS = {"1": True, "true": True, "yes": True, "": True, "0": False, "false": False, "no": False}


class PlanRequestError(ValueError):
    """A plan request the planner cannot answer; the message says what to fix."""


@dataclass(frozen=True)
class PlanRequest:
    start: int
    goal: int
    objectives: tuple[str, ...]
    max_paths: int | None = None
    all_paths: bool = False
    layer: str = "places"
    thin: int | None = None


def parse_plan_request(params: Mapping[str, str], graph: MapGraph) -> PlanRequest:
    """Validate selector parameters against the current map; raise PlanRequestError.

    ``params`` is a dict, or the :class:`shared.bus.Parameters` of a query, whose ``repeated``
    names the parameters given more than once: those are refused (which one was meant?).
    """
    unknown = sorted(set(params) - KNOWN_PARAMETERS)
    if unknown:
        raise PlanRequestError(f"unknown parameter(s) {', '.join(_shown(u) for u in unknown[:5])}; "
                               f"use {', '.join(PLAN_PARAMETERS)}")
    repeated = getattr(params, "repeated", ())
    if repeated:
        raise PlanRequestError(f"parameter(s) given more than once: {', '.join(_shown(r) for r in repeated[:5])}; "
                               "give each once")
    start = _endpoint(params, "start", graph)
    goal = _endpoint(params, "goal", graph)
    objectives = _objectives(params.get("objectives"), graph)
    max_paths = None
    if "max_paths" in params:
        max_paths = _integer(params["max_paths"], "max_paths")
        if not 1 <= max_paths <= MAX_PATHS_LIMIT:
            raise PlanRequestError(f"max_paths must be between 1 and {MAX_PATHS_LIMIT}, got {_shown(str(max_paths))}")
    all_paths = FLAGS.get(params.get("all_paths", "0").lower())
    if all_paths is None:
        raise PlanRequestError(f"all_paths must be 1/true/yes or 0/false/no, got {_shown(params['all_paths'])}")
    layer = params.get("layer", "places")
    if layer not in LAYERS:
        raise PlanRequestError(f"layer must be one of {', '.join(LAYERS)}, got {_shown(layer)}")
    thin = None
    if "thin" in params:
        thin = _integer(params["thin"], "thin")
        if not 1 <= thin <= MAX_THIN:
            raise PlanRequestError(f"thin must be between 1 and {MAX_THIN}, got {_shown(str(thin))}")
    return PlanRequest(start, goal, objectives, max_paths, all_paths, layer, thin)


def _objectives(text: str | None, graph: MapGraph) -> tuple[str, ...]:
    if text is None:
        return graph.objectives
    names = [n.strip() for n in text.split(",") if n.strip()]
    twice = next((n for i, n in enumerate(names) if n in names[:i]), None)
    if twice is not None:  # checked here so that the error quotes the name, not the whole list
        raise PlanRequestError(f"objective {_shown(twice)} listed twice; give each objective once")
    try:
        return graph.resolve_objectives(names if names else [""])
    except UnknownObjectiveError as exc:
        raise PlanRequestError(str(exc)) from None


def _endpoint(params: dict[str, str], role: str, graph: MapGraph) -> int:
    given = [role + form for form in ENDPOINT_FORMS if role + form in params]
    if len(given) > 1:
        raise PlanRequestError(f"give one of {', '.join(given)}, not several")
    if not given:
        raise PlanRequestError(f"missing {role}: add {role}=<keyframe id> (or {role}_xy=X,Z, {role}_latlon=LAT,LON) "
                               "to the selector, e.g. mopp/plan?start=3;goal=17")
    by_id, by_xy = params.get(role), params.get(f"{role}_xy")
    if f"{role}_latlon" in params:
        return _latlon_endpoint(params[f"{role}_latlon"], f"{role}_latlon", graph)
    if by_xy is not None:
        x, z = _position(by_xy, f"{role}_xy")
        if not graph.keyframes:
            raise PlanRequestError("the map has no keyframes yet: replay a sequence first")
        return graph.nearest_keyframe(x, z)
    node = _integer(by_id, role)
    if node not in graph.keyframes:
        shown = str(node) if len(str(node)) <= QUOTE else _shown(str(node))
        known = sorted(graph.keyframes)
        span = f"keyframes {known[0]}..{known[-1]} ({len(known)} in all)" if known else "no keyframes yet"
        raise PlanRequestError(f"unknown {role} keyframe {shown}: the map has {span}")
    return node


def _latlon_endpoint(text: str, name: str, graph: MapGraph) -> int:
    from shared.geodesy import latlon_to_map_xz

    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(NUMBER.fullmatch(p) for p in parts):
        raise PlanRequestError(f"{name} must be two numbers LAT,LON (degrees), got {_shown(text)}")
    lat, lon = float(parts[0]), float(parts[1])
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise PlanRequestError(f"{name} must be a latitude in [-90, 90] and a longitude in [-180, 180], "
                               f"got {_shown(text)}")
    if not graph.keyframes:
        raise PlanRequestError("the map has no keyframes yet: replay a sequence first")
    georeference = graph.georeference
    if georeference is None:
        raise PlanRequestError(f"{name} needs a georeferenced map, and this one is not (no GNSS fixes, or too "
                               "few over too short a stretch): use the keyframe id or X,Z form")
    x, z = latlon_to_map_xz(lat, lon, georeference.datum)
    node = graph.nearest_keyframe(x, z)
    kx, _, kz = graph.keyframes[node].position
    off = math.hypot(kx - x, kz - z)
    if off > MAX_LATLON_OFF_MAP_M:
        raise PlanRequestError(f"{name} {_shown(text)} is {off:.0f} m from the nearest keyframe (more than "
                               f"{MAX_LATLON_OFF_MAP_M:.0f} m): not on this map")
    return node


def _integer(text: str, name: str) -> int:
    try:
        if not INTEGER.fullmatch(text):
            raise ValueError(text)
        return int(text)  # raises ValueError past Python's 4300-digit limit
    except ValueError:
        raise PlanRequestError(f"{name} must be an integer (ASCII digits), got {_shown(text)}") from None


def _position(text: str, name: str) -> tuple[float, float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(NUMBER.fullmatch(p) for p in parts):
        raise PlanRequestError(f"{name} must be two numbers X,Z (metres), got {_shown(text)}")
    x, z = float(parts[0]), float(parts[1])
    if not (math.isfinite(x) and math.isfinite(z)):  # 1e400 parses to inf
        raise PlanRequestError(f"{name} must be finite, got {_shown(text)}")
    if max(abs(x), abs(z)) > MAX_POSITION_M:  # the map's own bound; 1e155 squared overflows
        raise PlanRequestError(f"{name} must lie within +-{MAX_POSITION_M:g} m, got {_shown(text)}")
    return x, z


def graph_reply(graph: MapGraph, params: Mapping[str, str]) -> dict:
    """The answer to ``mopp/graph``: the whole map, or just its version when ``since`` names the current one
    (a poll of an unchanged map is then nearly free; shared/plan.py ``GraphReply``). PlanRequestError for a
    ``since`` that is not an integer.
    """
    try:
        since = graph_since(params)
    except ValueError as exc:
        raise PlanRequestError(str(exc)) from None
    graph.refresh_georeference()  # GNSS fixes alone may have moved it: then the version moved too
    if since is not None and since == graph.version:
        return GraphReply.unchanged_json(since)
    return graph.to_json()


def run_plan(graph: MapGraph, request: PlanRequest, *, backend: str = "auto") -> dict:
    """Search the Pareto set for ``request`` on ``graph`` and build the JSON reply."""
    started = time.perf_counter()
    result = search(search_inputs(graph, request), request, backend=backend)
    return plan_reply(graph, request, result, time.perf_counter() - started)


@dataclass(frozen=True)
class SearchInputs:
    """The compiled graph of the request's layer and the start and goal nodes in it."""

    cost_graph: CostGraph
    start: int
    goal: int


def search_inputs(graph: MapGraph, request: PlanRequest) -> SearchInputs:
    """The compiled graph to search (immutable: safe to search in another thread while the map changes)."""
    if request.layer == "keyframes":
        return SearchInputs(graph.cost_graph(request.objectives), request.start, request.goal)
    places = graph.places
    return SearchInputs(places.cost_graph(graph, request.objectives), places.place_of(graph, request.start),
                        places.place_of(graph, request.goal))


def search(inputs: SearchInputs, request: PlanRequest, *, backend: str = "auto",
           kernels: Kernels | None = None) -> ParetoResult:
    """The Pareto search alone (thread-safe: reads only the immutable compiled graph)."""
    return pareto_paths(inputs.cost_graph, inputs.start, inputs.goal, backend=backend,
                        all_paths=request.all_paths, max_paths=request.max_paths, kernels=kernels)


def plan_reply(graph: MapGraph, request: PlanRequest, result: ParetoResult, elapsed_s: float) -> dict:
    """The JSON reply (the contract's :class:`shared.plan.PlanReply`) of ``request``'s search ``result``."""
    paths = list(result.paths)
    complete_count = len(paths)
    if request.thin is not None:
        paths = [paths[i] for i in thin_routes([p.cost for p in paths], limit=request.thin)]
    if request.layer == "keyframes":
        described = [PlanPath(list(p.nodes), list(p.cost)) for p in paths]
        size = graph.size()
    else:
        described = [PlanPath(cost=list(p.cost), **graph.places.describe_path(graph, p.nodes, request.start,
                                                                              request.goal))
                     for p in paths]
        size = {**graph.size(), **graph.places.size(graph)}
    # The per-path scan is skipped in the usual case of a map whose counts have all arrived.
    pending = (sorted({e for path in described for e in graph.pending_edges(path.nodes)})
               if graph.pending_edges() else [])
    reason = result.reason
    if pending:
        note = f"{len(pending)} edge(s) on these paths have no vehicle counts yet (counted as 0)"
        reason = f"{reason}; {note}" if reason else note
    return PlanReply(
        start=request.start, goal=request.goal, objectives=list(request.objectives), layer=request.layer,
        paths=described, complete=result.complete,
        thinned_from=complete_count if request.thin is not None else None, reason=reason,
        pending_edges=[list(e) for e in pending], graph={"version": graph.version, **size},
        elapsed_ms=round(1000 * elapsed_s, 3), search_ms=round(1000 * result.elapsed_s, 3),
        labels_expanded=result.labels_expanded).to_json()
