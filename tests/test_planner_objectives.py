"""The objective seam: one declaration prices the edges of both map layers and reaches the plan requests."""

from __future__ import annotations

import pytest

from services.planner.map import objectives
from services.planner.map.objectives import EdgeFacts, Objective, edge_costs, objectives_for
from services.planner.requests import parse_plan_request, run_plan
from tests.test_places import two_pass_map

SPEED_M_PER_S = 10.0


def with_travel_time(classes):
    """Today's objectives plus a travel time at a constant speed (a non-integral objective)."""
    return (*objectives_for(classes), Objective("time", False, lambda facts: facts.length / SPEED_M_PER_S))


def test_an_objective_declared_once_prices_both_layers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(objectives, "objectives_for", with_travel_time)
    graph = two_pass_map()
    assert graph.objectives == ("distance", "car", "truck", "time")
    keyframe_edges = graph.edges()
    assert all(e.costs["time"] == pytest.approx(e.costs["distance"] / SPEED_M_PER_S) for e in keyframe_edges)
    view = graph.places.view(graph)
    assert all(c["time"] == pytest.approx(c["distance"] / SPEED_M_PER_S) for c in view.costs)
    assert sum(c["car"] for c in view.costs) == 1  # the parked car is still one landmark
    for layer in ("places", "keyframes"):
        plan = run_plan(graph, parse_plan_request({"start": "0", "goal": "20", "objectives": "time,car",
                                                   "layer": layer}, graph))
        assert plan["complete"] and plan["paths"]
        assert plan["paths"][0]["cost"][0] == pytest.approx(60.0 / SPEED_M_PER_S, rel=0.1)


def test_integral_objectives_cost_whole_numbers_on_both_layers() -> None:
    graph = two_pass_map()
    declared = objectives_for(graph.settings.classes)
    view = graph.places.view(graph)
    edge_cost_maps = [e.costs for e in graph.edges()] + list(view.costs)
    for objective in declared:
        values = [costs[objective.name] for costs in edge_cost_maps]
        assert all(v >= 0 for v in values)
        if objective.integral:
            assert all(float(v).is_integer() for v in values), objective.name
    assert [o.name for o in declared] == list(graph.objectives)


def test_an_edge_with_no_count_costs_zero_of_each_class() -> None:
    costs = edge_costs(objectives_for(["car", "stop sign"]), EdgeFacts(4.0, {"truck": 2}))
    assert costs == {"distance": 4.0, "car": 0.0, "stop sign": 0.0}
