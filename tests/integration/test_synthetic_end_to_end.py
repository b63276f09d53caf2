"""The product's own demo drive, end to end: synthetic town -> replay -> SLAM + detector -> planner.

Checks the issue's acceptance points on a drive that revisits its streets: keyframes arrived, SLAM
accepted at least one (verified) loop, the detector's per-edge counts agree with the synthetic
ground truth within the stated tolerance, and the plan over Zenoh equals an offline Pareto
computation on the graph from ``mopp/graph`` with at least two paths. The place layer: fewer places
than keyframes, each parked vehicle counted once (the distinct truth, within a stated tolerance),
landmarks where the true vehicles are, and its plans equal an offline Pareto computation on it.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pytest

from mopp.demo import choose_query
from mopp.map_truth import distinct_truth, fused_truth_matches, map_totals
from mopp.synth import cli as synth_cli
from mopp.synth.truth import edge_counts
from services.planner.map.graph import cost_graph_from_json
from services.planner.search.pareto import pareto_paths
from shared import keys
from shared.plan import plan_selector
from tests.integration.test_end_to_end import SERVICES, assert_plan_matches_offline, replay, wait_for_map

pytestmark = [pytest.mark.integration, pytest.mark.slow]

# Tolerance on the detector's counts against the ground truth (see mopp/synth/truth.py):
# Per class over the whole drive: within 35 % or CLASS_SLACK vehicles, whichever is larger. The slack is
# wide because the short drive holds only ~4 trucks and the detector sometimes takes a synthetic car for a
# truck or follows one truck as two tracks (cab and box); the vehicle total is held tighter.
TOTAL_TOLERANCE = 0.35
CLASS_SLACK = 4
VEHICLES_TOLERANCE = 0.30  # cars + trucks over the whole drive: within 30 % or 3 vehicles
VEHICLES_SLACK = 3
EDGE_TOLERANCE = 1  # vehicles per edge and class ...
EDGE_SHARE = 0.85  # ... for at least this share of (edge, class) pairs
# The place map against the distinct vehicles: within this share or PLACE_SLACK vehicles per class (the short
# drive passes ~10 distinct vehicles, so one misclassified car is already 10 %).
PLACE_TOLERANCE = 0.25
PLACE_SLACK = 2


@pytest.fixture(scope="module")
def synthetic_drive(tmp_path_factory) -> Path:
    cache = Path(os.environ.get("MOPP_CACHE", tmp_path_factory.mktemp("synth")))
    root = cache / "synth-test-short"
    # The short route: once round a block and on along its first street again (a loop to close), ~190 frames.
    assert synth_cli.main(["--out", str(root), "--sequence", "00", "--seed", "0", "--route", "short", "--quiet"]) == 0
    return root


def test_synthetic_drive_end_to_end(make_stack, synthetic_drive):
    stack = make_stack(SERVICES)
    # As fast as SLAM and the detector take the frames, none dropped (--max-queued): a drive they saw only in
    # part under load (frames dropped from their inboxes) closed no loop, and counted other vehicles.
    result = replay(stack, synthetic_drive, "00", "--rate", "0", "--max-queued", "4", timeout=600)
    assert result.returncode == 0, result.stderr
    graph = wait_for_map(stack, timeout=120)
    for service in ("slam", "detector"):
        counters = stack.get(keys.stats(service))[0].json()["counters"]
        assert counters.get("frames_dropped_by_queue", 0) == 0, (service, counters)
    (out_dir := stack.log_dir.parent / "out").mkdir(exist_ok=True)
    (out_dir / "graph.json").write_text(json.dumps(graph))
    kinds = Counter(e["kind"] for e in graph["edges"])
    assert len(graph["nodes"]) >= 20
    assert kinds["loop"] >= 1, f"no loop accepted on a drive that revisits its streets\n{stack.logs('slam')}"
    slam = stack.get(keys.stats("slam"))[0].json()["counters"]
    assert slam.get("loops", 0) == kinds["loop"]

    vehicles = json.loads((synthetic_drive / "sequences" / "00" / "vehicles.json").read_text())
    frame_of = {n["id"]: n["frame_index"] for n in graph["nodes"]}
    odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
    truth = edge_counts(vehicles, [(e["a"], e["b"], frame_of[e["a"]], frame_of[e["b"]]) for e in odometry])
    close = total = 0
    for cls in ("car", "truck"):
        want = sum(t[cls] for t in truth.values())
        got = sum(e["costs"][cls] for e in odometry)
        print(f"{cls}: detector {got:g}, ground truth {want}")
        assert abs(got - want) <= max(CLASS_SLACK, TOTAL_TOLERANCE * want), (cls, got, want)
        for e in odometry:
            close += abs(e["costs"][cls] - truth[(e["a"], e["b"])][cls]) <= EDGE_TOLERANCE
            total += 1
    want = sum(t["car"] + t["truck"] for t in truth.values())
    got = sum(e["costs"]["car"] + e["costs"]["truck"] for e in odometry)
    assert abs(got - want) <= max(VEHICLES_SLACK, VEHICLES_TOLERANCE * want), (got, want)
    print(f"(edge, class) pairs within {EDGE_TOLERANCE}: {close}/{total}")
    assert close / total >= EDGE_SHARE

    start, goal = choose_query(graph)
    plan = assert_plan_matches_offline(stack, graph, start, goal)
    assert len(plan["paths"]) >= 2

    check_place_layer(stack, graph, vehicles, start, goal)


def check_place_layer(stack, graph: dict, vehicles: dict, start: int, goal: int) -> None:
    places = graph["places"]
    assert 0 < len(places["nodes"]) < len(graph["nodes"])
    distinct = distinct_truth(vehicles)
    counted = map_totals(places)
    print(f"place map counts {counted}, distinct truth {distinct}, keyframe map {map_totals(graph)}")
    for cls, want in distinct.items():
        assert abs(counted[cls] - want) <= max(PLACE_SLACK, PLACE_TOLERANCE * want), (cls, counted, distinct)
    matches = fused_truth_matches(graph, vehicles, radius=4.0)
    assert matches["landmarks_near_truth"] >= 0.6 * len(graph["vehicles"]), matches
    assert matches["truth_matched_twice"] <= 1, matches
    (reply,) = stack.get(plan_selector(keys.PLAN, {"start": start, "goal": goal}), timeout=30)
    assert reply.ok, reply.text()
    plan = reply.json()
    assert plan["layer"] == "places"
    place_of = {kf: node["id"] for node in places["nodes"] for kf in node["keyframes"]}
    offline = pareto_paths(cost_graph_from_json(places), place_of[start], place_of[goal])
    assert plan["complete"] and offline.complete
    assert [tuple(p["cost"]) for p in plan["paths"]] == [p.cost for p in offline.paths]
    assert [p["places"] for p in plan["paths"]] == [p.nodes for p in offline.paths]
    members_rep = {node["id"]: node["keyframe"] for node in places["nodes"]}
    for path in plan["paths"]:
        assert path["nodes"][0] == start and path["nodes"][-1] == goal, "a path starts and ends where asked"
        assert path["nodes"][1:-1] == [members_rep[p] for p in path["places"][1:-1]]
        assert path["segments"], "every path names the road segments it uses"
