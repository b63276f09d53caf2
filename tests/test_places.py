"""The place graph's merge rules (services/planner/map/places.py) and the place layer over a MapGraph."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planner.map.graph import Counts, MapGraph, MapKeyframe
from services.planner.map.places import PlaceGraph, PlaceSettings, contract_segments, heading_of
from services.planner.requests import parse_plan_request, run_plan
from shared.messages import Sighting


def drive(graph: PlaceGraph, first_id: int, points, heading) -> list[int]:
    """Add a chain of keyframes at ``points`` with one heading; returns their places."""
    out = []
    for k, p in enumerate(points):
        kf = first_id + k
        out.append(graph.add_keyframe(kf, p, heading, prev=kf - 1 if k else None))
    return out


def street(x: float, z0: float, z1: float, step: float = 3.5):
    zs = np.arange(z0, z1 + 1e-9, step) if z1 >= z0 else np.arange(z0, z1 - 1e-9, -step)
    return [(x, float(z)) for z in zs]


def test_reversed_pass_on_the_same_street_merges():
    g = PlaceGraph()
    first = drive(g, 0, street(0.0, 0.0, 70.0), (0.0, 1.0))
    back = drive(g, 100, street(3.3, 70.0, 0.0), (0.0, -1.0))  # the other lane, the other way
    assert set(back) <= set(first)
    assert len(g.places) == len(set(first))


def test_parallel_street_eight_metres_away_does_not_merge():
    g = PlaceGraph()
    first = drive(g, 0, street(0.0, 0.0, 70.0), (0.0, 1.0))
    other = drive(g, 100, street(8.0, 0.0, 70.0), (0.0, 1.0))
    assert not set(first) & set(other)
    kinds = {e.kind for e in g.edges()}
    assert kinds == {"road"}, "parallel places must never be joined by a junction edge"


def test_crossing_streets_share_only_the_crossing_place():
    g = PlaceGraph()
    north = drive(g, 0, street(0.0, -35.0, 35.0), (0.0, 1.0))
    east = drive(g, 100, [(z, 0.0) for _, z in street(0.0, -35.0, 35.0)], (1.0, 0.0))
    shared = set(north) & set(east)
    assert len(shared) == 1, "the crossing point is one place of both streets; the rest differ (heading test)"
    (crossing,) = shared
    assert math.dist(g.places[crossing].centre, (0.0, 0.0)) < 2.0


def test_a_crossing_where_no_keyframe_met_gets_a_junction_edge():
    g = PlaceGraph()
    north = drive(g, 0, street(0.0, -35.0, 35.0), (0.0, 1.0))
    # the east street passes between two north keyframes, 2.5 m from each: no place is shared
    east = drive(g, 100, [(z, 1.75) for _, z in street(0.0, -33.25, 35.0)], (1.0, 0.0))
    assert not set(north) & set(east)
    junctions = [e for e in g.edges() if e.kind == "junction"]
    assert junctions, "a junction edge must let the planner turn where no drive turned"
    for e in junctions:
        assert e.length <= PlaceSettings().junction_radius
        assert {e.a, e.b} & set(north) and {e.a, e.b} & set(east)


def test_a_corner_taken_on_two_lines_is_one_road():
    g = PlaceGraph()
    drive(g, 0, street(0.0, 0.0, 21.0), (0.0, 1.0))
    # a second pass leaves the street 5 m sideways for 10 m, then comes back onto it
    drive(g, 100, [(0.0, 0.0), (0.0, 3.5), (5.0, 7.0), (5.0, 10.5), (5.0, 14.0), (0.0, 17.5), (0.0, 21.0)],
          (0.0, 1.0))
    edges = g.edges()
    segments = contract_segments([(e.a, e.b) for e in edges])
    assert len(segments) == 1, "one street, one segment: the weaker parallel chain is dropped"


def test_loop_closed_late_merges_drifted_passes():
    g = PlaceGraph()
    drive(g, 0, street(0.0, 0.0, 35.0), (0.0, 1.0))
    # the second pass drifted 6 m sideways (beyond the lateral limit) until SLAM closes the loop
    drifted = drive(g, 100, street(6.0, 0.0, 35.0), (0.0, 1.0))
    before = len(g.places)
    assert not set(drifted) & {g.place_of(k) for k in range(11)}
    assert g.add_loop(5, 105)
    assert len(g.places) == before - 1
    assert g.place_of(5) == g.place_of(105)


def test_loop_between_crossing_headings_does_not_merge():
    g = PlaceGraph()
    drive(g, 0, street(0.0, 0.0, 10.0), (0.0, 1.0))
    drive(g, 100, [(0.0, 5.0), (4.0, 5.0)], (1.0, 0.0))
    assert not g.add_loop(1, 100)


def test_shortcut_of_a_skipped_place_is_dropped():
    g = PlaceGraph()
    drive(g, 0, street(0.0, 0.0, 14.0), (0.0, 1.0))  # places every 3.5 m
    # a faster pass: keyframes 7 m apart, one place skipped each step
    drive(g, 100, street(0.0, 0.0, 14.0, step=7.0), (0.0, 1.0))
    edges = {(e.a, e.b) for e in g.edges()}
    p = [g.place_of(k) for k in range(5)]
    assert (min(p[0], p[2]), max(p[0], p[2])) not in edges
    assert len(edges) == 4


def test_contract_segments_splits_at_junctions_and_keeps_rings():
    segments = contract_segments([(0, 1), (1, 2), (2, 3), (3, 0), (2, 4)])
    assert sorted(len(s.edges) for s in segments) == [1, 4]
    ring = contract_segments([(0, 1), (1, 2), (2, 0)])
    assert len(ring) == 1 and len(ring[0].edges) == 3


def test_heading_of_reads_the_optical_axis():
    yaw = math.radians(30)  # camera turned towards +x
    pose = [math.cos(yaw), 0, math.sin(yaw), 0, 0, 1, 0, 0, -math.sin(yaw), 0, math.cos(yaw), 0]
    hx, hz = heading_of(pose)
    assert hx == pytest.approx(math.sin(yaw)) and hz == pytest.approx(math.cos(yaw))


def level_pose(x: float, z: float, yaw: float) -> list[float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return [c, 0.0, s, x, 0.0, 1.0, 0.0, 0.0, -s, 0.0, c, z]


def seen_from(graph: MapGraph, frame: int, world_xz: tuple[float, float]) -> list[float]:
    """The detector's point for a car centred at ``world_xz``, seen on ``frame`` (poses interpolated)."""
    from services.planner.map.landmarks import PoseTrack

    track = PoseTrack((kf.frame_index, kf.pose) for kf in graph.keyframes.values())
    j = next(i for i, f in enumerate(track.frames) if f >= frame)
    f0, f1 = track.frames[j - 1], track.frames[j]
    t = (frame - f0) / (f1 - f0)
    position = (1 - t) * track.translations[j - 1] + t * track.translations[j]
    rotation = track.rotations[j].as_matrix()
    local = rotation.T @ (np.array([world_xz[0], 0.5, world_xz[1]]) - position)
    local *= (np.linalg.norm(local) - 1.8) / np.linalg.norm(local)
    return [frame, *map(float, local)]


def two_pass_map(car_sightings: bool = True) -> MapGraph:
    """A 60 m street driven up and back; a parked car at (5, 30) seen (and counted) on both passes."""
    graph = MapGraph()
    ids = []
    for k, z in enumerate(np.arange(0.0, 60.1, 3.0)):
        ids.append(k)
        graph.add_keyframe(MapKeyframe(k, 10 * k, k, level_pose(0.0, float(z), 0.0)), k - 1 if k else None, 3.0)
    n = len(ids)
    for j, z in enumerate(np.arange(60.0, -0.1, -3.0)):
        kf = n + j
        graph.add_keyframe(MapKeyframe(kf, 10 * kf, kf, level_pose(3.3, float(z), math.pi)), kf - 1, 3.0)
    total = 2 * n
    for a in range(total - 1):
        if a == n - 1:
            graph.add_loop(a, a + 1)
            continue
        graph.set_counts(a, a + 1, Counts({"car": 0, "truck": 0}, 0))
    # The car at (5, 30) seen on frame 85 (pass 1, edge 8-9) and frame 295 (pass 2, edge 29-30), as the
    # detector reports it: the near surface, 1.8 m short of the centre along the viewing ray.
    up = Sighting(1, "car", 8, 9, [seen_from(graph, 85, (5.0, 30.0))])
    back = Sighting(2, "car", 29, 30, [seen_from(graph, 295, (5.0, 30.0))])
    graph.set_counts(8, 9, Counts({"car": 1, "truck": 0}, 1, sightings=(up,) if car_sightings else ()))
    if car_sightings:
        graph.set_counts(29, 30, Counts({"car": 1, "truck": 0}, 1, sightings=(back,)))
    else:  # no position: counted where the camera passed it, the edge beside pass 1's
        graph.set_counts(31, 32, Counts({"car": 1, "truck": 0}, 1))
    return graph


def test_a_parked_car_seen_on_two_passes_is_one_landmark():
    graph = two_pass_map()
    view = graph.places.view(graph)
    assert len(view.landmarks) == 1
    lm = view.landmarks[0]
    assert lm.sightings == 2 and lm.cls == "car"
    assert math.hypot(lm.position[0] - 5.0, lm.position[2] - 30.0) < 1.5
    assert sum(c["car"] for c in view.costs) == 1
    # the keyframe layer counts it once per pass
    assert sum(e.costs["car"] for e in graph.edges()) == 2


def test_without_positions_each_pass_counts_on_the_same_place_edge_once():
    graph = two_pass_map(car_sightings=False)
    view = graph.places.view(graph)
    assert not view.landmarks
    assert sum(c["car"] for c in view.costs) == 1, "two passes of one street: the most seen on one traversal"


def test_places_are_fewer_than_keyframes_and_plans_see_one_street():
    graph = two_pass_map()
    assert len(graph.places.places.places) <= len(graph.keyframes) // 2 + 1
    plan = run_plan(graph, parse_plan_request({"start": "0", "goal": "20"}, graph))
    assert plan["layer"] == "places" and plan["complete"]
    assert len(plan["paths"]) == 1
    assert plan["paths"][0]["cost"][1] == 1  # the car, once
    by_passes = run_plan(graph, parse_plan_request({"start": "0", "goal": "20", "layer": "keyframes"}, graph))
    assert by_passes["paths"][0]["nodes"][0] == 0


def test_new_poses_re_anchor_landmarks():
    graph = two_pass_map()
    before = graph.places.view(graph).landmarks[0].position
    shifted = {k: level_pose(kf.position[0] + 2.0, kf.position[2], 0.0 if k < 21 else math.pi)
               for k, kf in graph.keyframes.items()}
    graph.set_poses(1, shifted)
    after = graph.places.view(graph).landmarks[0].position
    assert after[0] == pytest.approx(before[0] + 2.0, abs=1e-6)
    assert graph.places.rebuilds == 2


def test_new_keyframes_extend_the_place_graph_without_a_rebuild():
    graph = two_pass_map()
    graph.places.view(graph)
    rebuilds = graph.places.rebuilds
    last = max(graph.keyframes)
    graph.add_keyframe(MapKeyframe(last + 1, 10 * (last + 1), last + 1, level_pose(3.3, -6.0, math.pi)), last, 3.0)
    graph.places.view(graph)
    assert graph.places.rebuilds == rebuilds
    assert graph.places.places.place_of(last + 1) is not None


def test_graph_json_has_both_layers_and_vehicles():
    graph = two_pass_map()
    out = graph.to_json()
    assert out["nodes"] and out["edges"]
    assert out["places"]["nodes"] and out["places"]["segments"]
    (vehicle,) = out["vehicles"]
    assert vehicle["class"] == "car" and len(vehicle["position"]) == 3 and "id" in vehicle


def test_vectorised_placement_equals_one_point_at_a_time():
    from services.planner.map.landmarks import PoseTrack

    rng = np.random.default_rng(3)
    poses = [(10 * k, level_pose(float(k), float(2 * k), 0.3 * k)) for k in range(6)]
    track = PoseTrack(poses)
    frames = rng.integers(-5, 60, 40)
    points = rng.normal(size=(40, 3)) * 5
    one_by_one = np.array([track.to_world(int(f), p) for f, p in zip(frames, points)])
    assert np.allclose(track.to_world_many(frames.astype(float), points), one_by_one, atol=1e-9)


def test_edge_locator_vectorised_equals_one_by_one():
    from services.planner.map.places import EdgeLocator

    rng = np.random.default_rng(5)
    centres = {i: (float(x), float(z)) for i, (x, z) in enumerate(rng.uniform(0, 100, (40, 2)))}
    edges = [(i, i + 1) for i in range(39)]
    locator = EdgeLocator(edges, centres)
    points = [tuple(p) for p in rng.uniform(0, 100, (30, 2))]
    assert locator.nearest_many(points) == [locator.nearest(p) for p in points]


def test_exports_read_the_planners_place_layer():
    from mopp.export import graph_layers

    layers = graph_layers(two_pass_map().to_json())
    assert layers["places"] and all("position" in p for p in layers["places"])
    assert layers["segments"] and all({"a", "b"} <= set(s) for s in layers["segments"])
    assert [v["class"] for v in layers["vehicles"]] == ["car"]


def street_with_cars(edge_order: list[int]) -> MapGraph:
    """A 60 m street, three parked cars 2.6 and 2.4 m apart, each counted on its own edge, in ``edge_order``."""
    graph = MapGraph()
    for k, z in enumerate(np.arange(0.0, 60.1, 3.0)):
        graph.add_keyframe(MapKeyframe(k, 10 * k, k, level_pose(0.0, float(z), 0.0)), k - 1 if k else None, 3.0)
    cars = {8: (5.0, 28.0), 9: (5.0, 30.6), 10: (5.0, 33.0)}  # edge a -> a + 1: its car, seen on frame 10 a + 5
    for a in edge_order:
        sightings = ()
        if a in cars:
            point = seen_from(graph, 10 * a + 5, cars[a])
            sightings = (Sighting(a, "car", a, a + 1, [point]),)
        graph.set_counts(a, a + 1, Counts({"car": len(sightings), "truck": 0}, 1, sightings=sightings))
    return graph


def test_equal_counts_arriving_in_another_order_give_equal_landmarks_and_plans():
    # The landmarks fuse greedily in the order the tracks were seen (first frame, track), not in the arrival
    # order of the counts, which a restart or a catch-up changes: equal inputs give equal plans (issue 22).
    # Here the order matters: fused forward the cars make landmarks at 29.3 and 33.0; fused in the backward
    # arrival order they would make 28.0 and 31.8.
    forward = street_with_cars(list(range(20)))
    backward = street_with_cars(list(reversed(range(20))))
    assert forward.to_json()["vehicles"] == backward.to_json()["vehicles"]
    assert forward.to_json()["places"] == backward.to_json()["places"]


def block_twice(live: bool, loops_late: bool) -> MapGraph:
    """A 36 m block driven twice, the second lap 5 m off the first (its places stay apart until the loops merge
    them), every seventh edge with an unlocated car and every eleventh with a truck; two loop closures.

    ``live``: the map is read (as a query or a graph publication would) after every keyframe and loop; ``loops_late``:
    the loops come after every keyframe instead of right after their later keyframe (a slow back end)."""
    poses = []
    for off in (0.0, 5.0):  # the second lap 5 m to the right on the first street, outside on the others
        poses += [level_pose(off, z, 0.0) for z in np.arange(0, 36, 3.0)]
        poses += [level_pose(x, 36 + off, math.pi / 2) for x in np.arange(0, 36, 3.0)]
        poses += [level_pose(36 + off, z, math.pi) for z in np.arange(36, 0, -3.0)]
        poses += [level_pose(x, off, -math.pi / 2) for x in np.arange(36, 0, -3.0)]
    half = len(poses) // 2
    loops = {half + 3: 3, half + 15: 15}
    graph = MapGraph()
    messages: list[tuple] = []
    for k, pose in enumerate(poses):
        messages.append(("keyframe", k, pose))
        if k in loops and not loops_late:
            messages.append(("loop", k, loops[k]))
        if k:
            messages.append(("counts", k - 1, {"car": int(k % 7 == 0), "truck": int(k % 11 == 0)}))
    if loops_late:
        messages += [("loop", a, b) for a, b in loops.items()]
    for kind, k, body in messages:
        if kind == "keyframe":
            graph.add_keyframe(MapKeyframe(k, 10 * k, k, body), k - 1 if k else None, 3.0)
        elif kind == "loop":
            graph.add_loop(k, body)
        else:
            graph.set_counts(k, k + 1, Counts(body, 1))
        if live and kind != "counts":
            graph.places.view(graph)
    return graph


def test_equal_inputs_give_equal_places_and_plans_whenever_the_map_was_read():
    # The place graph was built in arrival order: a live planner read between the messages (every query and
    # graph publication does) got other places, edges and counts than one that read the same map once at the
    # end; the moving and unlocated objects then sat on other place edges (issue 22). Now one canonical order.
    once = block_twice(live=False, loops_late=False)
    runs = [once, block_twice(live=True, loops_late=False), block_twice(live=True, loops_late=True)]
    maps = [run.to_json() for run in runs]
    assert len(maps[0]["places"]["nodes"]) < len(maps[0]["nodes"]) // 2 + 2, "the loops merged the two laps"
    for other in maps[1:]:
        assert other == maps[0]
    goal = max(once.keyframes)
    plans = [run_plan(run, parse_plan_request({"start": "0", "goal": str(goal)}, run)) for run in runs]
    assert plans[0]["layer"] == "places" and plans[0]["paths"]
    for plan in plans:
        plan.pop("elapsed_ms"), plan.pop("search_ms")  # timings, not results
    assert all(plan == plans[0] for plan in plans[1:])


def test_a_car_counted_on_its_edge_but_sighted_as_a_truck_is_one_truck_on_the_places():
    # The detector counts a far truck as a car on its edge and names the sighting by the whole track (truck,
    # services/detector/sightings.py): the landmark is the truck, and the edge's car is that truck, not one more.
    graph = two_pass_map()
    for (a, b), counts in list(graph.counts.items()):
        if counts.sightings:
            trucks = tuple(Sighting(s.track, "truck", s.a, s.b, s.points) for s in counts.sightings)
            graph.set_counts(a, b, Counts(dict(counts.counts), counts.revision + 1, sightings=trucks))
    view = graph.places.view(graph)
    assert [lm.cls for lm in view.landmarks] == ["truck"]
    assert sum(c["truck"] for c in view.costs) == 1
    assert sum(c["car"] for c in view.costs) == 0, "the car its edges counted is the truck landmark"
