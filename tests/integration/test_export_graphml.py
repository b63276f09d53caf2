"""``mopp export graphml`` against the real planner: every layer of its graph reply is in the file."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter

import pytest

from mopp.export import read_graphml

pytestmark = pytest.mark.integration


def test_graphml_of_the_live_planner_holds_each_layer_it_reports(map_stack, tmp_path) -> None:
    out = tmp_path / "live.graphml"
    done = subprocess.run([sys.executable, "-m", "mopp.cli", "export", "graphml", "--connect", map_stack.endpoint,
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    graph = map_stack.get("mopp/graph")[0].json()
    nodes, edges = read_graphml(out)
    node_layers = Counter(a["layer"] for a in nodes.values())
    edge_layers = Counter(a["layer"] for *_, a in edges)
    places = graph["places"]
    assert places["nodes"], "the test map should have a place layer"
    assert node_layers["keyframe"] == len(graph["nodes"]) and edge_layers["keyframe"] == len(graph["edges"])
    assert node_layers["place"] == len(places["nodes"]) and edge_layers["place"] == len(places["edges"])
    assert edge_layers["segment"] == sum(len(set(s["places"])) >= 2 for s in places["segments"])
    assert edge_layers["membership"] == sum(len(p["keyframes"]) for p in places["nodes"])
    assert node_layers["landmark"] == len(graph.get("vehicles", []))
    first = places["nodes"][0]
    assert nodes[f"place:{first['id']}"]["keyframes"] == " ".join(map(str, first["keyframes"]))
