"""GNSS through the bus: a real router and planner, fixes published from the real street's OXTS packets.

Until the KITTI raw source publishes ``camera/gnss`` itself, a small publisher here turns the packets of
``kitti-raw-0926/oxts`` (shared/oxts.py) into :class:`GnssFix` messages, as that source will. The keyframes
are the same GPS track expressed in a map rotated by a known heading, so the fitted datum is known exactly.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from services.planner.map.gnss import GnssTrack
from shared import keys
from shared.geodesy import Datum, geodetic_to_enu
from shared.messages import GnssFix, KeyframeEvent
from shared.oxts import read_oxts_folder
from tests.conftest import free_port, require_shared
from tests.integration.test_planner_service import mopp, raw_get

pytestmark = pytest.mark.integration

MAP_HEADING = 325.0  # the first camera looked 35 degrees west of north


def street_map() -> tuple[list[GnssFix], list[KeyframeEvent]]:
    packets = read_oxts_folder(require_shared("data", "kitti-raw-0926", "oxts"))
    fixes = [GnssFix("r0926", p.time, p.latitude, p.longitude, p.altitude, p.accuracy) for p in packets]
    lat, lon, alt = (np.array([getattr(p, name) for p in packets]) for name in ("latitude", "longitude", "altitude"))
    east, north, up = geodetic_to_enu(lat, lon, alt, Datum(lat[0], lon[0], 0.0, alt[0])).T
    h = math.radians(MAP_HEADING)
    x, z = east * math.cos(h) - north * math.sin(h), east * math.sin(h) + north * math.cos(h)
    times = np.array([p.time for p in packets])
    events = []
    for k, t in enumerate(np.arange(times[0], times[-1], 0.5)):
        px, py, pz = (float(np.interp(t, times, v)) for v in (x, -up, z))
        prev = k - 1 if k else None
        events.append(KeyframeEvent(k, 5 * k, float(t), [1.0, 0, 0, px, 0, 1.0, 0, py, 0, 0, 1.0, pz], prev,
                                    5 * prev if k else None, 5.0 if k else 0.0))
    return fixes, events


def test_the_planner_georeferences_the_street_from_published_fixes(make_stack, endpoint, tmp_path):
    fixes, events = street_map()
    kept = GnssTrack()
    expected_fixes = sum(kept.add(fix) for fix in fixes)  # the planner keeps one per 50 ms
    stack = make_stack(["router", "planner"])

    async def feed(bus):
        for event in events:
            bus.put(keys.SLAM_KEYFRAME, event.encode())
        for fix in fixes:
            bus.put(keys.CAMERA_GNSS, fix.encode())
        bus.put(keys.CAMERA_GNSS, b"\x93not a fix")  # a corrupt message is dropped, the rest kept
        for _ in range(100):
            graph = (await bus.get(keys.GRAPH))[0].json()
            if graph["georeference"] and (graph["gnss"]["fixes"], len(graph["nodes"])) == (expected_fixes, len(events)):
                return graph
            await asyncio.sleep(0.1)
        raise AssertionError(f"the planner did not georeference the map: {graph.get('gnss')}")

    graph = stack.call(feed)
    fitted = graph["georeference"]
    # (the planner keeps one fix per 50 ms, the keyframes were placed on every packet: a few cm of residual)
    assert fitted["heading"] == pytest.approx(MAP_HEADING, abs=0.01) and fitted["rms_m"] < 0.1
    assert fitted["pairs"] == len(events) and fitted["span_m"] > 100
    # a plan between two latitudes/longitudes of the drive, through a plain Zenoh get
    start, goal = fixes[10], fixes[-10]
    [(kind, text)] = raw_get(endpoint, f"mopp/plan?start_latlon={start.latitude},{start.longitude}"
                                       f"&goal_latlon={goal.latitude},{goal.longitude}&layer=keyframes")
    assert kind == "ok", text
    plan = json.loads(text)
    assert plan["start"] == round((start.timestamp - events[0].timestamp) / 0.5)
    assert plan["goal"] == round((goal.timestamp - events[0].timestamp) / 0.5)
    by_cli = mopp(endpoint, "plan", "--latlon", "--start", f"{start.latitude},{start.longitude}",
                  "--goal", f"{goal.latitude},{goal.longitude}", "--layer", "keyframes", "--json")
    assert by_cli.returncode == 0, by_cli.stderr
    assert (json.loads(by_cli.stdout)["start"], json.loads(by_cli.stdout)["goal"]) == (plan["start"], plan["goal"])
    # the GeoJSON needs no --datum, and its keyframes lie on the GPS track
    out = tmp_path / "street.geojson"
    result = mopp(endpoint, "export", "geojson", "--out", str(out))
    assert result.returncode == 0, result.stderr
    doc = json.loads(out.read_text())
    assert doc["mopp"]["datum"]["source"] == "gnss"
    points = {f["properties"]["id"]: f["geometry"]["coordinates"] for f in doc["features"]
              if f["properties"]["layer"] == "keyframe"}
    reference = Datum(fixes[0].latitude, fixes[0].longitude)
    for event in events[::10]:
        lon, lat = points[event.id]
        fix_lat = np.interp(event.timestamp, [f.timestamp for f in fixes], [f.latitude for f in fixes])
        fix_lon = np.interp(event.timestamp, [f.timestamp for f in fixes], [f.longitude for f in fixes])
        e, n, _ = (geodetic_to_enu([lat], [lon], [0.0], reference) - geodetic_to_enu([fix_lat], [fix_lon], [0.0],
                                                                                   reference))[0]
        assert math.hypot(e, n) < 0.05


COMPASS = """(() => {
  const line = document.querySelector('#compass .north-arrow');
  const label = document.querySelector('#compass .north-label');
  const bar = document.querySelector('#compass .scale-label');
  if (!line || !label || !bar) return null;
  const v = (name) => parseFloat(line.getAttribute(name));
  return {dx: v('x2') - v('x1'), dy: v('y2') - v('y1'), label: label.textContent, scale: bar.textContent};
})()"""


@pytest.mark.slow
def test_the_web_page_shows_north_and_a_scale_on_a_georeferenced_map(make_stack, endpoint, tmp_path):
    from bench.browser import Browser, find_chromium
    from tests.integration.webstack import wait_for_line

    chromium = find_chromium()
    if chromium is None:
        pytest.skip("no chromium on this machine")
    fixes, events = street_map()
    stack = make_stack(["router", "planner"])

    async def feed(bus):
        for event in events:
            bus.put(keys.SLAM_KEYFRAME, event.encode())
        for fix in fixes:
            bus.put(keys.CAMERA_GNSS, fix.encode())
        for _ in range(100):
            if (await bus.get(keys.GRAPH))[0].json()["georeference"]:
                return
            await asyncio.sleep(0.1)
        raise AssertionError("the planner did not georeference the map")

    stack.call(feed)
    port = free_port()
    web = subprocess.Popen([sys.executable, "-m", "mopp.cli", "web", "--port", str(port), "--poll", "0.3",
                            "--connect", endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    async def look() -> dict:
        async with Browser(chromium, free_port(), tmp_path / "profile") as browser:
            await browser.navigate(f"http://127.0.0.1:{port}/")
            return await browser.wait_for(COMPASS)

    try:
        wait_for_line(web, "MOPP web page on http://127.0.0.1:")
        compass = asyncio.run(look())
    finally:
        web.terminate()
        web.wait(10)
        web.stdout.close()
    # North, as the page draws it (x right, y down on screen), is the map's (-sin h, cos h) in (x, z).
    h = math.radians(MAP_HEADING)
    assert compass["label"] == "N" and compass["scale"] in ("10 m", "20 m", "50 m", "100 m")
    length = math.hypot(compass["dx"], compass["dy"])
    assert compass["dx"] / length == pytest.approx(-math.sin(h), abs=0.01)
    assert compass["dy"] / length == pytest.approx(-math.cos(h), abs=0.01)
