"""``mopp web`` end to end in real headless Chromium: the live map, two clicks, the Pareto routes.

The page is served by a real ``mopp web`` process on a real router and planner holding the small test
map (tests/integration/mapfeed.py); a keyframe sent while the page is open must appear. Two mouse
clicks on keyframes must give a route table equal to ``mopp plan --json`` for those keyframes. A
screenshot goes to bench/results/web-page.png.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time

import pytest

from bench.browser import Browser, find_chromium
from shared import keys
from shared.messages import KeyframeEvent
from tests.conftest import REPO_ROOT, free_port
from tests.integration.webstack import open_bus, pick_query, wait_for_line

pytestmark = pytest.mark.integration
SCREENSHOT = REPO_ROOT / "bench" / "results" / "web-page.png"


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


async def drive(chromium: str, url: str, profile, stack, start: int, goal: int, expected_paths: int) -> dict:
    nodes = len(stack.events)
    async with Browser(chromium, free_port(), profile) as browser:
        await browser.navigate(url)
        await browser.wait_for(f"document.querySelectorAll('#layer-nodes circle').length === {nodes}")
        # The map grows while the page is open: one more keyframe from "SLAM" appears without a reload.
        await grow(stack.endpoint, stack.events[-1])
        await browser.wait_for(f"document.querySelectorAll('#layer-nodes circle').length === {nodes + 1}")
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
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        await browser.screenshot(SCREENSHOT)
        # The plan options: the keyframe layer, then at most 3 clearly different routes, asked again at once.
        await browser.evaluate(CHOOSE.format(id="plan-layer", value="keyframes"))
        await browser.wait_for("document.querySelector('#plan-info').textContent.includes('on the keyframes layer')")
        keyframe_rows = await browser.evaluate(ROWS)
        await browser.evaluate(CHOOSE.format(id="plan-thin", value="3"))
        await browser.wait_for("document.querySelector('#plan-info').textContent.includes('clearly different of')")
        thinned_rows = await browser.evaluate(ROWS)
        return {"services": services, "rows": rows, "info": info, "paths_drawn": paths_drawn,
                "front_points": front_points, "highlighted": highlighted, "console": browser.console,
                "keyframe_rows": keyframe_rows, "thinned_rows": thinned_rows}


async def grow(endpoint: str, last: KeyframeEvent) -> None:
    bus = await open_bus(endpoint)
    try:
        bus.put(keys.SLAM_KEYFRAME, KeyframeEvent(
            id=last.id + 1, frame_index=last.frame_index + 30, timestamp=last.timestamp + 3.0,
            pose=list(last.pose[:11]) + [last.pose[11] + 3.0], prev_id=last.id, prev_frame_index=last.frame_index,
            distance=3.0, sequence="00").encode())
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
    assert SCREENSHOT.stat().st_size > 10_000
    by_keyframes = mopp_plan_json(map_stack.endpoint, start, goal, "--layer", "keyframes")
    assert [row["nodes"] for row in seen["keyframe_rows"]] == [p["nodes"] for p in by_keyframes["paths"]]
    thinned = mopp_plan_json(map_stack.endpoint, start, goal, "--layer", "keyframes", "--thin", "3")
    assert [row["nodes"] for row in seen["thinned_rows"]] == [p["nodes"] for p in thinned["paths"]]
    assert len(thinned["paths"]) <= 3 and thinned["thinned_from"] == len(by_keyframes["paths"])
