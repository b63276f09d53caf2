"""``mopp export``: the map and plans as standard files GIS and graph tools open.

- ``mopp export geojson [--datum LAT,LON[,HEADING]] --out map.geojson`` writes the map as an RFC 7946
  FeatureCollection: keyframes (Point, ``layer: keyframe``), edges (LineString, ``layer: edge``, with
  ``kind`` and every cost), vehicles and places where the graph has them. ``--plan plan.json`` writes
  the plan instead: one LineString per Pareto path (``layer: path``, ``rank``, ``cost`` per objective,
  a ``stroke`` colour for viewers that follow the simplestyle convention).
- ``mopp export graphml --out map.graphml`` writes the graph as GraphML (undirected; node attributes
  x, y, z, frame_index; edge attributes kind, counts_known and one per objective), read by networkx,
  Gephi, yEd and igraph.

Without ``--datum`` the datum is the graph's own ``georeference`` (the planner fits it to the source's GNSS
fixes, docs/georeference.md); ``--datum`` overrides it. The graph comes from ``--graph graph.json`` (as
``mopp demo`` writes it) or, without that flag, from the planner's ``mopp/graph`` queryable; ``--plan -``
reads ``mopp plan --json`` from standard input.
Map metres become longitude/latitude through shared/geodesy.py (exact WGS84, no dependency).
"""

from __future__ import annotations

import argparse
import json
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mopp.client import PlannerClient, add_namespace_argument, keyspace_from_args
from shared.config import add_bus_arguments, bus_config_from_args
from shared.geodesy import Datum, DatumError, map_to_lonlat
from shared.runtime import run_async

PATH_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
                "#bcbd22", "#7f7f7f")
DIGITS = 8  # decimal degrees: ~1 mm, below any SLAM error


class ExportError(ValueError):
    """Input the exporter cannot use (the message says what is wrong)."""


# --- reading the planner's JSON ---------------------------------------------------------------


def node_positions(graph: dict) -> dict[int, list[float]]:
    """Keyframe id -> [x, y, z] map position; raises ExportError on a graph that is not MOPP's."""
    if not isinstance(graph, dict) or not isinstance(graph.get("nodes"), list):
        raise ExportError("not a MOPP graph: expected a JSON object with a 'nodes' list (mopp/graph)")
    positions = {}
    for node in graph["nodes"]:
        try:
            positions[int(node["id"])] = [float(v) for v in node["position"]][:3]
        except (KeyError, TypeError, ValueError):
            raise ExportError(f"graph node without an id and a 3-D position: {str(node)[:80]}") from None
    return positions


def graph_layers(graph: dict) -> dict[str, list[dict]]:
    """Optional layers of a graph reply: ``vehicles`` and ``places``/``segments`` (absent -> empty).

    The planner sends its place layer as ``places: {nodes, edges, segments}``; ``places`` are then its nodes
    (with positions) and ``segments`` its place edges, each with the place ids ``a``/``b`` it joins.
    """
    layers = graph.get("layers") if isinstance(graph.get("layers"), dict) else {}
    place_layer = graph.get("places")
    if isinstance(place_layer, dict):
        layers = {**layers, "places": place_layer.get("nodes", []), "segments": place_layer.get("edges", [])}
        graph = {k: v for k, v in graph.items() if k != "places"}
    found = {}
    for name in ("vehicles", "places", "segments"):
        items = graph.get(name, layers.get(name, []))
        found[name] = [item for item in items if isinstance(item, dict)] if isinstance(items, list) else []
    return found


def item_position(item: dict) -> list[float] | None:
    """[x, y, z] of a vehicle or place (``position`` of 3 numbers, or ``x``/``z`` on the ground)."""
    try:
        if "position" in item:
            values = [float(v) for v in item["position"]]
            return values[:3] if len(values) >= 3 else [values[0], 0.0, values[1]]
        return [float(item["x"]), float(item.get("y", 0.0)), float(item["z"])]
    except (KeyError, TypeError, ValueError, IndexError):
        return None


# --- GeoJSON ----------------------------------------------------------------------------------


def _lonlat(points: Iterable[list[float]], datum: Datum) -> list[list[float]]:
    array = np.asarray(list(points), dtype=np.float64).reshape(-1, 3)
    return [[round(lon, DIGITS), round(lat, DIGITS)] for lon, lat in map_to_lonlat(array, datum)]


def _feature(geometry_type: str, coordinates, properties: dict) -> dict:
    return {"type": "Feature", "geometry": {"type": geometry_type, "coordinates": coordinates},
            "properties": properties}


def map_geojson(graph: dict, datum: Datum) -> dict:
    """The map as a FeatureCollection (see the module docstring for the layers)."""
    positions = node_positions(graph)
    features = []
    ids = sorted(positions)
    for node_id, lonlat in zip(ids, _lonlat([positions[i] for i in ids], datum) if ids else []):
        features.append(_feature("Point", lonlat, {"layer": "keyframe", "id": node_id}))
    for edge in graph.get("edges", []):
        a, b = edge.get("a"), edge.get("b")
        if a not in positions or b not in positions:
            continue
        props = {"layer": "edge", "a": a, "b": b, "kind": edge.get("kind", ""),
                 "counts_known": edge.get("counts_known", True), **edge.get("costs", {})}
        features.append(_feature("LineString", _lonlat([positions[a], positions[b]], datum), props))
    layers = graph_layers(graph)
    for layer in ("vehicles", "places"):
        for item in layers[layer]:
            position = item_position(item)
            if position is not None:
                props = {"layer": layer[:-1], **{k: v for k, v in item.items() if k != "position"}}
                features.append(_feature("Point", _lonlat([position], datum)[0], props))
    places = {p.get("id"): item_position(p) for p in layers["places"]}
    for segment in layers["segments"]:
        ends = [places.get(segment.get(k)) for k in ("a", "b")]
        if all(e is not None for e in ends):
            features.append(_feature("LineString", _lonlat(ends, datum), {"layer": "segment", **segment}))
    return {"type": "FeatureCollection", "features": features, "mopp": _datum_member(datum, graph)}


def plan_geojson(plan: dict, graph: dict, datum: Datum) -> dict:
    """Each Pareto path of ``plan`` as a LineString along its keyframes' positions."""
    if not isinstance(plan, dict) or not isinstance(plan.get("paths"), list):
        raise ExportError("not a MOPP plan: expected a JSON object with a 'paths' list (mopp plan --json)")
    positions = node_positions(graph)
    objectives = plan.get("objectives", [])
    features = []
    for rank, path in enumerate(plan["paths"], 1):
        missing = [n for n in path.get("nodes", []) if n not in positions]
        if missing:
            raise ExportError(f"path {rank} passes keyframe {missing[0]}, which the graph does not have "
                              "(graph and plan from different maps?)")
        cost = dict(zip(objectives, path.get("cost", [])))
        features.append(_feature("LineString", _lonlat([positions[n] for n in path["nodes"]], datum),
                                 {"layer": "path", "rank": rank, "cost": cost, "nodes": path["nodes"],
                                  "stroke": PATH_COLOURS[(rank - 1) % len(PATH_COLOURS)]}))
    member = {**_datum_member(datum, graph), "start": plan.get("start"), "goal": plan.get("goal"),
              "objectives": objectives, "complete": plan.get("complete")}
    return {"type": "FeatureCollection", "features": features, "mopp": member}


def _datum_member(datum: Datum, graph: dict) -> dict:
    # A foreign member (RFC 7946 section 6.1): how these coordinates were made.
    fitted = graph.get("georeference") if isinstance(graph.get("georeference"), dict) else None
    source = "gnss" if fitted and graph_datum(graph) == datum else "given"
    return {"datum": {"latitude": datum.latitude, "longitude": datum.longitude, "heading": datum.heading,
                      "height": datum.height, "source": source,
                      **({"rms_m": fitted.get("rms_m"), "pairs": fitted.get("pairs")} if source == "gnss" else {})},
            "graph_version": graph.get("version")}


def graph_datum(graph: dict) -> Datum | None:
    """The datum the planner fitted to GNSS fixes (the graph's ``georeference``), None when it has none."""
    fitted = graph.get("georeference")
    if not isinstance(fitted, dict):
        return None
    try:
        datum = Datum(float(fitted["latitude"]), float(fitted["longitude"]), float(fitted.get("heading", 0.0)),
                      float(fitted.get("height", 0.0)))
    except (KeyError, TypeError, ValueError):
        raise ExportError("the graph's georeference is not LAT/LON/HEADING numbers") from None
    if not (-90 <= datum.latitude <= 90 and -180 <= datum.longitude <= 180) or not np.isfinite(datum.heading):
        raise ExportError("the graph's georeference lies outside valid coordinates")
    return datum


# --- GraphML ----------------------------------------------------------------------------------

GRAPHML_NS = "http://graphml.graphdrawing.org/xmlns"


def graphml_document(graph: dict) -> ET.ElementTree:
    """The graph as GraphML 1.0 (http://graphml.graphdrawing.org/specification.html)."""
    positions = node_positions(graph)
    objectives = [str(o) for o in graph.get("objectives", [])]
    for edge in graph.get("edges", []):
        objectives += [name for name in edge.get("costs", {}) if name not in objectives]
    root = ET.Element("graphml", {"xmlns": GRAPHML_NS})
    node_keys = [("x", "double"), ("y", "double"), ("z", "double"), ("frame_index", "int")]
    edge_keys = [("kind", "string"), ("counts_known", "boolean")] + [(name, "double") for name in objectives]
    for domain, entries in (("node", node_keys), ("edge", edge_keys)):
        for name, kind in entries:
            ET.SubElement(root, "key", {"id": f"{domain[0]}_{name}", "for": domain, "attr.name": name,
                                        "attr.type": kind})
    body = ET.SubElement(root, "graph", {"id": "mopp", "edgedefault": "undirected"})
    frames = {int(n["id"]): n.get("frame_index") for n in graph["nodes"]}
    for node_id in sorted(positions):
        element = ET.SubElement(body, "node", {"id": str(node_id)})
        for name, value in zip("xyz", positions[node_id]):
            ET.SubElement(element, "data", {"key": f"n_{name}"}).text = repr(float(value))
        if frames.get(node_id) is not None:
            ET.SubElement(element, "data", {"key": "n_frame_index"}).text = str(int(frames[node_id]))
    for i, edge in enumerate(graph.get("edges", [])):
        if edge.get("a") not in positions or edge.get("b") not in positions:
            continue
        element = ET.SubElement(body, "edge", {"id": f"e{i}", "source": str(edge["a"]), "target": str(edge["b"])})
        ET.SubElement(element, "data", {"key": "e_kind"}).text = str(edge.get("kind", ""))
        known = bool(edge.get("counts_known", True))
        ET.SubElement(element, "data", {"key": "e_counts_known"}).text = "true" if known else "false"
        for name, value in edge.get("costs", {}).items():
            ET.SubElement(element, "data", {"key": f"e_{name}"}).text = repr(float(value))
    ET.indent(root)
    return ET.ElementTree(root)


# --- command ----------------------------------------------------------------------------------


def read_json(path: str, what: str) -> dict:
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text()
    except OSError as exc:
        raise ExportError(f"cannot read the {what} file {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ExportError(f"the {what} file {path} is not JSON ({exc.msg} at line {exc.lineno})") from None


async def fetch_graph(args: argparse.Namespace) -> dict:
    from shared.bus import Bus
    from shared.plan import ReplyError

    config = bus_config_from_args(args)
    try:
        bus = await Bus.open(config)
    except Exception as exc:
        raise ExportError(f"cannot reach the router ({config.describe()}): {exc}") from None
    client = PlannerClient(bus, keyspace_from_args(args))
    try:
        graph = await client.graph(timeout_s=args.timeout)
    except ReplyError as exc:
        raise ExportError(str(exc)) from None
    finally:
        bus.close()
    if graph is None:
        raise ExportError(f"no planner answered {client.keys.graph} (is 'mopp up' running? or give --graph FILE)")
    return graph.body


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp export", description="The map and plans as GeoJSON or GraphML.")
    parser.add_argument("format", choices=("geojson", "graphml"))
    parser.add_argument("--out", required=True, help="output file")
    parser.add_argument("--graph", help="graph JSON file (default: ask the planner's mopp/graph)")
    parser.add_argument("--plan", help="geojson: write this plan (mopp plan --json; '-' = stdin) instead of the map")
    parser.add_argument("--datum", help="geojson: LAT,LON[,HEADING[,HEIGHT]] of the first camera (degrees; "
                                        "heading clockwise from north); default: the map's georeference "
                                        "from GNSS fixes")
    parser.add_argument("--timeout", type=float, default=10.0)
    add_bus_arguments(parser)
    add_namespace_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        datum = Datum.parse(args.datum) if args.datum else None
        graph = read_json(args.graph, "graph") if args.graph else run_async(fetch_graph(args))
        if args.format == "geojson" and datum is None:
            datum = graph_datum(graph) if isinstance(graph, dict) else None
            if datum is None:
                raise ExportError("the map is not georeferenced (no GNSS fixes from the source): give --datum "
                                  "LAT,LON[,HEADING], where the first camera stood")
        if args.format == "graphml":
            graphml_document(graph).write(args.out, encoding="utf-8", xml_declaration=True)
        else:
            document = plan_geojson(read_json(args.plan, "plan"), graph, datum) if args.plan \
                else map_geojson(graph, datum)
            Path(args.out).write_text(json.dumps(document, separators=(",", ":")))
    except (ExportError, DatumError) as exc:
        print(f"mopp export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mopp export: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(f"{args.format} written to {args.out}")
    return 0
