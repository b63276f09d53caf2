"""``mopp web`` with the compose security configuration: as the ``viewer`` over TLS + password + ACL.

Uses the real deployment of test_security.py (router and planner with compose/zenoh/ files and secrets
made by make-secrets.sh). The viewer's page gets the map, the liveliness and plans, and shows the
counters as not permitted, because only the operator may read ``mopp/stats/**``; it gets no camera frame and
no live keyframe either (the viewer may not subscribe to them), so the pose is the map's latest keyframe.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from aiohttp.test_utils import TestClient, TestServer

from mopp.web.server import LiveView, make_app
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.messages import StereoFrame
from tests.integration.test_security import deployment, keyframe  # noqa: F401 - the module's fixture

pytestmark = pytest.mark.integration


def test_the_viewer_sees_map_services_and_plans_but_no_counters(deployment) -> None:  # noqa: F811
    with deployment.session("slam-user") as slam:  # a two-keyframe map, sent by the one user allowed to
        publisher = slam.declare_publisher(keys.SLAM_KEYFRAME)
        for kf in (keyframe(40), keyframe(41, prev=40)):
            publisher.put(kf)

    async def as_viewer():
        config = BusConfig(config_file=str(deployment.secrets / "client-viewer.json5"),
                           connect=[deployment.endpoint], connect_timeout_ms=5000)
        bus = await Bus.open(config)
        view = LiveView(bus, timeout_s=2.0)
        client = TestClient(TestServer(make_app(view)))
        await client.start_server()
        runner = asyncio.ensure_future(view.run(stop := asyncio.Event()))  # polls, and subscribes for the pose
        try:
            for _ in range(50):
                await view.refresh_graph()
                if view.graph and {40, 41} <= {n["id"] for n in view.graph["nodes"]}:
                    break
                await asyncio.sleep(0.2)
            await view.refresh_status()
            plan = await client.get("/api/plan", params={"start": "40", "goal": "41"})
            # The drive goes on: a camera frame and a keyframe, each from the one user allowed to send it.
            # The keyframe reaching the planner's map is the proof that both had time to reach the viewer.
            frame = StereoFrame.from_arrays("00", 1, 0.1, *[np.zeros((48, 64), np.uint8)] * 2).encode()
            with deployment.session("replay-user") as replay, deployment.session("slam-user") as slam:
                replay.declare_publisher(keys.CAMERA_STEREO).put(frame)
                slam.declare_publisher(keys.SLAM_KEYFRAME).put(keyframe(42, prev=41))
                for _ in range(50):
                    await view.refresh_graph()
                    if 42 in {n["id"] for n in view.graph["nodes"]}:
                        break
                    await asyncio.sleep(0.2)
                await asyncio.sleep(0.5)
            camera = await client.get("/api/camera.jpg")
            seen = (view.vehicle.frames_seen, view.vehicle.keyframe, view.vehicle.pose(view.graph), camera.status)
            return view.graph, view.status, plan.status, await plan.json(), seen
        finally:
            stop.set()
            await runner
            await client.close()
            bus.close()

    graph, status, plan_status, plan, (frames, live_keyframe, pose, camera_status) = asyncio.run(as_viewer())
    assert {40, 41} <= {n["id"] for n in graph["nodes"]}
    assert "planner" in status["alive"]
    assert status["stats"] == {} and status["stats_permitted"] is False
    assert plan_status == 200 and plan["paths"][0]["nodes"] == [40, 41]
    assert 42 in {n["id"] for n in graph["nodes"]}
    assert frames == 0 and live_keyframe is None and camera_status == 404
    assert pose["source"] == "map" and pose["keyframe"] == 42
