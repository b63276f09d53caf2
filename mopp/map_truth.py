"""A learned map against the synthetic town's ground truth: objects counted, landmark positions, sizes.

Pure functions over the JSON of ``mopp/graph`` and a synthetic sequence's ``vehicles.json`` (which lists every
vehicle with its true position and, per frame, the visible ones with their boxes):

- :func:`distinct_truth`: vehicles recognisable at least once along the drive (the same visibility rule as
  :mod:`mopp.synth.truth`), per class: what a map of places should count;
- :func:`per_pass_truth`: the same, once per pass (what a log of passes counts at best);
- :func:`map_totals`: what a layer of the map counts, per class (the sum of its edges' costs);
- :func:`landmark_errors`: each landmark's distance to the nearest true vehicle of its class (ground plane).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from mopp.synth.truth import countable_frames, passes

MIN_FRAMES = 3  # as the tracker: a vehicle seen on fewer frames is not counted
MAX_GAP = 10


def _recognised(vehicles_json: dict) -> dict[int, list[list]]:
    """Vehicle id -> its passes that a tracker can count (at least MIN_FRAMES countable frames)."""
    out = {}
    for vid, frames in countable_frames(vehicles_json).items():
        kept = [p for p in passes(frames, MAX_GAP) if len(p) >= MIN_FRAMES]
        if kept:
            out[vid] = kept
    return out


def _true_class(vehicles_json: dict) -> dict[int, str]:
    return {int(v["id"]): v["class"] for v in vehicles_json["vehicles"]}


def distinct_truth(vehicles_json: dict, classes: Sequence[str] = ("car", "truck")) -> dict[str, int]:
    """Distinct vehicles per class that the drive passes recognisably at least once."""
    cls_of = _true_class(vehicles_json)
    out = dict.fromkeys(classes, 0)
    for vid in _recognised(vehicles_json):
        if cls_of.get(vid) in out:
            out[cls_of[vid]] += 1
    return out


def per_pass_truth(vehicles_json: dict, classes: Sequence[str] = ("car", "truck")) -> dict[str, int]:
    """Vehicles per class counted once per recognisable pass."""
    cls_of = _true_class(vehicles_json)
    out = dict.fromkeys(classes, 0)
    for vid, kept in _recognised(vehicles_json).items():
        if cls_of.get(vid) in out:
            out[cls_of[vid]] += len(kept)
    return out


def map_totals(layer: dict, classes: Sequence[str] = ("car", "truck")) -> dict[str, int]:
    """What a layer of ``mopp/graph`` (the top level for keyframes, ``["places"]`` for places) counts."""
    out = dict.fromkeys(classes, 0.0)
    for edge in layer["edges"]:
        for c in classes:
            out[c] += float(edge["costs"].get(c, 0.0))
    return {c: int(round(v)) for c, v in out.items()}


def landmark_errors(graph: dict, vehicles_json: dict) -> list[float]:
    """Ground-plane distance of each landmark to the nearest true vehicle of its class (metres).

    >>> truth = {"vehicles": [{"id": 1, "class": "car", "position": [3.0, 1.6, 4.0]}]}
    >>> landmark_errors({"vehicles": [{"class": "car", "position": [0.0, 1.0, 0.0]}]}, truth)
    [5.0]
    """
    by_class: dict[str, list[tuple[float, float]]] = {}
    for v in vehicles_json["vehicles"]:
        by_class.setdefault(v["class"], []).append((v["position"][0], v["position"][2]))
    errors = []
    for lm in graph.get("vehicles", []):
        candidates = by_class.get(lm["class"], [])
        if candidates:
            x, z = lm["position"][0], lm["position"][2]
            errors.append(min(math.hypot(x - cx, z - cz) for cx, cz in candidates))
    return errors


def fused_truth_matches(graph: dict, vehicles_json: dict, radius: float = 3.0) -> dict[str, int]:
    """How many landmarks lie within ``radius`` of a true vehicle of their class, and how many true
    vehicles were matched by two or more landmarks (counted twice)."""
    by_class: dict[str, list[tuple[int, float, float]]] = {}
    for v in vehicles_json["vehicles"]:
        by_class.setdefault(v["class"], []).append((int(v["id"]), v["position"][0], v["position"][2]))
    hits: dict[int, int] = {}
    near = 0
    for lm in graph.get("vehicles", []):
        x, z = lm["position"][0], lm["position"][2]
        best = min(((math.hypot(x - cx, z - cz), vid) for vid, cx, cz in by_class.get(lm["class"], [])),
                   default=(math.inf, -1))
        if best[0] <= radius:
            near += 1
            hits[best[1]] = hits.get(best[1], 0) + 1
    return {"landmarks_near_truth": near, "truth_matched": len(hits),
            "truth_matched_twice": sum(1 for n in hits.values() if n > 1)}


# --- the true street network ------------------------------------------------------------------------


def true_streets(sequence_dir) -> list[list[tuple[float, float]]]:
    """The street centrelines of a synthetic sequence: streets.json, or rebuilt from its manifest."""
    import json
    from pathlib import Path

    folder = Path(sequence_dir)
    if (folder / "streets.json").is_file():
        return [[tuple(p) for p in street] for street in json.loads((folder / "streets.json").read_text())["streets"]]
    from mopp.synth.writer import SynthParams, build_routes

    params = json.loads((folder / "manifest.json").read_text())["params"]
    town_route, _ = build_routes(SynthParams(**params))
    return [[(float(x), float(z)) for x, z in street] for street in town_route.streets]


def true_street_graph(streets: Sequence[Sequence[tuple[float, float]]], vehicles_json: dict,
                      classes: Sequence[str] = ("car", "truck"), spacing: float = 3.0,
                      junction_radius: float = 7.0) -> tuple[list[tuple[int, int, list[float]]], dict]:
    """The true street network as a cost graph: nodes every ``spacing`` metres along each street, edges
    along streets, junction edges between streets whose nodes come within ``junction_radius``, and every
    recognised vehicle counted once on the street edge nearest to it. Returns (edges (a, b, costs), positions).
    """
    import numpy as np
    from scipy.spatial import cKDTree

    positions: dict[int, tuple[float, float]] = {}
    edges: dict[tuple[int, int], list[float]] = {}
    owner: dict[int, int] = {}
    for s_id, street in enumerate(streets):
        pts = np.asarray(street, float)
        arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
        stations = np.arange(0.0, arc[-1] + 1e-9, spacing)
        if stations[-1] < arc[-1]:
            stations = np.append(stations, arc[-1])
        ids = []
        for d in stations:
            nid = len(positions)
            positions[nid] = (float(np.interp(d, arc, pts[:, 0])), float(np.interp(d, arc, pts[:, 1])))
            owner[nid] = s_id
            ids.append(nid)
        for a, b in zip(ids, ids[1:]):
            edges[(a, b)] = [math.dist(positions[a], positions[b]), *[0.0] * len(classes)]
    ids = sorted(positions)
    tree = cKDTree(np.array([positions[i] for i in ids]))
    for i, j in tree.query_pairs(junction_radius):
        a, b = ids[i], ids[j]
        if owner[a] != owner[b] and (a, b) not in edges:
            edges[(a, b)] = [math.dist(positions[a], positions[b]), *[0.0] * len(classes)]
    street_edges = [e for e in edges if owner[e[0]] == owner[e[1]]]
    mids = np.array([[(positions[a][0] + positions[b][0]) / 2, (positions[a][1] + positions[b][1]) / 2]
                     for a, b in street_edges])
    mid_tree = cKDTree(mids)
    cls_of = _true_class(vehicles_json)
    where = {int(v["id"]): (v["position"][0], v["position"][2]) for v in vehicles_json["vehicles"]}
    for vid in _recognised(vehicles_json):
        if cls_of.get(vid) in classes:
            _, k = mid_tree.query(where[vid])
            edges[street_edges[int(k)]][1 + list(classes).index(cls_of[vid])] += 1.0
    return [(a, b, c) for (a, b), c in edges.items()], positions
