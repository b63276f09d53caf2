"""``mopp web`` handlers against a real router and planner holding the small test map."""

from __future__ import annotations

import asyncio

import orjson
import pytest
from aiohttp.test_utils import TestClient, TestServer

from mopp.web.server import LiveView, make_app, plan_selector_from_query
from shared import keys
from shared.messages import KeyframeEvent
from tests.integration.webstack import open_bus, plan_of

pytestmark = pytest.mark.integration
VOLATILE = ("elapsed_ms", "search_ms")


def without_timings(plan: dict) -> dict:
    return {k: v for k, v in plan.items() if k not in VOLATILE}


async def with_client(endpoint: str, work, poll_s: float = 0.2):
    bus = await open_bus(endpoint)
    view = LiveView(bus, poll_s=poll_s)
    client = TestClient(TestServer(make_app(view)))
    await client.start_server()
    try:
        return await work(client, view, bus)
    finally:
        await client.close()
        bus.close()


def test_selector_passes_known_parameters_only() -> None:
    assert plan_selector_from_query({"goal": "4", "start": "1"}) == "mopp/plan?start=1;goal=4"
    assert plan_selector_from_query({"start_xy": "1.5,-2", "goal": "3"}) == "mopp/plan?goal=3;start_xy=1.5,-2"
    with pytest.raises(ValueError, match="unknown parameter"):
        plan_selector_from_query({"start": "1", "goal": "2", "drop": "all"})


def test_graph_status_and_static_files(map_stack) -> None:
    async def work(client, view, _bus):
        assert (await client.get("/api/graph")).status == 200 and await (await client.get("/api/graph")).json() is None
        assert await view.refresh_graph() and not await view.refresh_graph()  # a push only when the version changes
        await view.refresh_status()
        graph = await (await client.get("/api/graph")).json()
        assert len(graph["nodes"]) == len(map_stack.events)
        status = await (await client.get("/api/status")).json()
        assert {"router", "planner"} <= set(status["alive"]) and status["stats_permitted"]
        assert isinstance(status["stats"]["planner"]["counters"], dict)
        page = await client.get("/")
        assert page.status == 200 and "app.js" in await page.text()
        script = await client.get("/static/app.js")
        assert script.status == 200 and script.content_type == "text/javascript"
        for bad in ("/static/..%2Fserver.py", "/static/.hidden", "/static/absent.js"):
            assert (await client.get(bad)).status == 404
        return graph

    graph = asyncio.run(with_client(map_stack.endpoint, work))
    assert graph == map_stack.get(keys.GRAPH)[0].json()


def test_plan_is_the_planners_reply_and_errors_are_400(map_stack) -> None:
    async def work(client, _view, _bus):
        ok = await client.get("/api/plan", params={"start": "3", "goal": "25"})
        unknown = await client.get("/api/plan", params={"start": "3", "goal": "9999"})
        extra = await client.get("/api/plan", params={"start": "3", "goal": "4", "evil": "1"})
        posted = await client.post("/api/plan", data=b"start=3")
        return ok.status, await ok.read(), unknown.status, await unknown.json(), extra.status, posted.status

    status, body, unknown_status, unknown, extra_status, posted_status = asyncio.run(
        with_client(map_stack.endpoint, work))
    assert status == 200
    assert without_timings(orjson.loads(body)) == without_timings(plan_of(map_stack, 3, 25))
    assert unknown_status == 400 and "unknown goal keyframe 9999" in unknown["error"]
    assert extra_status == 400
    assert posted_status == 405  # read-only: nothing but GET


def test_the_page_can_ask_for_a_layer_and_thinning(map_stack) -> None:
    async def work(client, _view, _bus):
        thinned = await client.get("/api/plan", params={"start": "16", "goal": "28", "layer": "keyframes", "thin": "2"})
        bad = await client.get("/api/plan", params={"start": "3", "goal": "25", "thin": "0"})
        page = await (await client.get("/")).text()
        return thinned.status, await thinned.json(), bad.status, await bad.json(), page

    status, plan, bad_status, bad, page = asyncio.run(with_client(map_stack.endpoint, work))
    assert status == 200 and plan["layer"] == "keyframes"
    complete = map_stack.plan({"start": 16, "goal": 28, "layer": "keyframes"})
    assert len(plan["paths"]) <= 2 and plan["thinned_from"] == len(complete["paths"]) > 2
    assert bad_status == 400 and "thin must be between 1 and" in bad["error"]
    assert 'id="plan-layer"' in page and 'id="plan-thin"' in page


def test_websocket_pushes_the_map_as_it_grows(map_stack) -> None:
    last = map_stack.events[-1]

    async def work(client, view, bus):
        runner = asyncio.ensure_future(view.run(stop := asyncio.Event()))
        try:
            socket = await client.ws_connect("/ws")
            first = orjson.loads((await socket.receive(timeout=10)).data)
            status = orjson.loads((await socket.receive(timeout=10)).data)
            grown = KeyframeEvent(id=last.id + 1, frame_index=last.frame_index + 30, timestamp=last.timestamp + 3,
                                  pose=list(last.pose[:11]) + [last.pose[11] + 3.0], prev_id=last.id,
                                  prev_frame_index=last.frame_index, distance=3.0, sequence="00")
            bus.put(keys.SLAM_KEYFRAME, grown.encode())
            while True:
                message = orjson.loads((await socket.receive(timeout=10)).data)
                if message["type"] == "graph" and len(message["graph"]["nodes"]) == len(map_stack.events) + 1:
                    break
            await socket.close()
            return first, status, message
        finally:
            stop.set()
            await runner

    first, status, grown = asyncio.run(with_client(map_stack.endpoint, work))
    assert first["type"] == "graph" and status["type"] == "status"
    assert grown["graph"]["version"] > (first["graph"] or {"version": -1})["version"]
    assert grown["graph"]["nodes"][-1]["id"] == last.id + 1


def test_no_planner_is_503_with_a_clear_message(tmp_path) -> None:
    from mopp.testing import Stack
    from tests.conftest import free_port

    stack = Stack(["router"], f"tcp/127.0.0.1:{free_port()}", tmp_path / "logs")
    stack.start()
    try:
        async def work(client, view, _bus):
            assert not await view.refresh_graph()
            response = await client.get("/api/plan", params={"start": "1", "goal": "2"})
            return response.status, await response.json()

        status, body = asyncio.run(with_client(stack.endpoint, work))
    finally:
        stack.stop()
    assert status == 503 and "no planner answered" in body["error"]
