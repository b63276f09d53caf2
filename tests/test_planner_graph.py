"""The planner's map and its request handling, without the bus."""

from __future__ import annotations

import math
import re

import pytest

from services.planner.map.graph import Counts, GraphSettings, MapGraph, MapKeyframe
from services.planner.requests import PlanRequestError, parse_plan_request, run_plan
from shared.bus import split_parameters


def pose_at(x: float, z: float) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, z]


def square_loop(n_side: int = 10, step: float = 2.0, revisit: bool = True) -> MapGraph:
    """A drive around a square block; with ``revisit`` it ends where it started (a revisit)."""
    graph = MapGraph(GraphSettings(proximity_radius=1.5, proximity_min_separation=20.0))
    points = []
    side = n_side * step
    for k in range(4 * n_side + (1 if revisit else 0)):
        t = k * step
        leg, off = divmod(t, side)
        leg %= 4
        x, z = [(off, 0.0), (side, off), (side - off, side), (0.0, side - off)][int(leg)]
        points.append((x, z))
    for i, (x, z) in enumerate(points):
        prev = i - 1 if i else None
        graph.add_keyframe(MapKeyframe(i, 10 * i, float(i), pose_at(x, z)), prev, step if prev is not None else 0.0)
    return graph


def test_odometry_edges_and_counts_arriving_before_or_after():
    graph = MapGraph(GraphSettings(proximity=False))
    graph.set_counts(0, 1, Counts({"car": 2, "truck": 0}, revision=0))  # before the edge exists
    graph.add_keyframe(MapKeyframe(0, 0, 0.0, pose_at(0, 0)))
    graph.add_keyframe(MapKeyframe(1, 5, 0.5, pose_at(0, 3)), prev_id=0, distance=3.1)
    graph.add_keyframe(MapKeyframe(2, 9, 0.9, pose_at(0, 6)), prev_id=1, distance=2.9)
    edges = {(e.a, e.b): e for e in graph.edges()}
    assert edges[(0, 1)].costs == {"distance": 3.1, "car": 2.0, "truck": 0.0}
    assert not edges[(1, 2)].counts_known and graph.pending_edges() == [(1, 2)]
    graph.set_counts(1, 2, Counts({"car": 1, "truck": 1}, revision=0))  # after
    graph.set_counts(0, 1, Counts({"car": 5, "truck": 0}, revision=2))  # revised
    assert not graph.set_counts(0, 1, Counts({"car": 9, "truck": 9}, revision=1))  # stale revision ignored
    edges = {(e.a, e.b): e for e in graph.edges()}
    assert edges[(0, 1)].costs["car"] == 5.0 and edges[(1, 2)].costs["truck"] == 1.0
    assert graph.pending_edges() == []


def test_loop_edges_use_straight_line_distance_of_current_poses():
    graph = square_loop(revisit=False)
    last = max(graph.keyframes)
    graph.add_loop(0, last)
    loop = next(e for e in graph.edges() if e.kind == "loop")
    assert loop.costs["distance"] == pytest.approx(math.dist(graph.keyframes[0].position,
                                                             graph.keyframes[last].position))
    assert loop.costs["car"] == 0.0
    before = graph.version
    graph.set_poses(1, {last: pose_at(0.5, 0.0)})
    assert graph.version > before
    loop = next(e for e in graph.edges() if e.kind == "loop")
    assert loop.costs["distance"] == pytest.approx(0.5)
    assert not graph.set_poses(1, {last: pose_at(9, 9)})  # same version again: ignored


def test_proximity_edges_join_revisits_but_never_shortcut_the_chain():
    graph = square_loop(revisit=True)
    proximity = [e for e in graph.edges() if e.kind == "proximity"]
    assert proximity, "the revisit of the start must be linked"
    for e in proximity:
        assert abs(e.a - e.b) * 2.0 >= 20.0  # at least the min separation of route apart
        assert e.costs["distance"] <= 3.0
    assert not [e for e in square_loop(revisit=False).edges() if e.kind == "proximity" and abs(e.a - e.b) < 10]


def test_closest_to_last_option_adds_the_reference_edge():
    graph = square_loop(revisit=False)
    graph.settings = GraphSettings(proximity=False, closest_to_last=True)
    graph.version += 1
    (closest,) = [e for e in graph.edges() if e.kind == "closest"]
    assert closest.b == max(graph.keyframes) and closest.a == 0


def test_plan_on_a_loop_returns_both_ways_round():
    graph = square_loop(revisit=True)
    last = max(graph.keyframes)
    for a in range(last):
        cars = 3 if a < 20 else 0  # one half of the block is busy
        graph.set_counts(a, a + 1, Counts({"car": cars, "truck": 0}, 0))
    params = {"start": "0", "goal": "15", "objectives": "distance,car", "layer": "keyframes"}
    request = parse_plan_request(params, graph)
    reply = run_plan(graph, request)
    # forward: 15 busy edges; backward through the revisit edge 0-40: 25 edges, only 5 of them busy
    assert reply["complete"]
    assert [tuple(p["cost"]) for p in reply["paths"]] == [(30.0, 45.0), (50.0, 15.0)]
    assert reply["paths"][0]["nodes"] == list(range(16))
    assert reply["paths"][1]["nodes"] == [0, *range(40, 14, -1)]


@pytest.mark.parametrize(("params", "message"), [
    ({"goal": "3"}, "missing start"),
    ({"start": "x", "goal": "3"}, "start must be an integer"),
    ({"start": "0", "goal": "999"}, "unknown goal keyframe 999"),
    ({"start": "0", "goal": "3", "objectives": "distance,bikes"}, "unknown objective(s) bikes"),
    ({"start": "0", "goal": "3", "max_paths": "0"}, "max_paths must be between 1 and"),
    ({"start": "0", "goal": "3", "max_paths": str(2**64)}, "max_paths must be between 1 and"),
    ({"start": "0", "goal": "3", "colour": "red"}, "unknown parameter(s) 'colour'"),
    ({"start": "9" * 60, "goal": "3"}, "unknown start keyframe .99999"),
    ({"start": "9" * 5000, "goal": "3"}, "start must be an integer (ASCII digits), got .9999"),
    ({"start_xy": "1", "goal": "3"}, "start_xy must be two numbers"),
])
def test_bad_requests_say_what_to_fix(params, message):
    with pytest.raises(PlanRequestError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_plan_request(params, square_loop())


@pytest.mark.parametrize(("params", "message"), [
    ({"start_xy": "nan,nan", "goal": "3"}, "start_xy must be two numbers"),
    ({"start_xy": "inf,-inf", "goal": "3"}, "start_xy must be two numbers"),
    ({"start_xy": "1e400,0", "goal": "3"}, "start_xy must be finite, got '1e400,0'"),
    ({"start": "0", "goal": "3", "all_paths": "maybe"}, "all_paths must be 1/true/yes or 0/false/no, got 'maybe'"),
    ({"start": "1_0", "goal": "3"}, "start must be an integer (ASCII digits), got '1_0'"),
    ({"start": "\u0663", "goal": "1"}, "start must be an integer (ASCII digits)"),  # Arabic-Indic three
    ({"start": "\uff13", "goal": "1"}, "start must be an integer (ASCII digits)"),  # full-width three
    ({"start_xy": "\uff13,0", "goal": "1"}, "start_xy must be two numbers"),
])
def test_odd_values_are_refused_not_guessed(params, message):
    with pytest.raises(PlanRequestError, match=re.escape(message)):
        parse_plan_request(params, square_loop())


def test_a_repeated_parameter_is_refused():
    params = split_parameters("start=1;goal=3;start=2")
    with pytest.raises(PlanRequestError, match=re.escape("given more than once: 'start'")):
        parse_plan_request(params, square_loop())


def test_objective_listed_twice_is_quoted_short():
    objectives = ",".join(["distance", "car", *("x" * 50 + str(i) for i in range(200)), "car"])
    assert len(objectives) > 10_000
    with pytest.raises(PlanRequestError) as caught:
        parse_plan_request({"start": "0", "goal": "3", "objectives": objectives}, square_loop())
    assert "'car' listed twice" in str(caught.value) and len(str(caught.value)) < 200


def test_parameters_are_percent_decoded_after_the_split():
    params = split_parameters("start=%203;objectives=car%3Bgoal%3D1;goal=4")
    assert dict(params) == {"start": "3", "objectives": "car;goal=1", "goal": "4"}
    assert params.repeated == ()


def test_xy_endpoints_pick_the_nearest_keyframe():
    graph = square_loop()
    request = parse_plan_request({"start_xy": "0.1,0.2", "goal_xy": "20,19.5"}, graph)
    assert graph.keyframes[request.start].position[0] == pytest.approx(0.0)
    assert graph.keyframes[request.goal].position[2] == pytest.approx(20.0)
