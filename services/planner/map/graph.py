"""The map the planner keeps: keyframes and the multi-weighted edges between them.

Edges and their costs (one cost per objective; objectives are ``distance`` then one per counted
vehicle class, e.g. ``car``, ``truck``):

- **odometry** ``prev -> id`` from each SLAM keyframe: the distance the camera travelled (SLAM's
  per-frame sum) and the detector's vehicle counts along it. Counts may arrive before or after the
  keyframe, and may be revised: the highest ``revision`` wins. An edge whose counts have not
  arrived yet costs 0 vehicles and is reported as *pending* in every plan.
- **loop** from SLAM's verified loop closures: the straight-line distance between the two
  keyframes' current poses, zero vehicles (the camera never drove along it).
- **proximity** (optional, on by default): for each keyframe, one edge to its nearest keyframe
  within ``proximity_radius`` metres that lies at least ``proximity_min_separation`` metres
  of route away (so that these edges join *revisits*, never shortcut the chain) and is not
  linked already. Euclidean distance, zero vehicles. Recomputed whenever poses change.
- **closest-to-last** (the reference work's single extra edge, off by default): from the last
  keyframe to its nearest keyframe that is not its neighbour.

The graph is undirected: a road driven once can be planned in both directions.
Everything here is plain data; services/planner/service.py wires it to the bus.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from services.planner.map import objectives as declared
from services.planner.map.gnss import GnssTrack, fit_map_georeference
from services.planner.map.objectives import DISTANCE, EdgeFacts, Objective, edge_costs
from services.planner.map.place_layer import PlaceLayer
from services.planner.map.settings import GraphSettings
from services.planner.search.costgraph import CostGraph
from shared.georeference import Georeference
from shared.messages import MAX_CLASSES, GnssFix, Sighting

EDGE_KINDS = ("odometry", "loop", "proximity", "closest")


class UnknownObjectiveError(ValueError):
    """An objective name the graph has no cost for."""


@dataclass
class MapKeyframe:
    """A node of the map: keyframe id, frame index, timestamp and camera-to-world pose (3x4)."""

    id: int
    frame_index: int
    timestamp: float
    pose: list[float]

    @property
    def position(self) -> tuple[float, float, float]:
        p = self.pose
        return (p[3], p[7], p[11])


@dataclass
class Counts:
    """Vehicle counts along one odometry edge, as the detector last reported them."""

    counts: dict[str, int]
    revision: int
    rule: str = ""
    frames_processed: int = 0
    frames_skipped: int = 0
    sightings: tuple[Sighting, ...] = ()  # EdgeCounts.sightings: the counted objects, for the landmarks


@dataclass
class MapEdge:
    """One edge as planned on: endpoints, kind, and its cost per objective."""

    a: int
    b: int
    kind: str
    costs: dict[str, float]
    counts_known: bool = True


@dataclass
class MapGraph:
    """Keyframes, odometry, loops and counts; derives the plannable edge list on demand."""

    settings: GraphSettings = field(default_factory=GraphSettings)
    keyframes: dict[int, MapKeyframe] = field(default_factory=dict)
    odometry: dict[tuple[int, int], float] = field(default_factory=dict)
    loops: set[tuple[int, int]] = field(default_factory=set)
    counts: dict[tuple[int, int], Counts] = field(default_factory=dict)
    poses_version: int = -1
    version: int = 0
    _edges_cache: tuple[int, list[MapEdge]] | None = field(default=None, repr=False)
    _cost_cache: dict[tuple[int, tuple[str, ...]], CostGraph] = field(default_factory=dict, repr=False)
    _places: PlaceLayer | None = field(default=None, repr=False)
    gnss: GnssTrack = field(default_factory=GnssTrack)
    _georeference_cache: tuple[tuple[int, int], Georeference | None] | None = field(default=None, repr=False)

    @property
    def places(self) -> PlaceLayer:
        """The place layer (places, segments, landmarks) derived from this keyframe layer."""
        if self._places is None:
            self._places = PlaceLayer()
        return self._places

    # --- updates (each bumps ``version``) ------------------------------------------------------

    def add_keyframe(self, kf: MapKeyframe, prev_id: int | None = None, distance: float = 0.0) -> bool:
        """Add (or replace) a keyframe and its odometry edge from ``prev_id``. True if anything changed."""
        old = self.keyframes.get(kf.id)
        changed = old != kf
        self.keyframes[kf.id] = kf
        if prev_id is not None and prev_id != kf.id:
            edge = _key(prev_id, kf.id)
            changed |= self.odometry.get(edge) != distance
            self.odometry[edge] = float(distance)
        return self._bump(changed)

    def add_loop(self, a: int, b: int) -> bool:
        edge = _key(a, b)
        if a == b or edge in self.loops:
            return False
        self.loops.add(edge)
        return self._bump(True)

    def set_counts(self, a: int, b: int, counts: Counts) -> bool:
        """Store counts for edge (a, b) unless an equal or newer revision is already held."""
        edge = _key(a, b)
        held = self.counts.get(edge)
        if held is not None and held.revision > counts.revision:
            return False
        if held == counts:
            return False
        self.counts[edge] = counts
        for name in counts.counts:
            # Capped: each class is an objective of every search, and 16 messages once made 227 of them.
            if name not in self.settings.classes and name != DISTANCE and len(self.settings.classes) < MAX_CLASSES:
                self.settings.classes = (*self.settings.classes, name)
        return self._bump(True)

    def set_poses(self, version: int, poses: dict[int, list[float]]) -> bool:
        """Replace keyframe poses with optimised ones (older versions are ignored)."""
        if version <= self.poses_version:
            return False
        self.poses_version = version
        for kf_id, pose in poses.items():
            if kf_id in self.keyframes:
                self.keyframes[kf_id].pose = list(pose)
        return self._bump(True)

    def add_fix(self, fix: GnssFix) -> bool:
        """Keep a GNSS fix (services/planner/map/gnss.py thins them); True if kept. The plannable graph is
        unchanged, so ``version`` is not bumped: the georeference is refitted from ``gnss.revision``."""
        return self.gnss.add(fix)

    @property
    def georeference(self) -> Georeference | None:
        """The map's datum fitted to the GNSS fixes (None without enough of them), cached per change."""
        return self.refresh_georeference()

    def refresh_georeference(self) -> Georeference | None:
        """Refit the datum if keyframes, poses or fixes changed since the last fit.

        Fixes do not bump ``version`` as they arrive (the plannable graph stays the same, and the compiled
        search graphs stay cached). But when fixes alone moved the fitted datum, the graph reply changed,
        so ``version`` is bumped here: a ``mopp/graph?since=V`` poller must not be told "unchanged".
        """
        stamp = (self.version, self.gnss.revision)
        if self._georeference_cache is not None and self._georeference_cache[0] == stamp:
            return self._georeference_cache[1]
        fitted = fit_map_georeference(self.keyframes.values(), self.gnss)
        previous = self._georeference_cache
        if previous is not None and previous[0][0] == self.version and _moved(previous[1], fitted):
            self._bump(True)
        self._georeference_cache = ((self.version, self.gnss.revision), fitted)
        return fitted

    def _bump(self, changed: bool) -> bool:
        if changed:
            self.version += 1
        return changed

    # --- derived edges -------------------------------------------------------------------------

    @property
    def objectives(self) -> tuple[str, ...]:
        """The objective names, in order (declared in :mod:`services.planner.map.objectives`)."""
        return tuple(o.name for o in declared.objectives_for(self.settings.classes))

    def edges(self) -> list[MapEdge]:
        """Every plannable edge with all its costs (cached per version)."""
        if self._edges_cache and self._edges_cache[0] == self.version:
            return self._edges_cache[1]
        objectives = declared.objectives_for(self.settings.classes)
        edges = [self._odometry_edge(a, b, d, objectives) for (a, b), d in sorted(self.odometry.items())]
        linked = set(self.odometry)
        for a, b in sorted(self.loops):
            if a in self.keyframes and b in self.keyframes:
                edges.append(self._free_edge(a, b, "loop", objectives))
                linked.add((a, b))
        for a, b, kind in self._extra_pairs(linked):
            edges.append(self._free_edge(a, b, kind, objectives))
        self._edges_cache = (self.version, edges)
        return edges

    def _odometry_edge(self, a: int, b: int, distance: float, objectives: tuple[Objective, ...]) -> MapEdge:
        """The driven edge: SLAM's travelled distance, and the detector's counts once they arrive."""
        held = self.counts.get((a, b))
        facts = EdgeFacts(distance, held.counts if held else {})
        return MapEdge(a, b, "odometry", edge_costs(objectives, facts), counts_known=held is not None)

    def _free_edge(self, a: int, b: int, kind: str, objectives: tuple[Objective, ...]) -> MapEdge:
        """An edge never driven along: the straight distance, nothing counted."""
        return MapEdge(a, b, kind, edge_costs(objectives, EdgeFacts(self.straight_distance(a, b))))

    def straight_distance(self, a: int, b: int) -> float:
        pa, pb = self.keyframes[a].position, self.keyframes[b].position
        return math.dist(pa, pb)

    def _extra_pairs(self, linked: set[tuple[int, int]]) -> Iterable[tuple[int, int, str]]:
        ids = sorted(self.keyframes)
        if len(ids) < 3:
            return []
        positions = np.array([self.keyframes[i].position for i in ids])
        route = self._route_positions(ids)
        pairs: list[tuple[int, int, str]] = []
        taken = set(linked)
        s = self.settings
        if s.proximity:
            tree = cKDTree(positions)
            for i, near in enumerate(tree.query_ball_point(positions, s.proximity_radius)):
                best = None
                for j in near:
                    if abs(route[i] - route[j]) < s.proximity_min_separation:
                        continue
                    d = float(np.linalg.norm(positions[i] - positions[j]))
                    if best is None or d < best[0]:
                        best = (d, j)
                if best is not None:
                    edge = _key(ids[i], ids[best[1]])
                    if edge not in taken:
                        taken.add(edge)
                        pairs.append((*edge, "proximity"))
        if s.closest_to_last:
            last = len(ids) - 1
            d = np.linalg.norm(positions - positions[last], axis=1)
            d[max(0, last - 1):] = np.inf  # not itself, not its chain neighbour
            j = int(np.argmin(d))
            edge = _key(ids[j], ids[last])
            if np.isfinite(d[j]) and edge not in taken:
                pairs.append((*edge, "closest"))
        return pairs

    def _route_positions(self, ids: list[int]) -> np.ndarray:
        """Distance along the driven route of each keyframe (cumulative odometry, by id order)."""
        route = np.zeros(len(ids))
        for k in range(1, len(ids)):
            step = self.odometry.get(_key(ids[k - 1], ids[k]))
            if step is None:  # a gap in the chain: count the straight line
                step = self.straight_distance(ids[k - 1], ids[k])
            route[k] = route[k - 1] + step
        return route

    # --- planning views --------------------------------------------------------------------------

    def resolve_objectives(self, names: Iterable[str] | None) -> tuple[str, ...]:
        """Validate a requested objective subset/order (default: all objectives)."""
        if names is None:
            return self.objectives
        chosen = tuple(n.strip() for n in names if n.strip())
        if not chosen:
            raise UnknownObjectiveError("objectives is empty; give e.g. objectives=distance,car,truck")
        unknown = [n for n in chosen if n not in self.objectives]
        if unknown:
            shown = ", ".join(n if len(n) <= 40 else n[:40] + "..." for n in unknown[:5])
            raise UnknownObjectiveError(f"unknown objective(s) {shown}; "
                                        f"this map has {', '.join(self.objectives)}")
        if len(set(chosen)) != len(chosen):
            raise UnknownObjectiveError(f"objective listed twice in {','.join(chosen)[:200]}")
        return chosen

    def cost_graph(self, objectives: tuple[str, ...]) -> CostGraph:
        """The compiled graph for the Pareto search over ``objectives`` (in that order), cached per version.

        The result is immutable: a search may run on it in another thread while the map changes.
        """
        cache_key = (self.version, tuple(objectives))
        if cache_key not in self._cost_cache:
            triples = [(e.a, e.b, [e.costs[name] for name in objectives]) for e in self.edges()]
            compiled = CostGraph.from_edges(triples, len(objectives), directed=False, nodes=sorted(self.keyframes))
            self._cost_cache = {k: v for k, v in self._cost_cache.items() if k[0] == self.version}
            self._cost_cache[cache_key] = compiled
        return self._cost_cache[cache_key]

    def pending_edges(self, nodes: Iterable[int] | None = None) -> list[tuple[int, int]]:
        """Odometry edges (optionally: on a node sequence) whose counts have not arrived."""
        if nodes is None:
            return sorted(e for e in self.odometry if e not in self.counts)
        seq = list(nodes)
        return [e for e in map(_key, seq, seq[1:]) if e in self.odometry and e not in self.counts]

    def nearest_keyframe(self, x: float, z: float) -> int:
        """The keyframe nearest to map position (x, z) (camera x right, z forward; y is height)."""
        if not self.keyframes:
            raise KeyError("the map has no keyframes yet")
        return min(self.keyframes.values(),
                   key=lambda kf: (kf.position[0] - x) ** 2 + (kf.position[2] - z) ** 2).id

    def to_json(self, layers: bool = True) -> dict:
        """The graph for ``mopp/graph`` and for pictures: the keyframe layer's nodes and edges with costs,
        then (``layers``) the place layer under ``places`` and its landmarks under ``vehicles``."""
        out = self._keyframe_json()
        if layers:
            out["places"] = self.places.to_json(self)
            out["vehicles"] = [lm.as_json() for lm in self.places.view(self).landmarks]
        return out

    def _keyframe_json(self) -> dict:
        return {
            "version": self.version,
            "poses_version": self.poses_version,
            "objectives": list(self.objectives),
            "settings": dataclasses.asdict(self.settings),
            "nodes": [{"id": kf.id, "frame_index": kf.frame_index, "timestamp": kf.timestamp,
                       "position": list(kf.position), "pose": list(kf.pose)}
                      for kf in sorted(self.keyframes.values(), key=lambda k: k.id)],
            "edges": [{"a": e.a, "b": e.b, "kind": e.kind, "costs": e.costs, "counts_known": e.counts_known}
                      for e in self.edges()],
            # The map-to-WGS84 datum (docs/georeference.md), None until GNSS fixes span enough of the map.
            "georeference": georeference.as_json() if (georeference := self.georeference) else None,
            "gnss": self.gnss.as_json(),
        }

    def size(self) -> dict:
        kinds: dict[str, int] = {}
        for e in self.edges():
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        return {"nodes": len(self.keyframes), "edges": sum(kinds.values()), "by_kind": kinds}


def _moved(before: Georeference | None, after: Georeference | None) -> bool:
    """Whether a refit changed the datum by more than a centimetre or a thousandth of a degree (or appeared)."""
    if before is None or after is None:
        return (before is None) != (after is None)
    a, b = before.datum, after.datum
    metres_per_degree = 111_320.0
    return (abs(a.latitude - b.latitude) * metres_per_degree > 0.01
            or abs(a.longitude - b.longitude) * metres_per_degree * math.cos(math.radians(a.latitude)) > 0.01
            or abs((a.heading - b.heading + 180.0) % 360.0 - 180.0) > 0.001 or before.pairs != after.pairs)


def _key(a: int, b: int) -> tuple[int, int]:
    """Undirected edge key: the smaller id first."""
    a, b = int(a), int(b)
    return (a, b) if a <= b else (b, a)


def cost_graph_from_json(graph: dict, objectives: Iterable[str] | None = None) -> CostGraph:
    """The compiled graph of a ``mopp/graph`` reply (for offline checks and tools)."""
    names = tuple(objectives) if objectives is not None else tuple(graph["objectives"])
    triples = [(e["a"], e["b"], [float(e["costs"][n]) for n in names]) for e in graph["edges"]]
    return CostGraph.from_edges(triples, len(names), directed=False, nodes=[n["id"] for n in graph["nodes"]])
