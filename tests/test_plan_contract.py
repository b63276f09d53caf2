"""The planner's query contract (shared/plan.py), the typed Sighting and labelled keyframe ids, without the bus."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.bus import split_parameters
from shared.keyframe_id import MAX_ID, MAX_INDEX, format_id, labeled_id, parse_id, split_id
from shared.messages import EdgeCounts, MessageError, Sighting, decode
from shared.plan import (
    PLAN_PARAMETERS,
    GraphReply,
    PlanReply,
    ReplyError,
    StatsReply,
    graph_since,
    plan_parameters,
    plan_selector,
)

# --- parameters and the selector encoder -------------------------------------------------------


def test_one_parameter_list_with_room_for_geographic_endpoints():
    assert {"start", "goal", "start_xy", "goal_xy", "start_latlon", "goal_latlon", "objectives", "max_paths",
            "all_paths", "layer", "thin"} == set(PLAN_PARAMETERS)
    from services.planner.requests import KNOWN_PARAMETERS

    assert set(KNOWN_PARAMETERS) == set(PLAN_PARAMETERS), "the planner accepts exactly the contract's names"


@given(st.dictionaries(st.sampled_from(PLAN_PARAMETERS), st.text(max_size=30), min_size=1))
def test_every_value_survives_the_selector_unchanged_and_adds_no_parameter(request):
    text = plan_selector("mopp/plan", request)
    key, _, parameters = text.partition("?")
    assert key == "mopp/plan"
    decoded = split_parameters(parameters)
    assert set(decoded) <= set(request) and not decoded.repeated
    for name, value in request.items():
        if value.strip():  # the receiver strips surrounding blanks; a blank value may vanish entirely
            assert decoded[name] == value.strip()


def test_unknown_parameters_are_refused_before_anything_is_sent():
    with pytest.raises(ValueError, match="unknown parameter.*'drop'"):
        plan_selector("mopp/plan", {"start": 1, "goal": 2, "drop": "all"})


def test_graph_since_reads_only_integers():
    assert graph_since(split_parameters("since=42")) == 42
    for bad in ("x", "4.2", "", "1" * 30, "٣"):
        with pytest.raises(ValueError, match="since must be a graph version"):
            graph_since({"since": bad})


def test_lists_and_flags_of_a_json_body():
    assert plan_parameters({"start": 3, "goal": 4, "all_paths": True, "objectives": ["car", "distance"]}) == {
        "start": "3", "goal": "4", "objectives": "car,distance", "all_paths": "1"}


# --- typed replies -----------------------------------------------------------------------------

PLACES_REPLY = {
    "start": 3, "goal": 9, "objectives": ["distance", "car"], "layer": "places",
    "paths": [{"nodes": [3, 5, 9], "places": [1, 2, 4], "segments": [7], "cost": [12.5, 1]}],
    "complete": True, "thinned_from": 4, "reason": None, "pending_edges": [[5, 6]],
    "graph": {"version": 8, "nodes": 10}, "elapsed_ms": 1.25, "search_ms": 0.5, "labels_expanded": 17,
}


def test_a_plan_reply_round_trips_exactly():
    reply = PlanReply.from_json(PLACES_REPLY)
    assert reply.paths[0].segments == [7] and reply.graph_version == 8 and reply.thinned_from == 4
    assert reply.to_json() == PLACES_REPLY
    assert list(reply.to_json()) == list(PLACES_REPLY), "the field order of the wire form is kept"


@pytest.mark.parametrize("broken, message", [
    ([], "expected a JSON object"),
    ({**PLACES_REPLY, "start": "3"}, "'start' must be an integer"),
    ({**PLACES_REPLY, "paths": {}}, "'paths' must be a list"),
    ({**PLACES_REPLY, "paths": [{"nodes": [1, "x"], "cost": [1]}]}, "nodes must be a list of integer ids"),
    ({**PLACES_REPLY, "layer": "roads"}, "layer must be one of"),
])
def test_a_malformed_plan_reply_is_one_clear_error(broken, message):
    with pytest.raises(ReplyError, match=message):
        PlanReply.from_json(broken)


def test_the_planner_builds_its_reply_through_the_contract():
    from services.planner.map.graph import Counts, GraphSettings, MapGraph, MapKeyframe
    from services.planner.requests import parse_plan_request, run_plan

    graph = MapGraph(GraphSettings(proximity=False))
    for k in range(4):
        graph.add_keyframe(MapKeyframe(k, k, float(k), [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, float(k)]),
                           k - 1 if k else None, 1.0)
    for k in range(3):
        graph.set_counts(k, k + 1, Counts({"car": k, "truck": 0}, 1))
    for layer in ("keyframes", "places"):
        body = run_plan(graph, parse_plan_request({"start": "0", "goal": "3", "layer": layer}, graph))
        assert PlanReply.from_json(body).to_json() == body


def test_graph_replies_full_and_unchanged():
    unchanged = GraphReply.from_json(GraphReply.unchanged_json(12))
    assert unchanged.unchanged and unchanged.version == 12 and unchanged.to_json() == {"version": 12,
                                                                                         "unchanged": True}
    body = {"version": 3, "nodes": [{"id": 0, "position": [0, 0, 0]}], "edges": [{"a": 0, "b": 1}],
            "places": {"nodes": []}, "vehicles": [{"id": 1, "class": "car"}]}
    full = GraphReply.from_json(body)
    assert not full.unchanged and full.places == {"nodes": []} and full.to_json() is body
    with pytest.raises(ReplyError, match="integer 'id'"):
        GraphReply.from_json({"version": 3, "nodes": [{"position": [0, 0, 0]}]})
    with pytest.raises(ReplyError, match="missing 'version'"):
        GraphReply.from_json({"nodes": []})


def test_stats_reply_keeps_what_the_service_adds():
    body = {"service": "slam", "pid": 4, "uptime_s": 2.5, "counters": {"frames": 3, "rejected:mopp/x": 1},
            "frames_seen": {"00": [[0, 9]]}}
    stats = StatsReply.from_json(body)
    assert stats.summary_counters() == {"frames": 3} and stats.to_json() == body
    assert StatsReply.from_json({"counters": {}}, key="car1/stats/detector").service == "detector"
    with pytest.raises(ReplyError, match="counters must be an object"):
        StatsReply.from_json({"service": "slam", "counters": [1]})


# --- the typed sighting: same bytes as the untyped form ------------------------------------------


def test_a_typed_sighting_has_the_bytes_of_the_old_map():
    untyped = {"track": 7, "cls": "car", "a": 2, "b": 3, "points": [[40, 1.25, -0.5, 12.0], [41, 1.0, -0.5, 11.5]]}
    typed = Sighting(7, "car", 2, 3, [[40, 1.25, -0.5, 12.0], [41, 1.0, -0.5, 11.5]])
    args = (2, 3, {"car": 1}, "tracked", 10, 0)
    old_bytes = EdgeCounts(*args, sightings=[untyped]).encode()  # what stored state files hold
    assert EdgeCounts(*args, sightings=[typed]).encode() == old_bytes
    decoded = decode(EdgeCounts, old_bytes)
    assert decoded.sightings == [typed] and isinstance(decoded.sightings[0].points[0][0], int)
    assert decoded.encode() == old_bytes, "decoding and encoding again changes nothing"
    assert msgpack.unpackb(old_bytes)["sightings"] == [untyped]


def test_a_sighting_with_an_extra_key_is_refused():
    bad = {"track": 1, "cls": "car", "a": 0, "b": 1, "points": [], "colour": "red"}
    with pytest.raises(MessageError, match="sighting"):
        decode(EdgeCounts, EdgeCounts(0, 1, {"car": 1}, "tracked", 1, 0, sightings=[bad]).encode())
    with pytest.raises(MessageError, match="sighting"):
        Sighting.from_wire(bad)


# --- keyframe ids with a vehicle label ------------------------------------------------------------


@given(st.one_of(st.none(), st.sampled_from("abcxyzABCXYZ")), st.integers(0, MAX_INDEX))
def test_labelled_ids_round_trip_and_stay_exact_in_javascript(label, index):
    key = labeled_id(label, index)
    assert split_id(key) == (label, index)
    assert 0 <= key <= MAX_ID < 2**53 and float(key) == key
    assert parse_id(format_id(key)) == key
    if label is None:
        assert key == index, "a plain id is its own index: every stored map keeps its ids"


@pytest.mark.parametrize("label", ["", "ab", "1", "é", "*"])
def test_a_label_is_one_ascii_letter(label):
    with pytest.raises(ValueError, match="one ASCII letter"):
        labeled_id(label, 1)
