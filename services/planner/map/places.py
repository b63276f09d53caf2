"""The place graph: keyframes of the same street merged into places, places joined into road segments.

The keyframe layer (graph.py) is a log of passes: each revisit adds a new chain, and a planner on it finds
one "Pareto path" per way of hopping between passes of the same street. This layer is a map of places
(docs/places.md has the reasons and the numbers):

1. **Places** (:meth:`PlaceGraph.add_keyframe`, incremental, in keyframe order). A keyframe joins the nearest
   existing place that lies within ``spacing`` metres *along* the place's driving axis and ``lateral`` metres
   *across* it, and whose axis is parallel or reversed to the keyframe's heading within ``heading_deg``;
   otherwise it starts a new place. So the first pass lays places down every few metres, and later passes in
   either direction snap to them; a parallel street 8 m away (``lateral`` < 8) and a crossing street
   (heading) keep their own places, except within ``any_heading_radius`` of a place's centre, where any
   heading joins it: the crossing point of two streets, and a corner that two passes took on slightly
   different lines, are one place. A verified loop closure between two keyframes of compatible heading also
   merges their places (union-find), so a late loop joins passes that drift had kept apart.
2. **Place edges** (:meth:`PlaceGraph.edges`). Each odometry step between keyframes of different places is a
   place edge (many passes, one edge); its length is the distance between the two place centres. An edge that
   only short-cuts two others (``a-c`` where ``a-b-c`` exists and is at most ``shortcut_ratio`` longer: a pass
   whose keyframes skipped a place) is dropped, so it cannot offer a false alternative; so is the weaker of two
   short parallel chains between the same two places (a corner two passes took on different lines). Places of crossing
   streets within ``junction_radius`` are joined by a *junction* edge where no drive turned, so the planner
   may turn there, unless the road already joins them within ``junction_detour`` times their distance (plus
   ``junction_radius``): a junction edge must never be a short bypass of a stretch of road.
3. **Segments** (:func:`contract_segments`). Chains of places with two neighbours contract into road
   segments between junctions and dead ends; a segment's costs are its length and the distinct landmarks along
   it. Paths are reported as places, their keyframes, and the segments they use.

Everything here is plain data over keyframe positions and headings; the landmark costs come from
landmarks.py.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class PlaceSettings:
    """Thresholds of the merge rules, in metres and degrees (docs/places.md)."""

    spacing: float = 3.0
    lateral: float = 4.5
    heading_deg: float = 35.0
    junction_radius: float = 6.0
    shortcut_ratio: float = 1.15
    loop_merge_radius: float = 8.0
    any_heading_radius: float = 2.0
    bubble_length: float = 25.0
    bubble_ratio: float = 2.0
    junction_detour: float = 2.0


@dataclass
class Place:
    """A place: its keyframes, their mean ground position, and its driving axis (a unit ground vector)."""

    id: int
    leader: tuple[float, float]  # where it was founded: the key of its grid cell
    axis: tuple[float, float]
    members: list[int] = field(default_factory=list)
    _sum: list[float] = field(default_factory=lambda: [0.0, 0.0])

    @property
    def centre(self) -> tuple[float, float]:
        n = max(1, len(self.members))
        return (self._sum[0] / n, self._sum[1] / n)

    def add(self, kf_id: int, position: tuple[float, float]) -> None:
        self.members.append(kf_id)
        self._sum[0] += position[0]
        self._sum[1] += position[1]


@dataclass(frozen=True)
class PlaceEdge:
    """An undirected place edge ``a < b``: kind ``road`` (driven) or ``junction`` (a turn nobody drove)."""

    a: int
    b: int
    kind: str
    length: float


class PlaceGraph:
    """Places built incrementally from keyframes (positions ``(x, z)`` and unit headings), plus loops.

    >>> g = PlaceGraph()
    >>> for i in range(5):                                 # first pass, heading +z, a keyframe every 4 m
    ...     _ = g.add_keyframe(i, (0.0, 4.0 * i), (0.0, 1.0), prev=i - 1 if i else None)
    >>> for j, i in enumerate(range(4, -1, -1)):          # second pass, reversed, 3.3 m to the side
    ...     _ = g.add_keyframe(10 + j, (3.3, 4.0 * i), (0.0, -1.0), prev=9 + j if j else None)
    >>> len(g.places), sorted({g.place_of(k) for k in range(10, 15)}) == sorted({g.place_of(k) for k in range(5)})
    (5, True)
    """

    def __init__(self, settings: PlaceSettings | None = None) -> None:
        self.settings = settings or PlaceSettings()
        self.places: dict[int, Place] = {}
        self._kf_place: dict[int, int] = {}
        self._parent: dict[int, int] = {}
        self._grid: dict[tuple[int, int], list[int]] = {}
        self._steps: list[tuple[int, int]] = []  # odometry steps (prev, kf) in arrival order
        self._headings: dict[int, tuple[float, float]] = {}
        self._positions: dict[int, tuple[float, float]] = {}
        self._cos = math.cos(math.radians(self.settings.heading_deg))
        self._cell = max(self.settings.spacing, self.settings.lateral) * 2.0

    # --- building ----------------------------------------------------------------------------------

    def add_keyframe(self, kf_id: int, position: tuple[float, float], heading: tuple[float, float],
                     prev: int | None = None) -> int:
        """Assign keyframe ``kf_id`` to a place (joining or founding one); returns the place id."""
        position = (float(position[0]), float(position[1]))
        heading = _unit(heading)
        self._positions[kf_id], self._headings[kf_id] = position, heading
        place_id = self._best_place(position, heading)
        if place_id is None:
            place_id = len(self._parent)
            self._parent[place_id] = place_id
            self.places[place_id] = Place(place_id, position, heading)
            self._grid.setdefault(self._cell_of(position), []).append(place_id)
        self.places[place_id].add(kf_id, position)
        self._kf_place[kf_id] = place_id
        if prev is not None and prev in self._kf_place:
            self._steps.append((prev, kf_id))
        return place_id

    def add_loop(self, a: int, b: int) -> bool:
        """A verified loop closure between keyframes ``a`` and ``b``: merge their places if they are compatible."""
        if a not in self._kf_place or b not in self._kf_place:
            return False
        pa, pb = self.place_of(a), self.place_of(b)
        if pa == pb:
            return False
        ha, hb = self._headings[a], self._headings[b]
        if abs(ha[0] * hb[0] + ha[1] * hb[1]) < self._cos:
            return False
        if math.dist(self.places[pa].centre, self.places[pb].centre) > self.settings.loop_merge_radius:
            return False
        self._union(pa, pb)
        return True

    def _best_place(self, position: tuple[float, float], heading: tuple[float, float]) -> int | None:
        s = self.settings
        cx, cz = self._cell_of(position)
        best, best_d = None, math.inf
        for dx in (-1, 0, 1):
            for dz in (-1, 0, 1):
                for pid in self._grid.get((cx + dx, cz + dz), ()):
                    root = self._find(pid)
                    place = self.places[root]
                    ax, az = place.axis
                    px, pz = place.centre
                    dx_, dz_ = position[0] - px, position[1] - pz
                    along, across = abs(dx_ * ax + dz_ * az), abs(dx_ * az - dz_ * ax)
                    if math.hypot(dx_, dz_) > s.any_heading_radius:  # farther: same street, same axis only
                        if abs(ax * heading[0] + az * heading[1]) < self._cos:
                            continue
                        if along > s.spacing or across > s.lateral:
                            continue
                    d = along * along + across * across
                    if d < best_d:
                        best, best_d = root, d
        return best

    def _cell_of(self, position: tuple[float, float]) -> tuple[int, int]:
        return (math.floor(position[0] / self._cell), math.floor(position[1] / self._cell))

    def _find(self, pid: int) -> int:
        while self._parent[pid] != pid:
            self._parent[pid] = self._parent[self._parent[pid]]
            pid = self._parent[pid]
        return pid

    def _union(self, a: int, b: int) -> None:
        keep, gone = (a, b) if len(self.places[a].members) >= len(self.places[b].members) else (b, a)
        self._parent[gone] = keep
        moved = self.places.pop(gone)
        for kf in moved.members:
            self.places[keep].add(kf, self._positions[kf])

    # --- reading -----------------------------------------------------------------------------------

    def place_of(self, kf_id: int) -> int:
        """The place of a keyframe (KeyError for an unknown keyframe)."""
        return self._find(self._kf_place[kf_id])

    def representative(self, place_id: int) -> int:
        """The member keyframe nearest to the place centre (lowest id on ties)."""
        place = self.places[place_id]
        c = place.centre
        return min(place.members, key=lambda k: (math.dist(self._positions[k], c), k))

    def step_places(self) -> list[tuple[int, int, int, int]]:
        """Every odometry step as ``(prev_kf, kf, place_of_prev, place_of_kf)``, in arrival order."""
        return [(a, b, self.place_of(a), self.place_of(b)) for a, b in self._steps]

    def edges(self) -> list[PlaceEdge]:
        """Road edges (driven place transitions, short-cuts dropped) plus junction edges (module docstring)."""
        centres = {pid: p.centre for pid, p in self.places.items()}
        pairs = {_key(pa, pb) for _, _, pa, pb in self.step_places() if pa != pb}
        neighbours: dict[int, set[int]] = {}
        for a, b in pairs:
            neighbours.setdefault(a, set()).add(b)
            neighbours.setdefault(b, set()).add(a)
        road = [(a, b) for a, b in sorted(pairs) if not self._is_shortcut(a, b, neighbours, centres)]
        road = self._without_bubbles(road, centres)
        neighbours = {}
        for a, b in road:
            neighbours.setdefault(a, set()).add(b)
            neighbours.setdefault(b, set()).add(a)
        edges = [PlaceEdge(a, b, "road", math.dist(centres[a], centres[b])) for a, b in road]
        edges += self._junction_edges(centres, neighbours)
        return edges

    def _without_bubbles(self, road: list[tuple[int, int]],
                         centres: Mapping[int, tuple[float, float]]) -> list[tuple[int, int]]:
        """Drop the weaker of two short parallel ways between the same two places (a *bubble*).

        Two passes that took a corner on lines more than ``lateral`` apart leave two ways from place ``a`` to
        place ``b``; both are the same piece of road, and planning on both would offer a false choice. Each
        chain of degree-2 places at most ``bubble_length`` long is checked, weakest first (fewest keyframes per
        place): if another way joins its two ends within ``bubble_ratio`` times its length, the chain is
        dropped (no real alternative route is that short: going round the smallest block is 50 m or more).
        """
        neighbours: dict[int, set[int]] = {}
        for a, b in road:
            neighbours.setdefault(a, set()).add(b)
            neighbours.setdefault(b, set()).add(a)
        chains = []
        for a in sorted(n for n, nb in neighbours.items() if len(nb) >= 3):
            for first in sorted(neighbours[a]):
                chain = self._chain(a, first, neighbours, centres)
                if chain is not None and a < chain[0]:
                    chains.append((chain[2], a, *chain))
        dropped: set[tuple[int, int]] = set()
        for _, a, b, length, _, inner, edges in sorted(chains):
            if any(e in dropped for e in edges):
                continue
            limit = self.settings.bubble_ratio * length
            if _road_distance(a, b, neighbours, centres, limit, banned=set(inner), banned_edges=set(edges)) <= limit:
                dropped.update(edges)
                for x, y in edges:
                    neighbours[x].discard(y)
                    neighbours[y].discard(x)
        return [e for e in road if e not in dropped]

    def _chain(self, start: int, first: int, neighbours: Mapping[int, set[int]],
               centres: Mapping[int, tuple[float, float]]):
        """Follow degree-2 places from ``start`` via ``first``.

        Returns (end place, length, keyframes per inner place, inner places, edges), or None for a ring or a
        chain longer than ``bubble_length``."""
        prev, here = start, first
        length = math.dist(centres[start], centres[first])
        edges = [_key(start, first)]
        inner: list[int] = []
        while len(neighbours[here]) == 2 and length <= self.settings.bubble_length:
            inner.append(here)
            (nxt,) = neighbours[here] - {prev}
            length += math.dist(centres[here], centres[nxt])
            edges.append(_key(here, nxt))
            prev, here = here, nxt
            if here == start:
                return None
        if length > self.settings.bubble_length or here == start:
            return None
        support = sum(len(self.places[p].members) for p in inner) / max(1, len(inner))
        return here, length, support, inner, edges

    def _is_shortcut(self, a: int, c: int, neighbours: Mapping[int, set[int]],
                     centres: Mapping[int, tuple[float, float]]) -> bool:
        direct = math.dist(centres[a], centres[c])
        for b in neighbours.get(a, set()) & neighbours.get(c, set()):
            if math.dist(centres[a], centres[b]) + math.dist(centres[b], centres[c]) <= \
                    self.settings.shortcut_ratio * direct:
                return True
        return False

    def _junction_edges(self, centres: Mapping[int, tuple[float, float]],
                        neighbours: Mapping[int, set[int]]) -> list[PlaceEdge]:
        ids = sorted(centres)
        if len(ids) < 2:
            return []
        points = np.array([centres[i] for i in ids])
        tree = cKDTree(points)
        out = []
        for i, j in sorted(tree.query_pairs(self.settings.junction_radius)):
            a, b = ids[i], ids[j]
            if b in neighbours.get(a, set()):
                continue
            ax, bx = self.places[a].axis, self.places[b].axis
            if abs(ax[0] * bx[0] + ax[1] * bx[1]) >= self._cos:
                continue  # parallel places are the same street or a parallel one: never a turn
            straight = math.dist(centres[a], centres[b])
            limit = self.settings.junction_detour * straight + self.settings.junction_radius
            if _road_distance(a, b, neighbours, centres, limit) > limit:
                out.append(PlaceEdge(a, b, "junction", straight))
        return out


def _road_distance(a: int, b: int, neighbours: Mapping[int, set[int]], centres: Mapping[int, tuple[float, float]],
                   limit: float, banned: set[int] | None = None,
                   banned_edges: set[tuple[int, int]] | None = None) -> float:
    """Shortest distance from place ``a`` to ``b`` along road edges, searched up to ``limit`` (inf beyond),
    avoiding the places in ``banned`` and the edges in ``banned_edges``."""
    import heapq

    banned, banned_edges = banned or set(), banned_edges or set()
    best = {a: 0.0}
    queue = [(0.0, a)]
    while queue:
        d, node = heapq.heappop(queue)
        if node == b:
            return d
        if d > best.get(node, math.inf) or d > limit:
            continue
        for n in neighbours.get(node, ()):
            if n in banned or _key(node, n) in banned_edges:
                continue
            nd = d + math.dist(centres[node], centres[n])
            if nd < best.get(n, math.inf) and nd <= limit:
                best[n] = nd
                heapq.heappush(queue, (nd, n))
    return math.inf


@dataclass(frozen=True)
class Segment:
    """A road segment: a chain of places between junctions or dead ends, and its place edges."""

    id: int
    places: tuple[int, ...]
    edges: tuple[tuple[int, int], ...]


def contract_segments(edges: Iterable[tuple[int, int]]) -> list[Segment]:
    """Chains of degree-2 places contracted into segments (each edge in exactly one segment).

    >>> [s.places for s in contract_segments([(0, 1), (1, 2), (2, 3), (2, 4)])]
    [(0, 1, 2), (2, 3), (2, 4)]
    """
    adjacency: dict[int, list[int]] = {}
    for a, b in edges:
        adjacency.setdefault(a, []).append(b)
        adjacency.setdefault(b, []).append(a)
    for nbrs in adjacency.values():
        nbrs.sort()
    seen: set[tuple[int, int]] = set()
    segments: list[Segment] = []

    def walk(start: int, nxt: int) -> None:
        chain, chain_edges, prev, here = [start], [], start, nxt
        while True:
            chain_edges.append(_key(prev, here))
            seen.add(_key(prev, here))
            chain.append(here)
            if len(adjacency[here]) != 2 or here == start:
                break
            following = [n for n in adjacency[here] if n != prev]
            if not following or _key(here, following[0]) in seen:
                break
            prev, here = here, following[0]
        segments.append(Segment(len(segments), tuple(chain), tuple(chain_edges)))

    for node in sorted(adjacency):  # segments start at junctions and dead ends
        if len(adjacency[node]) != 2:
            for n in adjacency[node]:
                if _key(node, n) not in seen:
                    walk(node, n)
    for node in sorted(adjacency):  # what is left are closed rings of degree-2 places
        for n in adjacency[node]:
            if _key(node, n) not in seen:
                walk(node, n)
    return segments


def heading_of(pose: Sequence[float]) -> tuple[float, float]:
    """Driving direction on the ground plane of a camera-to-world 3x4 pose (its optical axis, x and z)."""
    return _unit((pose[2], pose[10]))


class EdgeLocator:
    """The edge nearest to a ground point (point-to-segment distance) among ``edges`` between ``centres``.

    A KD-tree over the edge midpoints proposes the ``candidates`` nearest edges; the exact distance decides.

    >>> locator = EdgeLocator([(0, 1), (1, 2)], {0: (0.0, 0.0), 1: (10.0, 0.0), 2: (10.0, 10.0)})
    >>> locator.nearest((9.0, 6.0))
    1
    """

    def __init__(self, edges: Sequence[tuple[int, int]], centres: Mapping[int, tuple[float, float]],
                 candidates: int = 12) -> None:
        self.edges = list(edges)
        self.centres = centres
        self.candidates = min(candidates, len(self.edges))
        mids = np.array([((centres[a][0] + centres[b][0]) / 2, (centres[a][1] + centres[b][1]) / 2)
                         for a, b in self.edges]).reshape(-1, 2)
        self.tree = cKDTree(mids)

    def nearest_many(self, points: Sequence[tuple[float, float]]) -> list[int]:
        """:meth:`nearest` for many points at once (vectorised)."""
        if not len(points):
            return []
        pts = np.asarray(points, float).reshape(-1, 2)
        _, near = self.tree.query(pts, k=self.candidates)
        near = near.reshape(len(pts), -1)
        ends = np.array([(self.centres[a], self.centres[b]) for a, b in self.edges]).reshape(-1, 2, 2)
        a, b = ends[near, 0], ends[near, 1]  # (N, K, 2)
        ab = b - a
        length2 = np.einsum("nkd,nkd->nk", ab, ab)
        t = np.einsum("nkd,nkd->nk", pts[:, None, :] - a, ab) / np.where(length2 > 0, length2, 1.0)
        foot = a + np.clip(t, 0.0, 1.0)[..., None] * ab
        distance = np.linalg.norm(pts[:, None, :] - foot, axis=2)
        return near[np.arange(len(pts)), np.argmin(distance, axis=1)].astype(int).tolist()

    def nearest(self, point: tuple[float, float]) -> int:
        """Index into ``edges`` of the nearest edge."""
        _, near = self.tree.query(point, k=self.candidates)
        best, best_d = -1, math.inf
        for i in np.atleast_1d(near):
            a, b = self.edges[int(i)]
            d = _segment_distance(point, self.centres[a], self.centres[b])
            if d < best_d:
                best, best_d = int(i), d
        return best


def _segment_distance(p: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    ax, az, bx, bz = a[0], a[1], b[0], b[1]
    dx, dz = bx - ax, bz - az
    length2 = dx * dx + dz * dz
    t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - az) * dz) / length2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (az + t * dz))


def _unit(v: Sequence[float]) -> tuple[float, float]:
    n = math.hypot(v[0], v[1])
    return (1.0, 0.0) if n < 1e-12 else (float(v[0]) / n, float(v[1]) / n)


def _key(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a <= b else (b, a)
