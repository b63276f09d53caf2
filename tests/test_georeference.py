"""The map's georeference: fitted from keyframes and GNSS fixes, kept across restarts, used by plans and export."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mopp.export import main as export_main
from mopp.export import map_geojson
from services.planner.map.gnss import MIN_FIX_INTERVAL_S, GnssTrack
from services.planner.map.state import PlannerState
from services.planner.requests import PlanRequestError, parse_plan_request
from shared.geodesy import Datum, geodetic_to_enu, latlon_to_map_xz, map_to_lonlat
from shared.georeference import fit_georeference
from shared.messages import GnssFix, KeyframeEvent
from shared.oxts import read_oxts_folder
from shared.store import MessageStore
from tests.conftest import require_shared

# Where the synthetic drives' first camera stands: Karlsruhe, looking 60 degrees east of north.
TRUTH = Datum(49.0115, 8.4230, 60.0, 115.0)


def curved_drive(n: int = 30) -> np.ndarray:
    """Map positions (x right, y down, z forward) of a drive that bends right by 90 degrees."""
    angle = np.linspace(0.0, math.pi / 2, n)
    return np.column_stack([40.0 * (1 - np.cos(angle)), np.zeros(n), 40.0 * np.sin(angle)])


def keyframe_events(points: np.ndarray, dt: float = 0.5) -> list[KeyframeEvent]:
    events = []
    for k, (x, y, z) in enumerate(points):
        prev = k - 1 if k else None
        step = float(np.linalg.norm(points[k] - points[k - 1])) if k else 0.0
        events.append(KeyframeEvent(k, 5 * k, dt * k, [1.0, 0, 0, x, 0, 1.0, 0, y, 0, 0, 1.0, z], prev,
                                    5 * prev if k else None, step))
    return events


def fixes_along(points: np.ndarray, datum: Datum, dt: float = 0.5, per_keyframe: int = 5,
                noise_m: float = 0.0, seed: int = 3) -> list[GnssFix]:
    """GNSS fixes at ``per_keyframe`` times per keyframe interval, on the drive placed at ``datum``."""
    times = np.arange(0, (len(points) - 1) * per_keyframe + 1) * dt / per_keyframe
    fine = np.column_stack([np.interp(times, np.arange(len(points)) * dt, points[:, k]) for k in range(3)])
    fine[:, [0, 2]] += np.random.default_rng(seed).normal(0.0, noise_m, (len(fine), 2))
    lonlat = map_to_lonlat(fine, datum)
    return [GnssFix("t", float(t), float(lat), float(lon), datum.height - float(y), 0.3)
            for t, (lon, lat), y in zip(times, lonlat, fine[:, 1])]


def feed(state: PlannerState, points: np.ndarray, datum: Datum, **kwargs) -> None:
    for event in keyframe_events(points):
        state.on_keyframe(event)
    for fix in fixes_along(points, datum, **kwargs):
        state.on_gnss(fix)


def test_the_planner_recovers_heading_and_origin_from_noisy_fixes() -> None:
    state = PlannerState()
    feed(state, curved_drive(), TRUTH, noise_m=0.3)
    fit = state.graph.georeference
    assert fit is not None and fit.pairs == 30
    assert fit.datum.heading == pytest.approx(TRUTH.heading, abs=0.5)
    east, north, _ = geodetic_to_enu([fit.datum.latitude], [fit.datum.longitude], [TRUTH.height], TRUTH)[0]
    assert math.hypot(east, north) < 0.3  # the first camera's position, from fixes with 0.3 m noise
    assert 0.05 < fit.rms_m < 0.5 and fit.datum.height == pytest.approx(TRUTH.height, abs=0.3)


def test_the_georeference_waits_for_enough_map_then_follows_it() -> None:
    state = PlannerState()
    points = curved_drive()
    events, fixes = keyframe_events(points), fixes_along(points, TRUTH)
    for fix in fixes:
        state.on_gnss(fix)
    assert state.graph.georeference is None  # fixes alone, no keyframes
    state.on_keyframe(events[0])
    state.on_keyframe(events[1])
    assert state.graph.georeference is None  # two keyframes 2 m apart: the heading is not determined yet
    for event in events[2:]:
        state.on_keyframe(event)
    assert state.graph.georeference.datum.heading == pytest.approx(TRUTH.heading, abs=1e-6)
    assert state.graph.to_json()["georeference"]["pairs"] == 30


def test_keyframes_outside_the_fixes_or_in_an_outage_are_left_out() -> None:
    state = PlannerState()
    points = curved_drive()
    for event in keyframe_events(points):
        state.on_keyframe(event)
    fixes = fixes_along(points, TRUTH, per_keyframe=1)
    for fix in fixes[:10] + fixes[20:25]:  # a 5 s outage between keyframes 9 and 20, none after 24
        state.on_gnss(fix)
    assert state.graph.georeference.pairs == 15


def test_the_track_keeps_one_fix_per_interval_in_time_order() -> None:
    track = GnssTrack()
    fixes = [GnssFix("t", t, 49.0, 8.4, 100.0) for t in (1.0, 0.0, 1.0 + MIN_FIX_INTERVAL_S / 2, 0.5, 2.0)]
    assert [track.add(f) for f in fixes] == [True, True, False, True, True]
    assert track.times == [0.0, 0.5, 1.0, 2.0]


def test_the_georeference_survives_a_restart(tmp_path: Path) -> None:
    store = MessageStore(tmp_path / "planner.sqlite")
    state = PlannerState(store=store)
    feed(state, curved_drive(), TRUTH, noise_m=0.2)
    before = state.graph.georeference
    store.close()
    again = PlannerState(store=MessageStore(tmp_path / "planner.sqlite"))
    applied = again.recover()
    assert applied.bad == 0 and len(again.graph.gnss) == len(state.graph.gnss) > 30
    assert again.graph.georeference == before


def test_plans_start_and_end_at_a_latitude_longitude() -> None:
    state = PlannerState()
    points = curved_drive()
    feed(state, points, TRUTH)
    lon_a, lat_a = map_to_lonlat(points[[3]] + [1.0, 0.0, 0.0], TRUTH)[0]  # a metre beside keyframe 3
    lon_b, lat_b = map_to_lonlat(points[[25]], TRUTH)[0]
    request = parse_plan_request({"start_latlon": f"{lat_a},{lon_a}", "goal_latlon": f"{lat_b:.8f},{lon_b:.8f}"},
                                 state.graph)
    assert (request.start, request.goal) == (3, 25)
    far_lon, far_lat = map_to_lonlat(np.array([[0.0, 0.0, 2000.0]]), TRUTH)[0]
    for params, message in (
        ({"start_latlon": f"{far_lat},{far_lon}", "goal": "1"}, "m from the nearest keyframe"),
        ({"start_latlon": "49.0", "goal": "1"}, "start_latlon must be two numbers LAT,LON"),
        ({"start_latlon": "91,8", "goal": "1"}, "latitude in \\[-90, 90\\]"),
        ({"start_latlon": "49,8", "start": "2", "goal": "1"}, "give one of start, start_latlon"),
    ):
        with pytest.raises(PlanRequestError, match=message):
            parse_plan_request(params, state.graph)
    bare = PlannerState()
    for event in keyframe_events(points):
        bare.on_keyframe(event)
    with pytest.raises(PlanRequestError, match="needs a georeferenced map"):
        parse_plan_request({"start_latlon": f"{lat_a},{lon_a}", "goal": "1"}, bare.graph)


def test_export_takes_the_maps_own_georeference(tmp_path: Path, capsys) -> None:
    state = PlannerState()
    points = curved_drive()
    feed(state, points, TRUTH)
    graph = state.graph.to_json()
    (tmp_path / "g.json").write_text(json.dumps(graph))
    assert export_main(["geojson", "--graph", str(tmp_path / "g.json"), "--out", str(tmp_path / "m.geojson")]) == 0
    doc = json.loads((tmp_path / "m.geojson").read_text())
    assert doc["mopp"]["datum"]["source"] == "gnss"
    keyframes = [f["geometry"]["coordinates"] for f in doc["features"] if f["properties"]["layer"] == "keyframe"]
    expected = map_to_lonlat(points, TRUTH)
    east_north = geodetic_to_enu([p[1] for p in keyframes], [p[0] for p in keyframes], [0.0] * 30, TRUTH)
    truth_en = geodetic_to_enu(expected[:, 1], expected[:, 0], [0.0] * 30, TRUTH)
    assert np.abs(east_north - truth_en)[:, :2].max() < 0.01  # metres
    # an explicit datum still wins, and says so
    assert map_geojson(graph, Datum(48.0, 11.0))["mopp"]["datum"]["source"] == "given"
    bare = dict(graph, georeference=None)
    (tmp_path / "bare.json").write_text(json.dumps(bare))
    capsys.readouterr()
    assert export_main(["geojson", "--graph", str(tmp_path / "bare.json"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "not georeferenced" in err and err.count("\n") == 1
    (tmp_path / "odd.json").write_text(json.dumps(dict(graph, georeference={"latitude": "north"})))
    assert export_main(["geojson", "--graph", str(tmp_path / "odd.json"), "--out", str(tmp_path / "x")]) == 2
    assert "georeference is not" in capsys.readouterr().err


def test_the_fit_on_the_real_street_gps_track() -> None:
    # The OXTS track of kitti-raw-0926 placed as a map rotated by a known heading: the fit undoes it exactly.
    packets = read_oxts_folder(require_shared("data", "kitti-raw-0926", "oxts"))
    lat = np.array([p.latitude for p in packets])
    lon = np.array([p.longitude for p in packets])
    alt = np.array([p.altitude for p in packets])
    origin = Datum(float(lat[0]), float(lon[0]), 0.0, float(alt[0]))
    east, north, up = geodetic_to_enu(lat, lon, alt, origin).T
    h = math.radians(-35.0)  # map forward 35 degrees west of north
    x, z = east * math.cos(h) - north * math.sin(h), east * math.sin(h) + north * math.cos(h)
    fit = fit_georeference(np.column_stack([x, -up, z]), lat, lon, alt)
    assert fit.pairs == len(packets) and fit.span_m > 100 and fit.rms_m < 0.01
    assert fit.datum.heading == pytest.approx(325.0, abs=1e-6)
    assert latlon_to_map_xz(lat[-1], lon[-1], fit.datum) == pytest.approx((x[-1], z[-1]), abs=0.01)


def test_fixes_that_move_the_datum_move_the_graph_version_for_pollers() -> None:
    # mopp/graph?since=V answers "unchanged" while the version is V: a datum moved by fixes alone must bump it
    state = PlannerState()
    points = curved_drive()
    for event in keyframe_events(points):
        state.on_keyframe(event)
    fixes = fixes_along(points, TRUTH, noise_m=0.3)
    for fix in fixes[: len(fixes) // 2]:
        state.on_gnss(fix)
    first = state.graph.to_json()
    assert first["georeference"] is not None
    state.graph.refresh_georeference()
    assert state.graph.version == first["version"]  # nothing new: no bump
    for fix in fixes[len(fixes) // 2:]:
        state.on_gnss(fix)
    assert state.graph.version == first["version"]  # fixes alone do not bump on arrival...
    state.graph.refresh_georeference()
    assert state.graph.version == first["version"] + 1  # ...but the refit that moved the datum does
    assert state.graph.to_json()["georeference"]["pairs"] > first["georeference"]["pairs"]
