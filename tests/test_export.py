"""``mopp export``: WGS84 conversion, map and plan GeoJSON, GraphML read back by networkx."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from mopp.export import ExportError, graphml_document, main, map_geojson, plan_geojson, read_graphml
from shared.geodesy import WGS84_A, WGS84_E2, Datum, DatumError, ecef_to_geodetic, geodetic_to_ecef, map_to_lonlat

MUNICH = Datum(48.137, 11.575, 0.0)


def meridional_radius(lat_deg: float) -> float:
    s = math.sin(math.radians(lat_deg))
    return WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s * s) ** 1.5


def normal_radius(lat_deg: float) -> float:
    return WGS84_A / math.sqrt(1 - WGS84_E2 * math.sin(math.radians(lat_deg)) ** 2)


def test_ecef_round_trip_is_below_a_millimetre() -> None:
    rng = np.random.default_rng(1)
    lat, lon, h = rng.uniform(-89, 89, 200), rng.uniform(-180, 180, 200), rng.uniform(-100, 3000, 200)
    back = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    np.testing.assert_allclose(back[0], lat, atol=1e-9)
    np.testing.assert_allclose(back[1], lon, atol=1e-9)
    np.testing.assert_allclose(back[2], h, atol=1e-3)


def test_forward_is_the_heading_and_metres_match_the_ellipsoid_radii() -> None:
    # 100 m forward (camera z) facing north moves north by 100 m of meridian arc.
    lon, lat = map_to_lonlat(np.array([[0.0, 0.0, 100.0]]), MUNICH)[0]
    assert lon == pytest.approx(MUNICH.longitude, abs=1e-12)
    assert math.radians(lat - MUNICH.latitude) * meridional_radius(MUNICH.latitude) == pytest.approx(100.0, abs=1e-3)
    # Facing east (heading 90): forward is east, camera x (right) is south.
    east = Datum(MUNICH.latitude, MUNICH.longitude, 90.0)
    lon, lat = map_to_lonlat(np.array([[0.0, 0.0, 100.0]]), east)[0]
    along = math.radians(lon - MUNICH.longitude) * normal_radius(MUNICH.latitude) * math.cos(math.radians(lat))
    assert along == pytest.approx(100.0, abs=1e-2) and lat == pytest.approx(MUNICH.latitude, abs=1e-6)
    _, lat_right = map_to_lonlat(np.array([[10.0, 0.0, 0.0]]), east)[0]
    assert lat_right < MUNICH.latitude


def test_datum_parse_errors_are_one_clear_line() -> None:
    assert Datum.parse("48.1,11.5,90") == Datum(48.1, 11.5, 90.0)
    for bad in ("48.1", "north,11", "95,10", "1,2,3,4,5", "nan,1"):
        with pytest.raises(DatumError, match="datum"):
            Datum.parse(bad)


GRAPH = {
    "version": 7,
    "objectives": ["distance", "car", "truck"],
    "nodes": [{"id": i, "frame_index": 5 * i, "position": [0.0, 0.0, 10.0 * i]} for i in range(4)],
    "edges": [{"a": i, "b": i + 1, "kind": "odometry", "costs": {"distance": 10.0, "car": i, "truck": 0},
               "counts_known": i != 2} for i in range(3)] +
             [{"a": 0, "b": 3, "kind": "loop", "costs": {"distance": 30.0, "car": 0, "truck": 0}}],
}
PLAN = {"start": 0, "goal": 3, "objectives": ["distance", "car", "truck"], "complete": True,
        "paths": [{"nodes": [0, 1, 2, 3], "cost": [30.0, 3.0, 0.0]}, {"nodes": [0, 3], "cost": [30.0, 0.0, 0.0]}]}


def test_map_geojson_has_every_node_and_edge_in_lon_lat_order() -> None:
    doc = map_geojson(GRAPH, MUNICH)
    layers = [f["properties"]["layer"] for f in doc["features"]]
    assert layers.count("keyframe") == 4 and layers.count("edge") == 4
    first = doc["features"][0]
    assert first["geometry"] == {"type": "Point", "coordinates": [MUNICH.longitude, MUNICH.latitude]}
    loop = next(f for f in doc["features"] if f["properties"].get("kind") == "loop")
    assert loop["geometry"]["type"] == "LineString" and loop["properties"]["distance"] == 30.0
    assert doc["mopp"]["datum"]["latitude"] == MUNICH.latitude


def test_map_geojson_draws_vehicles_and_places_when_present() -> None:
    graph = dict(GRAPH, vehicles=[{"id": 4, "class": "truck", "position": [3.0, 0.0, 12.0]}],
                 layers={"places": [{"id": "p0", "position": [0, 0, 0]}, {"id": "p1", "position": [0, 0, 30]}],
                         "segments": [{"a": "p0", "b": "p1"}, {"a": "p0", "b": "nowhere"}]})
    layers = [f["properties"]["layer"] for f in map_geojson(graph, MUNICH)["features"]]
    assert layers.count("vehicle") == 1 and layers.count("place") == 2 and layers.count("segment") == 1


def test_plan_geojson_follows_each_path() -> None:
    doc = plan_geojson(PLAN, GRAPH, MUNICH)
    assert [f["properties"]["rank"] for f in doc["features"]] == [1, 2]
    assert len(doc["features"][0]["geometry"]["coordinates"]) == 4
    second = doc["features"][1]["properties"]
    assert {k: second[k] for k in PLAN["objectives"]} == {"distance": 30.0, "car": 0.0, "truck": 0.0}
    assert second["nodes"] == [0, 3] and "cost" not in second
    with pytest.raises(ExportError, match="keyframe 9"):
        plan_geojson({"paths": [{"nodes": [0, 9], "cost": [1]}]}, GRAPH, MUNICH)


def flat(value) -> bool:
    """A GeoJSON property value QGIS gives its own column: a scalar, or a list of numbers or of strings."""
    if isinstance(value, list):
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) or \
            all(isinstance(v, str) for v in value)
    return value is None or isinstance(value, (str, int, float, bool))


def test_geojson_properties_are_flat_for_gis_tools() -> None:
    # The planner's own shape (LAYERED, below): place edges and segments carry a costs object, places a
    # keyframe list, landmarks their tracks and edge; a foreign nested member must flatten too.
    graph = dict(LAYERED, vehicles=[{**LAYERED["vehicles"][0], "extra": {"score": {"value": 0.9}}}])
    features = map_geojson(graph, MUNICH)["features"] + plan_geojson(PLAN, GRAPH, MUNICH)["features"]
    assert {f["properties"]["layer"] for f in features} == {"keyframe", "edge", "vehicle", "place", "segment", "path"}
    for feature in features:
        assert all(flat(v) for v in feature["properties"].values()), feature["properties"]
    segment = next(f["properties"] for f in features if f["properties"]["layer"] == "segment")
    assert (segment["distance"], segment["car"], segment["truck"]) == (20.0, 1, 0) and "costs" not in segment
    vehicle = next(f["properties"] for f in features if f["properties"]["layer"] == "vehicle")
    assert vehicle["extra_score_value"] == 0.9 and vehicle["tracks"] == [3, 5] and vehicle["edge"] == [1, 2]
    # the geometry keeps its accuracy: the truck 25 m ahead of a datum facing north is 25 m north
    lon, lat = next(f["geometry"]["coordinates"] for f in features if f["properties"]["layer"] == "vehicle")
    assert lat > MUNICH.latitude and abs(lat - MUNICH.latitude - 25.0 / 111_200) < 2e-6


def test_graphml_reads_back_in_networkx(tmp_path: Path) -> None:
    networkx = pytest.importorskip("networkx")
    graphml_document(GRAPH).write(tmp_path / "m.graphml", encoding="utf-8", xml_declaration=True)
    g = networkx.read_graphml(tmp_path / "m.graphml")
    assert sorted(g.nodes) == ["0", "1", "2", "3"] and g.number_of_edges() == 4 and not g.is_directed()
    assert g.nodes["2"]["z"] == 20.0 and g.nodes["2"]["frame_index"] == 10
    assert g.edges["1", "2"]["car"] == 1.0 and g.edges["0", "3"]["kind"] == "loop"
    assert g.edges["2", "3"]["counts_known"] is False


def test_cli_writes_files_and_refuses_bad_input_in_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "g.json").write_text(json.dumps(GRAPH))
    (tmp_path / "p.json").write_text(json.dumps(PLAN))
    assert main(["geojson", "--graph", str(tmp_path / "g.json"), "--datum", "48.137,11.575,30",
                 "--out", str(tmp_path / "map.geojson")]) == 0
    assert json.loads((tmp_path / "map.geojson").read_text())["type"] == "FeatureCollection"
    assert main(["geojson", "--graph", str(tmp_path / "g.json"), "--plan", str(tmp_path / "p.json"),
                 "--datum", "48.137,11.575", "--out", str(tmp_path / "plan.geojson")]) == 0
    assert main(["graphml", "--graph", str(tmp_path / "g.json"), "--out", str(tmp_path / "m.graphml")]) == 0
    ET.parse(tmp_path / "m.graphml")
    capsys.readouterr()
    (tmp_path / "bad.json").write_text("{nodes: oops")
    for argv in (["geojson", "--graph", str(tmp_path / "g.json"), "--out", "x"],
                 ["graphml", "--graph", str(tmp_path / "bad.json"), "--out", "x"],
                 ["graphml", "--graph", str(tmp_path / "absent.json"), "--out", "x"],
                 ["geojson", "--graph", str(tmp_path / "p.json"), "--datum", "1,2", "--out", "x"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("mopp export: ") and err.count("\n") == 1 and "Traceback" not in err


# The planner's own shape (services/planner/map/graph.py to_json, place_layer.py, landmarks.py as_json).
LAYERED = dict(
    GRAPH,
    places={"objectives": ["distance", "car", "truck"],
            "nodes": [{"id": 0, "position": [0.0, 0.0, 0.0], "keyframe": 0, "keyframes": [0, 1]},
                      {"id": 1, "position": [0.0, 0.0, 20.0], "keyframe": 2, "keyframes": [2]},
                      {"id": 2, "position": [0.0, 0.0, 30.0], "keyframe": 3, "keyframes": [3]}],
            "edges": [{"a": 0, "b": 1, "kind": "odometry", "costs": {"distance": 20.0, "car": 1, "truck": 0},
                       "segment": 0},
                      {"a": 1, "b": 2, "kind": "odometry", "costs": {"distance": 10.0, "car": 2, "truck": 1},
                       "segment": 0}],
            "segments": [{"id": 0, "places": [0, 1, 2], "costs": {"distance": 30.0, "car": 3, "truck": 1}}],
            "moving_objects": 0, "unlocated_objects": 0},
    vehicles=[{"id": 7, "class": "truck", "position": [2.0, 0.0, 25.0], "first_frame": 9, "last_frame": 14,
               "sightings": 4, "tracks": [3, 5], "edge": [1, 2]}],
)


def by_layer(items, layer: str) -> list:
    return [item for item in items if item[-1]["layer"] == layer]


def test_graphml_carries_both_layers_and_reads_back_with_the_standard_library(tmp_path: Path) -> None:
    path = tmp_path / "layers.graphml"
    graphml_document(LAYERED).write(path, encoding="utf-8", xml_declaration=True)
    nodes, edges = read_graphml(path)
    assert sorted(n for n, a in nodes.items() if a["layer"] == "keyframe") == ["0", "1", "2", "3"]
    assert nodes["2"] == {"layer": "keyframe", "x": 0.0, "y": 0.0, "z": 20.0, "frame_index": 10}
    assert nodes["place:0"] == {"layer": "place", "x": 0.0, "y": 0.0, "z": 0.0, "keyframe": 0, "keyframes": "0 1"}
    assert nodes["landmark:7"] == {"layer": "landmark", "x": 2.0, "y": 0.0, "z": 25.0, "class": "truck",
                                   "first_frame": 9, "last_frame": 14, "sightings": 4, "tracks": "3 5",
                                   "counted_on": "1 2"}
    keyframe_edges = {(s, t): a for s, t, a in by_layer(edges, "keyframe")}
    assert len(keyframe_edges) == 4 and keyframe_edges["2", "3"]["counts_known"] is False
    assert keyframe_edges["0", "3"] == {"layer": "keyframe", "kind": "loop", "counts_known": True,
                                        "distance": 30.0, "car": 0.0, "truck": 0.0}
    assert {(s, t) for s, t, _ in by_layer(edges, "membership")} == {
        ("place:0", "0"), ("place:0", "1"), ("place:1", "2"), ("place:2", "3")}
    place_edges = {(s, t): a for s, t, a in by_layer(edges, "place")}
    assert place_edges["place:1", "place:2"] == {"layer": "place", "kind": "odometry", "segment": "0",
                                                  "distance": 10.0, "car": 2.0, "truck": 1.0}
    assert by_layer(edges, "segment") == [("place:0", "place:2", {
        "layer": "segment", "segment": "0", "places": "0 1 2", "distance": 30.0, "car": 3.0, "truck": 1.0})]
    assert {(s, t) for s, t, _ in by_layer(edges, "counted_on")} == {("landmark:7", "place:1"),
                                                                      ("landmark:7", "place:2")}
    # every edge joins two declared nodes, as GraphML readers require
    assert all(s in nodes and t in nodes for s, t, _ in edges)


def test_graphml_of_a_keyframe_only_graph_has_no_other_layer(tmp_path: Path) -> None:
    path = tmp_path / "k.graphml"
    graphml_document(GRAPH).write(path, encoding="utf-8", xml_declaration=True)
    nodes, edges = read_graphml(path)
    assert {a["layer"] for a in nodes.values()} == {"keyframe"} and {a["layer"] for *_, a in edges} == {"keyframe"}


def test_plan_geojson_routes_have_the_web_pages_colours() -> None:
    import re

    from mopp.export import PATH_COLOURS

    script = (Path(__file__).resolve().parents[1] / "mopp" / "web" / "static" / "app.js").read_text()
    page = re.search(r"const COLOURS = \[([^\]]*)\]", script)
    assert page is not None and tuple(re.findall(r'"(#[0-9A-Fa-f]{6})"', page.group(1))) == PATH_COLOURS
    strokes = [f["properties"]["stroke"] for f in plan_geojson(PLAN, GRAPH, MUNICH)["features"]]
    assert strokes == list(PATH_COLOURS[:2])
