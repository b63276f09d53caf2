"""The place layer of the map: places, segments and landmarks kept in step with the keyframe layer.

:class:`PlaceLayer` follows a :class:`~services.planner.map.graph.MapGraph`: new keyframes and loops extend the
place graph in place (only their neighbourhood changes); new optimised poses move every keyframe, so they
rebuild it (measured: bench/bench_places.py). Costs per place edge (objectives ``distance`` + counted
classes):

- ``distance``: the length of the edge (between place centres);
- each class: the landmarks of that class counted on the edge (each landmark on exactly one edge: the road
  edge nearest to it), plus the objects that are not landmarks (moving, unlocated) as the largest number seen
  on any single traversal of the edge, so repeated passes do not add up traffic.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from services.planner.map import objectives as declared
from services.planner.map.landmarks import (
    Landmark,
    LandmarkSettings,
    PlacedSighting,
    PoseTrack,
    SightingRecord,
    build_landmarks,
    place_sightings,
    transient_counts,
)
from services.planner.map.objectives import EdgeFacts, edge_costs
from services.planner.map.places import (
    EdgeLocator,
    PlaceEdge,
    PlaceGraph,
    PlaceSettings,
    Segment,
    contract_segments,
    heading_of,
)
from services.planner.search.costgraph import CostGraph


@dataclass
class PlaceView:
    """Everything derived for one map version: edges with costs, segments, landmarks."""

    version: int
    edges: list[PlaceEdge]
    costs: list[dict[str, float]]
    segment_of: dict[tuple[int, int], int]
    segments: list[Segment]
    landmarks: list[Landmark]
    moving: int
    unlocated: int


KEYFRAME, LOOP = 0, 1  # the kinds of canonical steps


def canonical_steps(keyframes: Mapping[int, object],
                    loops: Iterable[tuple[int, int]]) -> list[tuple[int, int, int, int]]:
    """The order the place graph is built in: ``(keyframe id, KEYFRAME, id, id)`` by id, each loop between two
    known keyframes as ``(later id, LOOP, a, b)`` right after its later keyframe (see :meth:`PlaceLayer.sync`).

    >>> canonical_steps({0: None, 1: None, 2: None}, {(0, 2), (0, 1), (1, 5)})
    [(0, 0, 0, 0), (1, 0, 1, 1), (1, 1, 0, 1), (2, 0, 2, 2), (2, 1, 0, 2)]
    """
    steps = [(k, KEYFRAME, k, k) for k in keyframes]
    steps += [(max(a, b), LOOP, a, b) for a, b in loops if a in keyframes and b in keyframes]
    return sorted(steps)


class PlaceLayer:
    """The place graph of a MapGraph, updated incrementally (see the module docstring)."""

    def __init__(self, settings: PlaceSettings | None = None, landmark_settings: LandmarkSettings | None = None):
        self.settings = settings or PlaceSettings()
        self.landmark_settings = landmark_settings or LandmarkSettings()
        self.places = PlaceGraph(self.settings)
        self._poses_version: int | None = None
        self._added: dict[int, tuple] = {}  # keyframe id -> pose it was placed with
        self._loops: set[tuple[int, int]] = set()
        self._applied: set[tuple[int, int, int, int]] = set()  # the canonical steps applied (see sync)
        self._last: tuple[int, int, int, int] = (-1, -1, -1, -1)  # the latest of them in canonical order
        self._view: PlaceView | None = None
        self._cost_cache: dict[tuple, CostGraph] = {}
        self.rebuilds = 0

    # --- keeping in step ---------------------------------------------------------------------------

    def sync(self, graph) -> None:
        """Bring the place graph up to ``graph``: the same place graph whatever the order the messages came in
        and whenever the map was read meanwhile (equal inputs give equal plans).

        The places are always built as from scratch in one canonical order (:func:`canonical_steps`): keyframes
        by id, each loop right after the later of its two keyframes. Extending the graph in place is that
        order only while everything new comes after everything applied; a keyframe or loop that arrives late
        (a loop is found in the back end after the next keyframe went out), new poses or a replaced keyframe
        rebuild it. Applied in arrival order instead, the places depended on when a query or a graph
        publication happened to read the map between two messages.
        """
        steps = canonical_steps(graph.keyframes, graph.loops)
        replaced = any(tuple(graph.keyframes[k].pose) != pose for k, pose in self._added.items()
                       if k in graph.keyframes) or any(k not in graph.keyframes for k in self._added)
        applied = self._applied
        if graph.poses_version != self._poses_version or replaced or \
                any(step <= self._last for step in steps if step not in applied):
            self.places = PlaceGraph(self.settings)
            self._added, self._loops, self._applied, self._last = {}, set(), set(), (-1, -1, -1, -1)
            self._poses_version = graph.poses_version
            self.rebuilds += 1
        prev_of = {b: a for a, b in graph.odometry}
        for step in steps:
            if step in self._applied:
                continue
            if step[1] == KEYFRAME:
                kf_id = step[0]
                kf = graph.keyframes[kf_id]
                x, _, z = kf.position
                prev = prev_of.get(kf_id)
                self.places.add_keyframe(kf_id, (x, z), heading_of(kf.pose), prev if prev in self._added else None)
                self._added[kf_id] = tuple(kf.pose)
            else:
                self.places.add_loop(step[2], step[3])
                self._loops.add((step[2], step[3]))
            self._applied.add(step)
            self._last = max(self._last, step)

    def view(self, graph) -> PlaceView:
        """Edges, costs, segments and landmarks for the current ``graph.version`` (cached)."""
        if self._view is not None and self._view.version == graph.version:
            return self._view
        self.sync(graph)
        edges = self.places.edges()
        classes = tuple(graph.settings.classes)
        placed = self._placed_sightings(graph)
        landmarks = build_landmarks(placed, self.landmark_settings)
        counted: list[dict[str, float]] = [{} for _ in edges]  # per place edge: objects of each class on it
        road = [i for i, e in enumerate(edges) if e.kind == "road"] or list(range(len(edges)))
        centres = {pid: p.centre for pid, p in self.places.places.items()}
        if edges:
            locator = EdgeLocator([(edges[i].a, edges[i].b) for i in road], centres)
            self._count_landmarks(landmarks, edges, road, locator, classes, counted)
            self._count_transients(graph, placed, classes, road, locator, counted)
        objectives = declared.objectives_for(classes)
        costs = [edge_costs(objectives, EdgeFacts(e.length, c)) for e, c in zip(edges, counted)]
        segments = contract_segments([(e.a, e.b) for e in edges])
        segment_of = {edge: s.id for s in segments for edge in s.edges}
        self._view = PlaceView(graph.version, edges, costs, segment_of, segments, landmarks,
                               moving=sum(1 for p in placed if p.moving),
                               unlocated=sum(1 for p in placed if p.position is None))
        self._cost_cache = {}
        return self._view

    def _placed_sightings(self, graph) -> list[PlacedSighting]:
        poses = PoseTrack((kf.frame_index, kf.pose) for kf in graph.keyframes.values())
        records = [SightingRecord.from_wire(item) for counts in graph.counts.values() for item in counts.sightings]
        return place_sightings(records, poses, self.landmark_settings)

    @staticmethod
    def _count_landmarks(landmarks, edges, road, locator: EdgeLocator, classes, counted) -> None:
        """Each landmark on its nearest road edge (and counted there when its class is an objective)."""
        nearest = locator.nearest_many([(lm.position[0], lm.position[2]) for lm in landmarks])
        for lm, k in zip(landmarks, nearest):
            edge = edges[road[k]]
            lm.edge = (edge.a, edge.b)
            if lm.cls in classes:
                counted[road[k]][lm.cls] = counted[road[k]].get(lm.cls, 0.0) + 1.0

    def _count_transients(self, graph, placed, classes, road, locator: EdgeLocator, counted) -> None:
        """Objects that are not landmarks: per place edge, the most seen on one traversal (module docstring)."""
        held = {edge: c.counts for edge, c in graph.counts.items()}
        left = transient_counts(held, placed, classes)
        best: dict[int, dict[str, int]] = {}
        run_edge, run_end, run = None, None, dict.fromkeys(classes, 0)
        steps = []
        for prev, kf, _, _ in self.places.step_places():
            extra = left.get((min(prev, kf), max(prev, kf))) or {}
            pa, pb = graph.keyframes[prev].position, graph.keyframes[kf].position
            steps.append((prev, kf, extra, ((pa[0] + pb[0]) / 2, (pa[2] + pb[2]) / 2)))
        nearest = locator.nearest_many([mid for *_, mid in steps])
        for (prev, kf, extra, _), k in zip(steps, nearest):
            k = road[k]
            # One traversal: consecutive steps of one drive on the same place edge.
            if k != run_edge or prev != run_end:
                run_edge, run = k, dict.fromkeys(classes, 0)
            run_end = kf
            if not any(extra.values()):
                continue
            for c in classes:
                run[c] += extra.get(c, 0)
            top = best.setdefault(k, dict.fromkeys(classes, 0))
            for c in classes:
                top[c] = max(top[c], run[c])
        for k, top in best.items():
            for c, n in top.items():
                counted[k][c] = counted[k].get(c, 0.0) + float(n)

    # --- planning ----------------------------------------------------------------------------------

    def place_of(self, graph, kf_id: int) -> int:
        self.sync(graph)
        return self.places.place_of(kf_id)

    def cost_graph(self, graph, objectives: tuple[str, ...]) -> CostGraph:
        """The compiled place graph over ``objectives`` (immutable; cached per map version)."""
        view = self.view(graph)
        key = (view.version, tuple(objectives))
        if key not in self._cost_cache:
            triples = [(e.a, e.b, [c[name] for name in objectives]) for e, c in zip(view.edges, view.costs)]
            self._cost_cache[key] = CostGraph.from_edges(triples, len(objectives), directed=False,
                                                         nodes=sorted(self.places.places))
        return self._cost_cache[key]

    def describe_path(self, graph, places: list[int], start: int | None = None, goal: int | None = None) -> dict:
        """A place path as keyframe ids, places and segments.

        The keyframes are the asked ``start`` and ``goal`` at the ends and each inner place's representative
        (its member nearest to the centre) between them, so a path starts and ends where it was asked to.
        """
        view = self.view(graph)
        segments: list[int] = []
        for a, b in zip(places, places[1:]):
            s = view.segment_of.get((min(a, b), max(a, b)))
            if s is not None and (not segments or segments[-1] != s):
                segments.append(s)
        nodes = [self.places.representative(p) for p in places]
        if start is not None:
            nodes[0] = start
        if goal is not None:
            nodes = nodes + [goal] if len(places) == 1 and goal != nodes[0] else nodes[:-1] + [goal]
        return {"nodes": nodes, "places": list(places), "segments": segments}

    def to_json(self, graph) -> dict:
        """The place layer for ``mopp/graph``: places, edges with costs, segments, and the vehicles list."""
        view = self.view(graph)
        cost_of = {(e.a, e.b): c for e, c in zip(view.edges, view.costs)}
        nodes = []
        for pid in sorted(self.places.places):
            place = self.places.places[pid]
            x, z = place.centre
            y = float(np.mean([graph.keyframes[k].position[1] for k in place.members]))
            nodes.append({"id": pid, "position": [round(x, 3), round(y, 3), round(z, 3)],
                          "keyframe": self.places.representative(pid), "keyframes": sorted(place.members)})
        segments = []
        for s in view.segments:
            total: dict[str, float] = {}
            for edge in s.edges:
                for name, v in cost_of[edge].items():
                    total[name] = total.get(name, 0.0) + v
            segments.append({"id": s.id, "places": list(s.places), "costs": total})
        return {
            "objectives": list(graph.objectives),
            "nodes": nodes,
            "edges": [{"a": e.a, "b": e.b, "kind": e.kind, "costs": c, "segment": view.segment_of.get((e.a, e.b))}
                      for e, c in zip(view.edges, view.costs)],
            "segments": segments,
            "moving_objects": view.moving,
            "unlocated_objects": view.unlocated,
        }

    def size(self, graph) -> dict:
        view = self.view(graph)
        return {"places": len(self.places.places), "place_edges": len(view.edges), "segments": len(view.segments),
                "landmarks": len(view.landmarks)}

