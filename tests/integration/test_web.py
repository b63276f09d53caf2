"""``mopp web`` handlers against a real router and planner holding the small test map."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import orjson
import pytest
from aiohttp.test_utils import TestClient, TestServer

from mopp.web.port import PortError, listen
from mopp.web.server import LiveView, make_app, plan_selector_from_query
from shared import keys
from shared.keys import KeySpace
from shared.messages import KeyframeEvent, StereoFrame
from shared.plan import LAYERS, MAX_THIN, PLAN_PARAMETERS
from tests.integration.webstack import open_bus, plan_of

pytestmark = pytest.mark.integration
VOLATILE = ("elapsed_ms", "search_ms")


def without_timings(plan: dict) -> dict:
    return {k: v for k, v in plan.items() if k not in VOLATILE}


async def with_client(endpoint: str, work, poll_s: float = 0.2, keyspace: KeySpace | None = None):
    bus = await open_bus(endpoint)
    view = LiveView(bus, poll_s=poll_s, keyspace=keyspace)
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


async def until(condition, what: str, put=None, timeout: float = 10.0) -> None:
    """Wait for ``condition()``; ``put()`` is sent again every 0.3 s meanwhile (a subscription may be new)."""
    deadline = asyncio.get_running_loop().time() + timeout
    while not condition():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"never happened: {what}")
        if put is not None:
            put()
        await asyncio.sleep(0.3)


def test_camera_thumbnail_is_small_throttled_and_survives_a_corrupt_frame_and_the_pose_is_live(map_stack) -> None:
    # Its own namespace: the frames and the keyframe here must not reach the module's planner and map.
    space = KeySpace("webcam")
    ramp = np.add.outer(np.arange(480), np.arange(640)).astype(np.uint8)
    frames = [StereoFrame.from_arrays("00", i, 0.1 * i, picture, picture).encode()
              for i, picture in enumerate((ramp, 255 - ramp))]

    async def work(client, view, bus):
        runner = asyncio.ensure_future(view.run(stop := asyncio.Event()))
        vehicle = view.vehicle
        try:
            none_yet = await client.get("/api/camera.jpg")
            await until(lambda: vehicle.frames_seen >= 1, "a first frame",
                        lambda: vehicle.frames_seen or bus.put(space.camera_stereo, frames[0]))
            first = await client.get("/api/camera.jpg")
            first_jpeg = await first.read()
            vehicle.interval_s = 3600.0  # a newer frame within the interval: the same picture, not encoded again
            bus.put(space.camera_stereo, frames[1])
            await until(lambda: vehicle.frames_seen >= 2, "the second frame")
            throttled = await (await client.get("/api/camera.jpg")).read()
            encoded_throttled = vehicle.counters["thumbnails_encoded"]
            vehicle.interval_s = 0.0
            second = await (await client.get("/api/camera.jpg")).read()
            again = await (await client.get("/api/camera.jpg")).read()  # no newer frame: nothing encoded
            encoded = vehicle.counters["thumbnails_encoded"]
            bus.put(space.camera_stereo, b"\x93not a frame")
            await until(lambda: vehicle.frames_seen >= 3, "the corrupt frame")
            kept = await client.get("/api/camera.jpg")
            kept_jpeg = await kept.read()
            pose_before = vehicle.pose(view.graph)
            bus.put(space.slam_keyframe, b"\x93not a keyframe")
            keyframe = KeyframeEvent(id=5, frame_index=50, timestamp=5.0, sequence="00", prev_id=4, prev_frame_index=40,
                                     distance=3.0, pose=[0.0, 0, 1, 2.0, 0, 1, 0, -1.5, -1, 0, 0, 7.0])
            await until(lambda: vehicle.keyframe is not None, "the keyframe",
                        lambda: vehicle.keyframe or bus.put(space.slam_keyframe, keyframe.encode()))
            await view.refresh_status()
            status = await (await client.get("/api/status")).json()
            controls = await (await client.get("/api/parameters")).json()
        finally:
            stop.set()
            await runner
        return (none_yet.status, first, first_jpeg, throttled, encoded_throttled, second, again, encoded, kept,
                kept_jpeg, vehicle.counters, pose_before, status, controls)

    (none_yet, first, first_jpeg, throttled, encoded_throttled, second, again, encoded, kept, kept_jpeg, counters,
     pose_before, status, controls) = asyncio.run(with_client(map_stack.endpoint, work, keyspace=space))
    assert none_yet == 404
    assert first.status == 200 and first.content_type == "image/jpeg" and first.headers["Cache-Control"] == "no-store"
    picture = cv2.imdecode(np.frombuffer(first_jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert picture.shape == (240, 320) and len(first_jpeg) < 30_000
    assert abs(float(picture.mean()) - float(cv2.resize(ramp, (320, 240), interpolation=cv2.INTER_AREA).mean())) < 2
    assert throttled == first_jpeg and encoded_throttled == 1
    assert second != first_jpeg and again == second and encoded == 2
    assert kept.status == 200 and kept_jpeg == second and counters["bad_camera_frames"] == 1
    assert counters["bad_keyframes"] == 1
    assert pose_before is None  # no graph in this namespace and no live keyframe yet
    # The camera looks along +x of the map (third column of the rotation): the page's heading is (1, 0).
    assert status["pose"] == {"position": [2.0, -1.5, 7.0], "forward": [1.0, 0.0], "keyframe": 5,
                              "timestamp": 5.0, "source": "live"}
    assert status["camera"]["frames"] == 3 and status["web"]["thumbnails_encoded"] == 2
    assert controls == {"parameters": list(PLAN_PARAMETERS), "layers": list(LAYERS), "thin": [1, MAX_THIN]}


def test_a_taken_port_falls_back_to_the_next_or_is_refused_in_one_line() -> None:
    first = listen("127.0.0.1", None)
    try:
        port = first.getsockname()[1]
        second = listen("127.0.0.1", None)  # the default (or the fallback the first took) is busy: the next one
        assert second.getsockname()[1] not in (port,)
        second.close()
        with pytest.raises(PortError) as refused:
            listen("127.0.0.1", port)  # asked for explicitly: refused, not moved
        assert str(refused.value).startswith(f"cannot serve on 127.0.0.1:{port}: ") and "\n" not in str(refused.value)
    finally:
        first.close()


def test_a_late_page_gets_the_settled_map_within_2_s(map_stack) -> None:
    """The late joiner of the page: a web server started after the drive (production poll of 1 s), and a
    page opened on it, each receive the whole settled map within 2 s of connecting."""
    settled = len(map_stack.get(keys.GRAPH)[0].json()["nodes"])  # earlier tests of the module may grow it

    async def first_full_graph(socket) -> float:
        loop = asyncio.get_running_loop()
        started = loop.time()
        while loop.time() - started < 10.0:
            message = orjson.loads((await socket.receive(timeout=10)).data)
            if message["type"] == "graph" and message["graph"] and len(message["graph"]["nodes"]) == settled:
                return loop.time() - started
        raise AssertionError(f"no graph of {settled} nodes within 10 s")

    async def work(client, view, _bus):
        runner = asyncio.ensure_future(view.run(stop := asyncio.Event()))
        try:
            server_late = await first_full_graph(await client.ws_connect("/ws"))  # the server has just started
            await asyncio.sleep(1.5)  # the map is settled: no change comes after this
            page_late = await first_full_graph(await client.ws_connect("/ws"))  # a page opened later still
            return server_late, page_late
        finally:
            stop.set()
            await runner

    server_late, page_late = asyncio.run(with_client(map_stack.endpoint, work, poll_s=1.0))
    assert server_late < 2.0 and page_late < 2.0, (server_late, page_late)
