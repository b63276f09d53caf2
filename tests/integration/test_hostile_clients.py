"""Issue 22 against real processes: hostile messages, a WebSocket page that never reads, odd stats replies,
bad tool options and a stop signal during start-up. Real Zenoh router, real services, real sockets.

Each test here failed on the code before the fix (checked against main in a second worktree).
"""

from __future__ import annotations

import asyncio
import base64
import os
import signal
import socket
import subprocess
import sys
import time

import aiohttp
import pytest
from aiohttp.test_utils import TestClient, TestServer

from mopp.web.server import VIEWER_QUEUE_MESSAGES, LiveView, make_app
from shared import keys
from shared.bus import Bus
from shared.messages import Calibration, EdgeCounts, EndOfSequence, KeyframeEvent, StereoFrame
from tests.conftest import free_port
from tests.integration.test_fuzz import vm_rss_mb

pytestmark = pytest.mark.integration


def pose_at(x: float, z: float) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, z]


async def put_when_heard(bus: Bus, key: str, payload: bytes) -> None:
    publisher = bus.publisher(key)
    await bus.wait_matching(publisher)
    publisher.put(payload)


async def counters_of(bus: Bus, service: str) -> dict:
    (reply,) = await bus.get(keys.stats(service), timeout=10.0)
    return reply.json()["counters"]


async def until(check, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while True:
        result = await check()
        if result or time.monotonic() > deadline:
            return result
        await asyncio.sleep(0.1)


# --- item 3: a page that never reads ---------------------------------------------------------------------


def open_silent_websocket(port: int) -> socket.socket:
    """A WebSocket handshake by hand on a socket with a tiny receive buffer, which then never reads."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)  # the response head only, byte by byte, so no push is read
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def test_a_page_that_never_reads_is_cut_off_and_the_others_get_every_push():
    pushes, size = 60, 1 << 20  # 60 MB of pushes: the silent page's socket buffers fill after a few

    async def run() -> tuple[int, dict, float]:
        view = LiveView(bus=None)
        server = TestServer(make_app(view))
        await server.start_server()
        silent = None
        try:
            async with aiohttp.ClientSession() as http:
                reader = await http.ws_connect(f"http://127.0.0.1:{server.port}/ws", max_msg_size=0)
                silent = await asyncio.to_thread(open_silent_websocket, server.port)
                await until(lambda: asyncio.sleep(0, len(view.viewers) == 2), 5.0)
                received = 0

                async def read() -> None:
                    nonlocal received
                    async for message in reader:
                        if message.type == aiohttp.WSMsgType.TEXT:
                            received += 1
                            if received == pushes + 2:  # + the graph and status each page gets on opening
                                return

                reading = asyncio.ensure_future(read())
                slowest = 0.0
                for n in range(pushes):
                    started = time.monotonic()
                    # Before the fix a broadcast awaited the silent page's send: it never returned.
                    await asyncio.wait_for(view.broadcast(b'{"type":"status","n":%d,"pad":"%s"}'
                                                          % (n, b"x" * size)), 10.0)
                    slowest = max(slowest, time.monotonic() - started)
                    await asyncio.sleep(0.01)
                await asyncio.wait_for(reading, 60.0)
                await reader.close()
                return received, dict(view.counters), slowest
        finally:
            if silent is not None:
                silent.close()
            await server.close()

    received, counters, slowest = asyncio.run(run())
    assert received == pushes + 2
    assert counters["slow_pages_cut_off"] == 1, counters
    assert slowest < 1.0  # a broadcast only queues
    assert pushes > VIEWER_QUEUE_MESSAGES


def test_the_web_api_answers_a_repeated_parameter_with_400():
    async def run() -> tuple[int, dict]:
        client = TestClient(TestServer(make_app(LiveView(bus=None))))
        await client.start_server()
        try:
            response = await client.get("/api/plan?start=0&goal=19&start=5")
            return response.status, await response.json()
        finally:
            await client.close()

    status, body = asyncio.run(run())
    assert status == 400 and "more than once: 'start'" in body["error"]


# --- items 1, 2, 4, 7: hostile messages against the real services ----------------------------------------


@pytest.mark.slow  # four services start on the shared 2-core machine: ~30 s
def test_hostile_numbers_are_rejected_and_every_service_keeps_working(make_stack):
    stack = make_stack(["router", "planner", "detector", "slam"])
    detector_pid = stack.child("detector").process.pid

    async def run(bus: Bus) -> dict:
        for i in range(3):  # a small valid map
            prev = i - 1 if i else None
            event = KeyframeEvent(i, 10 * i, float(i), pose_at(0.0, 2.0 * i), prev,
                                  None if prev is None else 10 * prev, 2.0 if i else 0.0)
            await put_when_heard(bus, keys.SLAM_KEYFRAME, event.encode())
        await put_when_heard(bus, keys.SLAM_KEYFRAME, KeyframeEvent(3, 30, 3.0, pose_at(1e200, 6.0), 2, 20,
                                                                    2.0).encode())
        await put_when_heard(bus, keys.SLAM_KEYFRAME, KeyframeEvent(4, 40, float("nan"), pose_at(0.0, 8.0), 2, 20,
                                                                    2.0).encode())
        # Counts for edge 0-1 sent on the key of edge 1-2: refused (the key names the edge). Revision 5 outranks
        # the zero counts the live detector publishes for these edges.
        for a, b, cars in ((0, 1, 3), (1, 2, 1)):
            counts = EdgeCounts(a, b, {"car": cars}, "tracked", 10, 0, revision=5)
            await put_when_heard(bus, keys.detector_edge(1, 2), counts.encode())
        # SLAM exited on these before ("camera intrinsics must be finite")
        for change in ({"fx": float("inf")}, {"cx": float("nan")}):
            fields = {"sequence": "h", "fx": 718.9, "fy": 718.9, "cx": 607.2, "cy": 185.2, "baseline": 0.54,
                      "width": 64, "height": 32, **change}
            await put_when_heard(bus, keys.CAMERA_CALIBRATION, Calibration(**fields).encode())
        # The detector walked every index up to these on its loop (5.4 GB in 65 s).
        await put_when_heard(bus, keys.CAMERA_END, EndOfSequence("h", 10, 10**10).encode())
        frame = StereoFrame("h", 10**8, 1.0, 64, 32, bytes(64 * 32), bytes(64 * 32))
        await put_when_heard(bus, keys.CAMERA_STEREO, frame.encode())
        await asyncio.sleep(2.0)
        await put_when_heard(bus, keys.SLAM_KEYFRAME, KeyframeEvent(9, 10**8, 9.0, pose_at(0.0, 0.0), 8, 5, 1.0)
                             .encode())

        async def settled() -> dict | None:
            planner = await counters_of(bus, "planner")
            if planner.get("rejected", 0) < 3:
                return None
            return planner

        planner = await until(settled)
        graph_replies = await bus.get(keys.GRAPH, timeout=10.0)
        plan_replies = await bus.get(f"{keys.PLAN}?start=0;goal=2", timeout=60.0)
        far_replies = await bus.get(f"{keys.PLAN}?start_xy=1e155,0;goal=2", timeout=30.0)
        long_replies = await bus.get(f"{keys.PLAN}?start={'9' * 100_000}x;goal=2", timeout=30.0)
        await asyncio.sleep(1.0)
        detector = await asyncio.wait_for(counters_of(bus, "detector"), 10.0)  # answering, not frozen
        slam = await counters_of(bus, "slam")
        return {"planner": planner, "graph": graph_replies, "plan": plan_replies, "far": far_replies,
                "long": long_replies, "detector": detector, "slam": slam}

    got = stack.call(run)
    planner, detector, slam = got["planner"], got["detector"], got["slam"]
    assert planner["rejected:" + keys.SLAM_KEYFRAME] == 2 and planner["rejected:" + keys.detector_edge(1, 2)] == 1
    graph = got["graph"][0].json()
    assert [n["id"] for n in graph["nodes"]] == [0, 1, 2, 9]
    costs = {(e["a"], e["b"]): e["costs"] for e in graph["edges"] if e["kind"] == "odometry"}
    assert costs[(0, 1)]["car"] == 0 and costs[(1, 2)]["car"] == 1
    assert got["plan"][0].ok and got["plan"][0].json()["paths"]
    assert not got["far"][0].ok and "must lie within" in got["far"][0].text()
    assert not got["long"][0].ok
    assert slam["rejected:" + keys.CAMERA_CALIBRATION] == 2
    assert detector["rejected:" + keys.CAMERA_END] == 1
    for name in ("planner", "detector", "slam"):
        assert stack.child(name).running(), stack.logs(name)
    assert vm_rss_mb(detector_pid) < 2000
    refused_lines = [line for line in stack.logs("planner").splitlines() if "plan refused" in line]
    assert refused_lines and max(len(line) for line in refused_lines) < 2000  # was 100 KB per query


def test_a_state_dir_that_is_a_file_is_refused_in_one_line(tmp_path):
    state = tmp_path / "not-a-folder"
    state.write_text("x")
    result = subprocess.run([sys.executable, "-m", "services.planner", "--connect", f"tcp/127.0.0.1:{free_port()}",
                             "--state-dir", str(state)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.startswith("mopp planner:")]
    assert len(lines) == 1 and "is a file, not a folder" in lines[0] and "Traceback" not in result.stderr


# --- item 5: mopp status on odd stats replies ---------------------------------------------------------------


ODD_STATS = {"not-utf8": b"\xff\xfe\x00", "a-list": b"[1, 2, 3]", "counters-list": b'{"service": "x", "counters": [1]}',
             "too-deep": b"[" * 5000 + b"]" * 5000, "service-list": b'{"service": [1], "counters": {}}'}


def test_mopp_status_skips_stats_replies_that_are_not_objects(make_stack):
    stack = make_stack(["router"])

    async def run(bus: Bus) -> subprocess.CompletedProcess:
        for name, payload in ODD_STATS.items():
            async def answer(request, payload=payload):
                request.reply(payload)

            bus.serve(keys.stats(name), answer)
        await asyncio.sleep(0.5)
        return await asyncio.to_thread(subprocess.run, [sys.executable, "-m", "mopp.cli", "status", "--connect",
                                                        stack.endpoint], capture_output=True, text=True, timeout=60)

    result = stack.call(run)
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.returncode == 0 and "router" in result.stdout
    lines = result.stderr.splitlines()
    for name in ("not-utf8", "a-list", "counters-list", "too-deep"):  # unreadable: skipped, one line each
        assert sum(keys.stats(name) in line for line in lines) == 1, (name, lines)
    assert all(len(line) < 300 for line in lines), lines


# --- item 7: tool options and start-up signals --------------------------------------------------------------


@pytest.mark.parametrize("option", [["--node", "a*b"], ["--poll", "nan"], ["--prefix", "é"], ["--node", "9x"],
                                    ["--path-topics", "-1"], ["--map-every", "0"], ["--node-namespace", "ns"]])
def test_mopp_ros2_refuses_bad_options_in_one_line(option):
    pytest.importorskip("rosbags")
    result = subprocess.run([sys.executable, "-m", "mopp.cli", "ros2", "--connect", f"tcp/127.0.0.1:{free_port()}",
                             *option], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr[-2000:]
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("mopp ros2:") and "Traceback" not in result.stderr, lines


def test_sigterm_during_the_preflight_of_mopp_up_connect_is_acted_on_at_once():
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens: the preflight would wait 5 s for a router
    process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "up", "--connect", endpoint, "--services",
                                "planner"], stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)  # past the imports, inside the preflight
    sent = time.monotonic()
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=30)
    took = time.monotonic() - sent
    assert took < 2.0, (took, err)  # the 1 s connect attempt in flight, at most
    assert process.returncode == 130 and "interrupted" in err and "Traceback" not in err, err

