"""``mopp export``: the map and plans as standard files GIS and graph tools open.

- ``mopp export geojson [--datum LAT,LON[,HEADING]] --out map.geojson`` writes the map as an RFC 7946
  FeatureCollection: keyframes (Point, ``layer: keyframe``), edges (LineString, ``layer: edge``, with
  ``kind`` and every cost), vehicles and places where the graph has them. ``--plan-file plan.json`` writes
  the plan instead: one LineString per Pareto path (``layer: path``, ``rank``, one property per objective,
  a ``stroke`` colour for viewers that follow the simplestyle convention). Properties are flat
  (:func:`flat_properties`): costs become one property per objective, any other object ``name_key``
  properties, so QGIS and ogr2ogr give every value its own typed column instead of one opaque string.
- ``mopp export graphml --out map.graphml`` writes both layers of the map as one undirected GraphML graph,
  each node and edge with a ``layer`` attribute: keyframes (x, y, z, frame_index, timestamp) and their edges
  (kind, counts_known, one attribute per objective); places (``place:<id>``: x, y, z, keyframe, keyframes)
  with ``membership`` edges to their keyframes and place edges with costs; segments as edges between their
  end places (places, summed costs); landmarks (``landmark:<id>``: class, frames, sightings) with
  ``counted_on`` edges to the places they are counted between. Read by networkx, Gephi, yEd and igraph,
  and by :func:`read_graphml` here (standard library).

Without ``--datum`` the datum is the graph's own ``georeference`` (the planner fits it to the source's GNSS
fixes, docs/georeference.md); ``--datum`` overrides it. The graph comes from ``--graph graph.json`` (as
``mopp demo`` writes it) or, without that flag, from the planner's ``mopp/graph`` queryable; ``--plan-file -``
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

from mopp.client import PlannerClient, keyspace_from_args
from mopp.options.export import build_parser
from mopp.palette import ROUTE_COLOURS
from shared.config import bus_config_from_args
from shared.geodesy import Datum, DatumError, map_to_lonlat
from shared.runtime import run_async

# The web page's route colours (mopp/palette.py), so a plan opened in a GIS shows each route in its page colour.
PATH_COLOURS = ROUTE_COLOURS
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


def _scalar(value: object) -> bool:
    return value is None or isinstance(value, (str, int, float, bool))


def flat_properties(properties: dict, prefix: str = "") -> dict:
    """GeoJSON properties without nested objects, which GIS tools show as one opaque string.

    ``costs`` (a cost per objective) becomes one property per objective, as on the planner's edges; any
    other object becomes ``name_key`` properties; a list of numbers or of strings stays a list (GDAL's
    IntegerList, RealList, StringList); any other list becomes its JSON text.

    >>> flat_properties({"layer": "segment", "costs": {"distance": 30.0, "car": 3}, "places": [0, 1],
    ...                  "gnss": {"fix": {"rms": 0.4}}, "odd": [[1, 2], "x"]})
    {'layer': 'segment', 'distance': 30.0, 'car': 3, 'places': [0, 1], 'gnss_fix_rms': 0.4, 'odd': '[[1, 2], "x"]'}
    """
    flat: dict = {}
    for key, value in properties.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            bare = key in ("costs", "cost") and not prefix  # objective names; "cost_" only where one collides
            for sub, item in flat_properties(value, "" if bare else f"{name}_").items():
                flat[f"cost_{sub}" if bare and sub in flat else sub] = item
        elif isinstance(value, (list, tuple)):
            kinds = {bool if isinstance(v, bool) else (float if isinstance(v, int) else type(v)) for v in value}
            uniform = all(_scalar(v) and v is not None for v in value) and len(kinds) <= 1
            flat[name] = list(value) if uniform else json.dumps(value)
        else:
            flat[name] = value
    return flat


def _feature(geometry_type: str, coordinates, properties: dict) -> dict:
    return {"type": "Feature", "geometry": {"type": geometry_type, "coordinates": coordinates},
            "properties": flat_properties(properties)}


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
                 "counts_known": edge.get("counts_known", True), "costs": edge.get("costs", {})}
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
# Node and edge attributes (GraphML keys): name -> type. A node or edge carries the ones its layer has.
NODE_ATTRIBUTES = {"layer": "string", "x": "double", "y": "double", "z": "double", "frame_index": "int",
                   "timestamp": "double", "keyframe": "int", "keyframes": "string", "class": "string",
                   "first_frame": "int", "last_frame": "int", "sightings": "int", "tracks": "string",
                   "counted_on": "string"}
EDGE_ATTRIBUTES = {"layer": "string", "kind": "string", "counts_known": "boolean", "segment": "string",
                   "places": "string"}
GRAPHML_TYPES = {"double": float, "int": int, "boolean": bool, "string": str}


def place_node_id(place_id) -> str:
    return f"place:{place_id}"


def landmark_node_id(landmark_id) -> str:
    return f"landmark:{landmark_id}"


def _listed(values) -> str:
    """A list attribute as GraphML text (GraphML has no list type): space-separated."""
    return " ".join(str(v) for v in values)


def graphml_items(graph: dict) -> tuple[list[tuple[str, dict]], list[tuple[str, str, dict]]]:
    """Both layers of a graph reply as plain nodes ``(id, attributes)`` and edges ``(source, target, attributes)``.

    - keyframes: node id = the keyframe id (as before), layer ``keyframe``; their edges (odometry, loop, ...)
      with one attribute per objective;
    - places: ``place:<id>``, with the representative keyframe and the member keyframes; a ``membership`` edge
      to each member keyframe; place edges (layer ``place``) with their costs and segment;
    - segments: one edge (layer ``segment``) between the end places of each chain, with its places and its
      summed costs;
    - landmarks (the planner's ``vehicles``): ``landmark:<id>`` with class, frames, sightings, and a
      ``counted_on`` edge to each place of the place edge it is counted on.
    """
    positions = node_positions(graph)
    nodes: list[tuple[str, dict]] = []
    edges: list[tuple[str, str, dict]] = []
    for node in graph["nodes"]:
        attributes = {"layer": "keyframe", **dict(zip("xyz", positions[int(node["id"])])),
                      "frame_index": node.get("frame_index"), "timestamp": node.get("timestamp")}
        nodes.append((str(int(node["id"])), attributes))
    for edge in graph.get("edges", []):
        if edge.get("a") in positions and edge.get("b") in positions:
            edges.append((str(edge["a"]), str(edge["b"]), {
                "layer": "keyframe", "kind": edge.get("kind", ""), "counts_known": bool(edge.get("counts_known", True)),
                **edge.get("costs", {})}))
    layers = graph_layers(graph)
    places = {}
    for place in layers["places"]:
        position = item_position(place)
        if place.get("id") is None or position is None:
            continue
        places[place["id"]] = place_node_id(place["id"])
        members = [k for k in place.get("keyframes", []) if k in positions]
        nodes.append((places[place["id"]], {"layer": "place", **dict(zip("xyz", position)),
                                             "keyframe": place.get("keyframe"), "keyframes": _listed(members)}))
        edges += [(places[place["id"]], str(k), {"layer": "membership"}) for k in members]
    for edge in layers["segments"]:  # the place layer's edges (graph_layers names them segments)
        if edge.get("a") in places and edge.get("b") in places:
            edges.append((places[edge["a"]], places[edge["b"]], {
                "layer": "place", "kind": edge.get("kind", ""),
                "segment": None if edge.get("segment") is None else str(edge["segment"]), **edge.get("costs", {})}))
    place_layer = graph.get("places") if isinstance(graph.get("places"), dict) else {}
    for segment in place_layer.get("segments", []) if isinstance(place_layer.get("segments"), list) else []:
        ends = [p for p in segment.get("places", []) if p in places] if isinstance(segment, dict) else []
        if len(ends) >= 2:
            edges.append((places[ends[0]], places[ends[-1]], {
                "layer": "segment", "segment": str(segment.get("id")), "places": _listed(segment["places"]),
                **segment.get("costs", {})}))
    for landmark in layers["vehicles"]:
        position = item_position(landmark)
        if landmark.get("id") is None or position is None:
            continue
        node_id = landmark_node_id(landmark["id"])
        counted_on = [p for p in (landmark.get("edge") or []) if p in places]
        nodes.append((node_id, {
            "layer": "landmark", **dict(zip("xyz", position)), "class": landmark.get("class"),
            "first_frame": landmark.get("first_frame"), "last_frame": landmark.get("last_frame"),
            "sightings": landmark.get("sightings"), "tracks": _listed(landmark.get("tracks", [])),
            "counted_on": _listed(landmark.get("edge") or [])}))
        edges += [(node_id, places[p], {"layer": "counted_on"}) for p in counted_on]
    return nodes, edges


def _graphml_text(value, kind: str) -> str:
    if kind == "boolean":
        return "true" if value else "false"
    if kind == "double":
        return repr(float(value))
    return str(int(value)) if kind == "int" else str(value)


def graphml_document(graph: dict) -> ET.ElementTree:
    """The graph, both layers, as GraphML 1.0 (http://graphml.graphdrawing.org/specification.html); see
    :func:`graphml_items` for what each layer holds. Undirected; attributes without a value are left out."""
    nodes, edges = graphml_items(graph)
    objectives = [str(o) for o in graph.get("objectives", [])]
    for *_, attributes in edges:
        objectives += [name for name in attributes if name not in EDGE_ATTRIBUTES and name not in objectives]
    edge_attributes = {**EDGE_ATTRIBUTES, **dict.fromkeys(objectives, "double")}
    root = ET.Element("graphml", {"xmlns": GRAPHML_NS})
    for domain, entries in (("node", NODE_ATTRIBUTES), ("edge", edge_attributes)):
        for name, kind in entries.items():
            ET.SubElement(root, "key", {"id": f"{domain[0]}_{name}", "for": domain, "attr.name": name,
                                        "attr.type": kind})
    body = ET.SubElement(root, "graph", {"id": "mopp", "edgedefault": "undirected"})

    def add_data(element: ET.Element, domain: str, attributes: dict, types: dict[str, str]) -> None:
        for name, value in attributes.items():
            if value is not None and value != "" and name in types:
                ET.SubElement(element, "data", {"key": f"{domain}_{name}"}).text = _graphml_text(value, types[name])

    for node_id, attributes in nodes:
        add_data(ET.SubElement(body, "node", {"id": node_id}), "n", attributes, NODE_ATTRIBUTES)
    for i, (source, target, attributes) in enumerate(edges):
        element = ET.SubElement(body, "edge", {"id": f"e{i}", "source": source, "target": target})
        add_data(element, "e", attributes, edge_attributes)
    ET.indent(root)
    return ET.ElementTree(root)


def read_graphml(path) -> tuple[dict[str, dict], list[tuple[str, str, dict]]]:
    """A GraphML file back as ``{node id: attributes}`` and ``[(source, target, attributes)]``, typed by its
    keys (standard library only; for tests and for users without networkx)."""
    ns = {"g": GRAPHML_NS}
    root = ET.parse(path).getroot()
    keys = {k.get("id"): (k.get("attr.name"), GRAPHML_TYPES.get(k.get("attr.type"), str))
            for k in root.findall("g:key", ns)}

    def attributes(element: ET.Element) -> dict:
        found = {}
        for data in element.findall("g:data", ns):
            name, kind = keys[data.get("key")]
            text = data.text or ""
            found[name] = text == "true" if kind is bool else kind(text)
        return found

    body = root.find("g:graph", ns)
    nodes = {n.get("id"): attributes(n) for n in body.findall("g:node", ns)}
    edges = [(e.get("source"), e.get("target"), attributes(e)) for e in body.findall("g:edge", ns)]
    return nodes, edges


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
    from shared.bus import Bus, router_unreachable
    from shared.plan import ReplyError

    config = bus_config_from_args(args)
    try:
        bus = await Bus.open(config)
    except Exception as exc:
        raise ExportError(router_unreachable(config, exc)) from None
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
            document = plan_geojson(read_json(args.plan_file, "plan"), graph, datum) if args.plan_file \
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
