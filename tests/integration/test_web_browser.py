"""``mopp web`` end to end in real headless Chromium: the live map as a map tool, two clicks, the Pareto routes.

The page is served by a real ``mopp web`` process on a real router and planner holding the small test
map (tests/integration/mapfeed.py). While the page is open the drive goes on, as real messages on the bus:
one more keyframe (it must appear, and become the vehicle's pose), its edge's counts with a parked car and a
truck (landmarks with their own symbols in the map and the legend), GNSS fixes (the planner georeferences
the map: a north arrow that must agree with the fixes) and a camera frame (a downscaled thumbnail). The scale
bar must match the distance between two keyframes on screen. Two mouse clicks on keyframes must give a route
table equal to ``mopp plan --json`` for those keyframes; the layer and thinning controls, built from
shared/plan.py, ask again. Screenshots go to bench/results/web-2026-12-22-*.png.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from bench.browser import Browser, find_chromium
from shared import keys
from shared.geodesy import Datum, enu_to_geodetic, map_to_enu
from shared.messages import EdgeCounts, GnssFix, KeyframeEvent, Sighting, StereoFrame
from shared.plan import LAYERS
from tests.conftest import REPO_ROOT, free_port
from tests.integration.webstack import open_bus, pick_query, wait_for_line

pytestmark = pytest.mark.integration
RESULTS = REPO_ROOT / "bench" / "results"
SCREENSHOT = RESULTS / "web-2026-12-22-routes.png"
SCREENSHOT_LIVE = RESULTS / "web-2026-12-22-live.png"
DATUM = Datum(48.137, 11.575, 35.0)  # the first camera looked 35 degrees east of north
CAMERA_SIZE = (480, 640)


@pytest.fixture
def chromium() -> str:
    path = find_chromium()
    if path is None:
        pytest.skip("no chromium on this machine: install Debian's 'chromium' package "
                    "(apt-get install -y chromium; .ci/run does it when it may)")
    return path


@pytest.fixture
def web_url(map_stack):
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "web", "--port", str(port), "--poll", "0.3",
                                "--connect", map_stack.endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    try:
        wait_for_line(process, "MOPP web page on http://127.0.0.1:")
        yield f"http://127.0.0.1:{port}/"
    finally:
        process.terminate()
        process.wait(10)
        process.stdout.close()


def mopp_plan_json(endpoint: str, start: int, goal: int, *options: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "mopp.cli", "plan", "--start", str(start), "--goal", str(goal),
                           *options, "--json", "--connect", endpoint], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def shown(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.2f}"


CENTRE = """(() => {{ const r = document.querySelector('#layer-nodes circle[data-id="{id}"]').getBoundingClientRect();
  return [r.left + r.width / 2, r.top + r.height / 2]; }})()"""
CHOOSE = """(() => {{ const s = document.querySelector('#{id}'); s.value = '{value}';
  s.dispatchEvent(new Event('change')); return s.value; }})()"""
ROWS = """[...document.querySelectorAll('#routes tbody tr')].map(tr => ({
  cost: JSON.parse(tr.dataset.cost), nodes: JSON.parse(tr.dataset.nodes),
  cells: [...tr.querySelectorAll('td')].slice(1).map(td => td.textContent)}))"""


POSE = """(() => { const m = document.querySelector('#pose-marker');
  return m ? [m.dataset.keyframe, m.dataset.source] : null; })()"""
# Screen pixels per map metre, measured between two keyframe dots, against the scale bar's own figures.
SCALE = """(() => {{ const c = (id) => {{ const r = document.querySelector(`#layer-nodes circle[data-id="${{id}}"]`)
  .getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; }};
  const [a, b] = [c({a}), c({b})], bar = document.querySelector('#scale-bar');
  const north = document.querySelector('#north-arrow');
  return {{ pixels: Math.hypot(b[0] - a[0], b[1] - a[1]), a, b, barMetres: Number(bar.dataset.metres),
           barPixels: Number(bar.dataset.pixels), label: bar.querySelector('text').textContent,
           north: north && [Number(north.dataset.dx), Number(north.dataset.dy)] }}; }})()"""
LEGEND = "[...document.querySelectorAll('#legend .entry')].map(e => e.dataset.key)"


async def drive(chromium: str, url: str, profile, stack, start: int, goal: int, expected_paths: int) -> dict:
    nodes, last = len(stack.events), stack.events[-1]
    seen: dict = {}
    async with Browser(chromium, free_port(), profile, size=(1280, 900)) as browser:
        await browser.navigate(url)
        await browser.wait_for(f"document.querySelectorAll('#layer-nodes circle').length === {nodes}")
        seen["pose_before"] = await browser.wait_for(POSE)  # the map's latest keyframe until a live one comes
        seen["camera_before"] = await browser.evaluate("document.querySelector('#camera').hidden")
        # The drive goes on while the page is open: a keyframe, its counts with two parked vehicles, GNSS
        # fixes, a camera frame; all appear without a reload.
        await grow(stack.endpoint, stack.events)
        await browser.wait_for(f"document.querySelectorAll('#layer-nodes circle').length === {nodes + 1}")
        seen["pose_after"] = await browser.wait_for(f"(() => {{ const p = {POSE}; "
                                                    f"return p && p[0] === '{last.id + 1}' ? p : null; }})()")
        await browser.wait_for("document.querySelector('#north-arrow') !== null")
        await browser.wait_for("document.querySelectorAll('#layer-vehicles .vehicle').length >= 2")
        seen["vehicles"] = await browser.evaluate(
            "[...document.querySelectorAll('#layer-vehicles .vehicle')].map(v => [v.dataset.class, v.tagName, "
            "v.getAttribute('class')])")
        seen["camera"] = await browser.wait_for(
            "(() => { const i = document.querySelector('#camera'); "
            "return !i.hidden && i.naturalWidth ? [i.naturalWidth, i.naturalHeight] : null; })()")
        seen["legend"] = await browser.evaluate(LEGEND)
        far = max(stack.events, key=lambda e: math.dist(e.pose[3::8], stack.events[0].pose[3::8]))
        seen["scale"] = await browser.evaluate(SCALE.format(a=stack.events[0].id, b=far.id))
        seen["scale_ends"] = (stack.events[0], far)
        seen["controls"] = await browser.evaluate(
            "[[...document.querySelectorAll('#plan-layer option')].map(o => o.value),"
            " [...document.querySelectorAll('#plan-thin option')].map(o => o.value)]")
        await browser.screenshot(SCREENSHOT_LIVE)
        await browser.wait_for("document.querySelector('#services [data-service=planner]') !== null")
        services = await browser.evaluate(
            "[...document.querySelectorAll('#services li')].map(li => li.dataset.service)")
        for node in (start, goal):
            x, y = await browser.evaluate(CENTRE.format(id=node))
            await browser.click(x, y)
        await browser.wait_for(f"document.querySelectorAll('#routes tbody tr').length === {expected_paths}")
        rows = await browser.evaluate(ROWS)
        info = await browser.evaluate("[document.querySelector('#plan-info').dataset.start, "
                                      "document.querySelector('#plan-info').dataset.goal]")
        paths_drawn = await browser.evaluate("document.querySelectorAll('#layer-paths .path').length")
        front_points = await browser.evaluate("document.querySelectorAll('#front .front-point').length")
        # Hover the second row: its route, and only it, is highlighted on the map and on the front.
        x, y = await browser.evaluate("(() => { const r = document.querySelectorAll('#routes tbody tr')[1]"
                                      ".getBoundingClientRect(); return [r.left + 5, r.top + r.height / 2]; })()")
        await browser.hover(x, y)
        highlighted = await browser.wait_for(
            "(() => { const p = [...document.querySelectorAll('#layer-paths .path.hl')].map(e => e.dataset.index);"
            " const f = [...document.querySelectorAll('#front .front-point.hl')].map(e => e.dataset.index);"
            " return p.length === 1 && f.length === 1 ? [p[0], f[0]] : null; })()")
        await browser.screenshot(SCREENSHOT)
        # The plan options: the keyframe layer, then at most 3 clearly different routes, asked again at once.
        await browser.evaluate(CHOOSE.format(id="plan-layer", value="keyframes"))
        await browser.wait_for("document.querySelector('#plan-info').textContent.includes('on the keyframes layer')")
        keyframe_rows = await browser.evaluate(ROWS)
        await browser.evaluate(CHOOSE.format(id="plan-thin", value="3"))
        await browser.wait_for("document.querySelector('#plan-info').textContent.includes('clearly different of')")
        thinned_rows = await browser.evaluate(ROWS)
        return {**seen, "services": services, "rows": rows, "info": info, "paths_drawn": paths_drawn,
                "front_points": front_points, "highlighted": highlighted, "console": browser.console,
                "keyframe_rows": keyframe_rows, "thinned_rows": thinned_rows}


def gnss_fix(event: KeyframeEvent) -> GnssFix:
    """The fix a receiver on the camera would give at this keyframe, for the map placed at :data:`DATUM`."""
    lat, lon, height = enu_to_geodetic(map_to_enu(np.array([event.pose[3::4]]), DATUM.heading), DATUM)
    return GnssFix("00", event.timestamp, float(lat[0]), float(lon[0]), float(height[0]), 0.5)


def northing(event: KeyframeEvent) -> float:
    return float(map_to_enu(np.array([event.pose[3::4]]), DATUM.heading)[0, 1])


async def grow(endpoint: str, events: list[KeyframeEvent]) -> None:
    """One more keyframe, its edge's counts with a parked car and truck beside it, the drive's GNSS fixes
    and one camera frame: the very messages SLAM, the detector and the replay send."""
    last = events[-1]
    new = KeyframeEvent(id=last.id + 1, frame_index=last.frame_index + 30, timestamp=last.timestamp + 3.0,
                        pose=list(last.pose[:11]) + [last.pose[11] + 3.0], prev_id=last.id,
                        prev_frame_index=last.frame_index, distance=3.0, sequence="00")
    frame = new.frame_index - 10
    sightings = [Sighting(900, "car", last.frame_index, new.frame_index, [[frame, -3.0, 1.0, 8.0]]),
                 Sighting(901, "truck", last.frame_index, new.frame_index, [[frame, 4.0, 1.0, 12.0]])]
    pattern = np.add.outer(np.arange(CAMERA_SIZE[0]), np.arange(CAMERA_SIZE[1])).astype(np.uint8)
    bus = await open_bus(endpoint)
    try:
        bus.put(keys.SLAM_KEYFRAME, new.encode())
        bus.put(keys.detector_edge(last.id, new.id), EdgeCounts(
            a=last.id, b=new.id, counts={"car": 1, "truck": 1}, rule="test-map", frames_processed=30,
            frames_skipped=0, first_frame=last.frame_index, last_frame=new.frame_index, sightings=sightings).encode())
        for event in [*events, new]:
            bus.put(keys.CAMERA_GNSS, gnss_fix(event).encode())
        bus.put(keys.CAMERA_STEREO, StereoFrame.from_arrays("00", new.frame_index, new.timestamp, pattern,
                                                            pattern).encode())
        await asyncio.sleep(0.2)  # let the samples leave before the session closes
    finally:
        bus.close()


def test_two_clicks_give_the_route_table_of_mopp_plan(map_stack, web_url, chromium, tmp_path) -> None:
    # Keyframes 14..31 lie on the streets driven once (the revisit doubles keyframes near the start).
    start, goal, plan = pick_query(map_stack, range(14, 32))
    started = time.perf_counter()
    seen = asyncio.run(drive(chromium, web_url, tmp_path / "profile", map_stack, start, goal, len(plan["paths"])))
    print(f"browser session {time.perf_counter() - started:.1f} s; screenshot {SCREENSHOT}")
    assert not [line for line in seen["console"] if line.startswith("exception")], seen["console"]
    assert {"router", "planner"} <= set(seen["services"])
    assert seen["info"] == [str(start), str(goal)]
    expected = mopp_plan_json(map_stack.endpoint, start, goal)
    assert len(expected["paths"]) >= 2
    assert [row["nodes"] for row in seen["rows"]] == [p["nodes"] for p in expected["paths"]]
    assert [row["cost"] for row in seen["rows"]] == [p["cost"] for p in expected["paths"]]
    assert [row["cells"] for row in seen["rows"]] == [
        [str(i), *map(shown, p["cost"]), str(len(p["nodes"]))] for i, p in enumerate(expected["paths"], 1)]
    assert seen["paths_drawn"] == seen["front_points"] == len(expected["paths"])
    assert seen["highlighted"] == ["1", "1"]
    assert 10_000 < SCREENSHOT.stat().st_size < 300_000 and 10_000 < SCREENSHOT_LIVE.stat().st_size < 300_000
    check_map_tool(seen, map_stack)
    by_keyframes = mopp_plan_json(map_stack.endpoint, start, goal, "--layer", "keyframes")
    assert [row["nodes"] for row in seen["keyframe_rows"]] == [p["nodes"] for p in by_keyframes["paths"]]
    thinned = mopp_plan_json(map_stack.endpoint, start, goal, "--layer", "keyframes", "--thin", "3")
    assert [row["nodes"] for row in seen["thinned_rows"]] == [p["nodes"] for p in thinned["paths"]]
    assert len(thinned["paths"]) <= 3 and thinned["thinned_from"] == len(by_keyframes["paths"])


def check_map_tool(seen: dict, stack) -> None:
    """What makes the page a map tool: pose, landmarks, camera, legend, scale bar, north, the plan controls."""
    last = stack.events[-1]
    assert seen["pose_before"] == [str(last.id), "map"] and seen["pose_after"] == [str(last.id + 1), "live"]
    assert seen["camera_before"] is True and seen["camera"] == [320, 240]  # 640x480 downscaled to 320 wide
    assert sorted((c, tag) for c, tag, _ in seen["vehicles"]) == [("car", "rect"), ("truck", "polygon")]
    assert {"keyframe", "edge-odometry", "edge-loop", "place", "landmark-car", "landmark-truck", "pose", "start",
            "goal", "routes"} <= set(seen["legend"])
    # The scale bar: a round length whose pixels agree with two keyframes' distance on screen (1 %).
    scale, (a, b) = seen["scale"], seen["scale_ends"]
    metres = math.dist(a.pose[3::8], b.pose[3::8])  # ground plane (x, z)
    assert scale["barMetres"] in (1, 2, 5, 10, 20, 50, 100) and scale["label"] == f"{scale['barMetres']} m"
    assert scale["barPixels"] / scale["barMetres"] == pytest.approx(scale["pixels"] / metres, rel=0.01)
    # North: the planner's fit of the fixes; the screen step between the two keyframes along the arrow is
    # their northing difference (so the arrow's sign and angle are right, not just present).
    dx, dy = scale["north"]
    assert (dx, dy) == pytest.approx((-math.sin(math.radians(DATUM.heading)), -math.cos(math.radians(DATUM.heading))),
                                     abs=0.01)
    step = np.subtract(scale["b"], scale["a"])
    along = float(step @ np.array([dx, dy])) / (scale["pixels"] / metres)
    assert along == pytest.approx(northing(b) - northing(a), abs=0.2)
    assert seen["controls"] == [list(LAYERS), ["", "8", "3"]]
