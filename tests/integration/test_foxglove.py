"""``mopp record`` and ``mopp foxglove`` on a real router and planner: MCAP read back, the live server."""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import free_port
from tests.integration.conftest import FRAMES
from tests.integration.webstack import open_bus, plan_of, wait_for_line

pytest.importorskip("foxglove", reason="foxglove-sdk is an optional extra: pip install -e '.[foxglove]'")
mcap_reader = pytest.importorskip("mcap.reader", reason="the mcap reader is in the test extra")
pytestmark = pytest.mark.integration
SCHEMAS = {"/camera/left": "foxglove.CompressedImage", "/slam/pose": "foxglove.PoseInFrame",
           "/tf": "foxglove.FrameTransform", "/slam/keyframes": "foxglove.PosesInFrame",
           "/map/scene": "foxglove.SceneUpdate", "/plan/paths": "foxglove.SceneUpdate", "/plan/result": "mopp.Plan"}


def protobuf_class(schema):
    """The Python class of a protobuf schema stored in MCAP (a FileDescriptorSet), to decode messages."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


async def record_run(endpoint: str, path: Path, frames_root: Path, events, start: int, goal: int) -> dict:
    from mopp.record import Recorder

    bus = await open_bus(endpoint)
    try:
        async with Recorder(bus, path) as bridge:
            replay = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "mopp.cli", "replay", "--kitti", str(frames_root), "--sequence", "00",
                "--rate", "1", "--wait-for", "", "--no-progress", "--connect", endpoint)
            bus.put("mopp/slam/keyframe", b"not msgpack")  # rejected with one log line; the bridge carries on
            bus.put("mopp/planner/plans", b'{"request": {}, "plan": "not a plan"}')  # rejected the same way
            for event in events:  # SLAM's keyframes again (the planner already has them: no map change)
                bus.put("mopp/slam/keyframe", event.encode())
            assert await replay.wait() == 0
            plan = await bridge.plan({"start": str(start), "goal": str(goal)})
            await asyncio.sleep(0.5)
            with pytest.raises(ValueError, match="unknown goal keyframe 9999"):
                await bridge.plan({"start": str(start), "goal": "9999"})
            return {"plan": plan, "counts": dict(bridge.counts), "rejected": bridge.rejected}
    finally:
        bus.close()


def test_recorded_mcap_reads_back_with_every_channel(map_stack, frames_root, tmp_path) -> None:
    path = tmp_path / "run.mcap"
    recorded = asyncio.run(record_run(map_stack.endpoint, path, frames_root, map_stack.events, 16, 28))
    with path.open("rb") as stream:
        reader = mcap_reader.make_reader(stream)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(SCHEMAS)
        for topic, schema_name in SCHEMAS.items():
            schema = summary.schemas.get(topics[topic].schema_id)
            assert schema.name == schema_name, topic
            assert topics[topic].message_encoding == ("json" if topic == "/plan/result" else "protobuf")
        counts = {topics_by_id.topic: n for topics_by_id, n in
                  ((summary.channels[cid], n) for cid, n in summary.statistics.channel_message_counts.items())}
        messages = {topic: [] for topic in SCHEMAS}
        for schema, channel, message in reader.iter_messages():
            messages[channel.topic].append((schema, message))
    assert counts == {topic: len(m) for topic, m in messages.items()} == recorded["counts"]
    assert counts["/camera/left"] == FRAMES
    assert recorded["rejected"] == 2
    assert counts["/slam/pose"] == counts["/tf"] == len(map_stack.events)
    assert counts["/map/scene"] == counts["/slam/keyframes"] >= 1 and counts["/plan/paths"] == 1

    plan = recorded["plan"]
    assert json.loads(messages["/plan/result"][0][1].data) == plan
    scene_schema, scene_message = messages["/plan/paths"][0]
    scene = protobuf_class(scene_schema).FromString(scene_message.data)
    assert [e.id for e in scene.entities] == [f"path{i}" for i in range(len(plan["paths"]))]
    assert [len(e.lines[0].points) for e in scene.entities] == [len(p["nodes"]) for p in plan["paths"]]
    map_schema, map_message = messages["/map/scene"][-1]
    edges = sum(len(e.lines[0].points) // 2 for e in protobuf_class(map_schema).FromString(map_message.data).entities
                if e.id.startswith("edges/"))
    assert edges == len(map_stack.get("mopp/graph")[0].json()["edges"])
    image_schema, image_message = messages["/camera/left"][0]
    image = protobuf_class(image_schema).FromString(image_message.data)
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8"
    check_data_stamps(messages, frames_root, map_stack.events, map_stack.get("mopp/graph")[0].json())


def ns(stamp) -> int:
    """A protobuf Timestamp in nanoseconds."""
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def check_data_stamps(messages: dict, frames_root: Path, events, graph: dict) -> None:
    """Every message of the recording at the data's time, never the wall clock: its MCAP log time and its own
    timestamp(s) both the frame's (camera), the keyframe's (pose, tf) or the map's latest keyframe's (map, plans)."""
    frame_ns = [round(float(t) * 1e9) for t in (frames_root / "sequences" / "00" / "times.txt").read_text().split()]
    node_ns = {round(n["timestamp"] * 1e9) for n in graph["nodes"]}
    decoded = {topic: [(m.log_time, protobuf_class(schema).FromString(m.data) if topic != "/plan/result" else None)
                       for schema, m in items] for topic, items in messages.items()}
    assert [t for t, _ in decoded["/camera/left"]] == frame_ns  # one per frame, in the data's order
    assert all(ns(image.timestamp) == t for t, image in decoded["/camera/left"])
    for topic in ("/slam/pose", "/tf"):
        assert sorted(t for t, _ in decoded[topic]) == sorted(round(e.timestamp * 1e9) for e in events), topic
        assert all(ns(m.timestamp) == t for t, m in decoded[topic]), topic
    assert [t for t, _ in decoded["/slam/keyframes"]] == [t for t, _ in decoded["/map/scene"]]
    assert decoded["/map/scene"][-1][0] == max(node_ns)  # the final map: its latest keyframe
    assert {t for t, _ in decoded["/map/scene"]} <= node_ns
    assert all(ns(m.timestamp) == t for t, m in decoded["/slam/keyframes"])
    for topic in ("/map/scene", "/plan/paths"):
        for t, scene in decoded[topic]:
            stamps = [ns(e.timestamp) for e in scene.entities] + [ns(d.timestamp) for d in scene.deletions]
            assert stamps and set(stamps) == {t}, topic
    assert [t for t, _ in decoded["/plan/paths"]] == [t for t, _ in decoded["/plan/result"]] == [max(node_ns)]


def service_call(service_id: int, call_id: int, body: bytes) -> bytes:
    """A Foxglove WebSocket "service call request" (binary opcode 2)."""
    return struct.pack("<BIII", 2, service_id, call_id, 4) + b"json" + body


async def foxglove_session(url: str, start: int, goal: int) -> dict:
    import aiohttp

    seen: dict = {"channels": set(), "services": {}, "binary": 0}
    async with aiohttp.ClientSession() as session, session.ws_connect(url, protocols=["foxglove.sdk.v1"]) as ws:
        assert ws.protocol == "foxglove.sdk.v1"
        deadline = asyncio.get_running_loop().time() + 20
        called = False
        while asyncio.get_running_loop().time() < deadline:
            message = await ws.receive(timeout=10)
            if message.type == aiohttp.WSMsgType.TEXT:
                body = json.loads(message.data)
                if body["op"] == "advertise":
                    seen["channels"] |= {c["topic"] for c in body["channels"]}
                elif body["op"] == "advertiseServices":
                    seen["services"].update({s["name"]: s["id"] for s in body["services"]})
                elif body["op"] == "serviceCallFailure":
                    seen.setdefault("failures", {})[body["callId"]] = body["message"]
            elif message.type == aiohttp.WSMsgType.BINARY and message.data[0] == 3:  # service call response
                service_id, call_id, length = struct.unpack_from("<III", message.data, 1)
                seen["response"] = json.loads(message.data[13 + length:])
            if "response" in seen and len(seen.get("failures", {})) == 2:
                break
            if not called and "/mopp/plan" in seen["services"]:
                service = seen["services"]["/mopp/plan"]
                await ws.send_bytes(service_call(service, 5, b"{not json"))
                await ws.send_bytes(service_call(service, 6, json.dumps({"start": start, "goal": 99999}).encode()))
                await ws.send_bytes(service_call(service, 7, json.dumps({"start": start, "goal": goal}).encode()))
                called = True
    return seen


async def click_session(url: str, points: list[tuple[float, float]], ends: tuple[int, int]) -> dict:
    """What Foxglove's 3D panel does on "publish point": advertise /clicked_point (JSON PointStamped, the only
    encoding the bridge offers), publish each click; meanwhile subscribe to /plan/result and /map/scene, until
    the plan from ``ends[0]`` to ``ends[1]`` arrives (the latched last plan comes first)."""
    import aiohttp

    loop = asyncio.get_running_loop()
    seen: dict = {"results": [], "scene": None}
    async with aiohttp.ClientSession() as session, session.ws_connect(url, protocols=["foxglove.websocket.v1"]) as ws:
        topics: dict[int, str] = {}
        schemas: dict[str, dict] = {}
        clicked = False
        deadline = loop.time() + 20
        while loop.time() < deadline and not (any((r["start"], r["goal"]) == ends for r in seen["results"])
                                              and seen["scene"] is not None):
            try:
                message = await ws.receive(timeout=1)
            except TimeoutError:
                continue
            if message.type == aiohttp.WSMsgType.TEXT:
                body = json.loads(message.data)
                if body["op"] == "serverInfo":
                    seen["capabilities"] = body["capabilities"]
                elif body["op"] == "advertise":
                    wanted = [c for c in body["channels"] if c["topic"] in ("/plan/result", "/map/scene")]
                    schemas.update({c["topic"]: c for c in wanted})
                    topics.update({200 + i: c["topic"] for i, c in enumerate(wanted)})
                    await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": 200 + i, "channelId": c["id"]} for i, c in enumerate(wanted)]}))
                    if not clicked:
                        await ws.send_str(json.dumps({"op": "advertise", "channels": [
                            {"id": 1, "topic": "/clicked_point", "encoding": "json",
                             "schemaName": "geometry_msgs/msg/PointStamped"}]}))
                        await asyncio.sleep(0.2)
                        await ws.send_bytes(b"\x01" + struct.pack("<I", 1) + b"{not json")  # one log line
                        for x, y in points:
                            point = {"header": {"frame_id": "map", "stamp": {"sec": 0, "nsec": 0}},
                                     "point": {"x": x, "y": y, "z": 0.0}}
                            await ws.send_bytes(b"\x01" + struct.pack("<I", 1) + json.dumps(point).encode())
                        clicked = True
            elif message.type == aiohttp.WSMsgType.BINARY and message.data[0] == 1:
                topic = topics.get(struct.unpack_from("<I", message.data, 1)[0])
                if topic == "/plan/result":
                    seen["results"].append(json.loads(message.data[13:]))
                elif topic == "/map/scene":
                    seen["scene"] = (schemas[topic], bytes(message.data[13:]))
    return seen


def scene_from_ws(channel: dict, data: bytes):
    """A SceneUpdate received over the WebSocket (its schema: a base64 FileDescriptorSet in the advertisement)."""
    import base64
    from types import SimpleNamespace

    assert channel["encoding"] == "protobuf"
    schema = SimpleNamespace(name=channel["schemaName"], data=base64.b64decode(channel["schema"]))
    return protobuf_class(schema).FromString(data)


def test_live_server_advertises_channels_answers_the_plan_service_and_plans_on_clicks(map_stack) -> None:
    from mopp.export import graph_layers, item_position
    from mopp.frames import to_map

    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "foxglove", "--port", str(port), "--poll", "0.3",
                                "--connect", map_stack.endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    graph = map_stack.get("mopp/graph")[0].json()
    where = {n["id"]: to_map(n["position"])[0] for n in graph["nodes"]}
    # A click 0.8 m beside keyframe 20, then one beside 28: snapped to them, start then goal.
    clicks = [(float(where[20][0]) + 0.8, float(where[20][1])), (float(where[28][0]), float(where[28][1]) - 0.8)]
    try:
        wait_for_line(process, "Foxglove bridge on ws://127.0.0.1:")
        seen = asyncio.run(foxglove_session(f"ws://127.0.0.1:{port}", 16, 28))
        clicked = asyncio.run(click_session(f"ws://127.0.0.1:{port}", clicks, (20, 28)))
    finally:
        process.terminate()
        output = process.communicate(timeout=10)[0]
    assert "clientPublish" in clicked["capabilities"]
    assert [(r["start"], r["goal"]) for r in clicked["results"]][-1:] == [(20, 28)], clicked["results"]
    expected = [p["nodes"] for p in plan_of(map_stack, 20, 28)["paths"]]
    assert [p["nodes"] for p in clicked["results"][-1]["paths"]] == expected
    assert "click on /clicked_point ignored: a message on /clicked_point that is not JSON" in output
    assert "click: start at keyframe 20 (0.8 m from the point)" in output
    scene = scene_from_ws(*clicked["scene"])
    labels = {e.id: e.texts[0].text for e in scene.entities if e.texts}
    assert labels["keyframe/20"] == "kf 20"
    assert len([i for i in labels if i.startswith("keyframe/")]) == len(graph["nodes"])
    places = [p for p in graph_layers(graph)["places"] if item_position(p) is not None]
    assert places and {i for i in labels if i.startswith("place/")} == {f"place/{p['id']}" for p in places}
    failures = seen.get("failures", {})
    assert set(failures) == {5, 6}, failures
    assert "not JSON" in failures[5] and "unknown goal keyframe 99999" in failures[6]
    assert {"/map/scene", "/slam/keyframes", "/plan/paths", "/plan/result"} <= seen["channels"]
    expected = plan_of(map_stack, 16, 28)
    assert [p["nodes"] for p in seen["response"]["paths"]] == [p["nodes"] for p in expected["paths"]]


def test_record_command_writes_the_map_for_its_duration(map_stack, tmp_path) -> None:
    path = tmp_path / "cli.mcap"
    done = subprocess.run([sys.executable, "-m", "mopp.cli", "record", "--out", str(path), "--duration", "2",
                           "--plan", "16:28", "--connect", map_stack.endpoint], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"recorded {path}" in done.stdout
    with path.open("rb") as stream:
        summary = mcap_reader.make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["/map/scene"] >= 1 and counts["/plan/paths"] >= 1 and counts["/plan/result"] >= 1


def test_record_until_end_stops_by_itself_after_the_replay(map_stack, frames_root, tmp_path) -> None:
    path = tmp_path / "until-end.mcap"
    recorder = subprocess.Popen([sys.executable, "-m", "mopp.cli", "record", "--out", str(path), "--until-end",
                                 "--settle", "1", "--connect", map_stack.endpoint],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_line(recorder, "recording into")
        time.sleep(0.5)  # its subscriptions reach the router
        replay = subprocess.run([sys.executable, "-m", "mopp.cli", "replay", "--kitti", str(frames_root),
                                 "--sequence", "00", "--rate", "0", "--wait-for", "", "--no-progress",
                                 "--connect", map_stack.endpoint], capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        assert recorder.wait(30) == 0
        output = recorder.stdout.read()
    finally:
        if recorder.poll() is None:
            recorder.kill()
        recorder.stdout.close()
    assert f"recorded {path}" in output and "/camera/left " in output
    with path.open("rb") as stream:
        summary = mcap_reader.make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["/camera/left"] >= 1 and counts["/map/scene"] >= 1


async def late_joiner_session(url: str, subprotocol: str, topics: set[str]) -> dict:
    """Connect with ``subprotocol``, subscribe to ``topics`` as soon as they are advertised; seconds from the
    subscription to each topic's first message (a topic absent from the result sent nothing in 5 s)."""
    import aiohttp

    loop = asyncio.get_running_loop()
    result: dict = {"first_s": {}}
    async with aiohttp.ClientSession() as session, session.ws_connect(url, protocols=[subprotocol]) as ws:
        result["protocol"] = ws.protocol
        by_subscription: dict[int, str] = {}
        subscribed_at = None
        deadline = loop.time() + 20
        while loop.time() < deadline and set(result["first_s"]) != topics:
            if subscribed_at is not None and loop.time() > subscribed_at + 5:
                break
            try:
                message = await ws.receive(timeout=1)
            except TimeoutError:
                continue
            if message.type == aiohttp.WSMsgType.TEXT:
                body = json.loads(message.data)
                if body["op"] == "advertise":
                    wanted = [c for c in body["channels"] if c["topic"] in topics]
                    subscriptions = [{"id": 100 + i, "channelId": c["id"]} for i, c in enumerate(wanted)]
                    by_subscription.update({100 + i: c["topic"] for i, c in enumerate(wanted)})
                    await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                    subscribed_at = loop.time()
            elif message.type == aiohttp.WSMsgType.BINARY and message.data[0] == 1:  # message data
                subscription, log_ns = struct.unpack_from("<IQ", message.data, 1)
                topic = by_subscription.get(subscription)
                if topic is not None and subscribed_at is not None:
                    result["first_s"].setdefault(topic, loop.time() - subscribed_at)
                    result.setdefault("log_ns", {}).setdefault(topic, log_ns)
    return result


def test_a_late_joiner_gets_the_settled_map_at_once_over_either_subprotocol(map_stack) -> None:
    """The map is published before the bridge and does not change again: only the late-joiner path can deliver
    it. The second client comes long after the bridge sent the map to the first, with the classic subprotocol."""
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "foxglove", "--port", str(port), "--poll", "0.3",
                                "--connect", map_stack.endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    state = {"/map/scene", "/slam/keyframes", "/tf", "/slam/pose"}
    try:
        wait_for_line(process, "Foxglove bridge on ws://127.0.0.1:")
        url = f"ws://127.0.0.1:{port}"
        first = asyncio.run(late_joiner_session(url, "foxglove.sdk.v1", state))
        time.sleep(2.0)  # several polls of an unchanged map: nothing new is sent to anyone
        late = asyncio.run(late_joiner_session(url, "foxglove.websocket.v1", state))
    finally:
        process.terminate()
        process.wait(10)
        process.stdout.close()
    assert first["protocol"] == "foxglove.sdk.v1" and late["protocol"] == "foxglove.websocket.v1"
    assert {"/map/scene", "/slam/keyframes"} <= set(first["first_s"]), first  # the map as it arrived
    # The late joiner: everything at once, the camera at the map's last keyframe (no keyframe was seen live).
    assert set(late["first_s"]) == state, late
    assert max(late["first_s"].values()) < 2.0, late
    # The message time on the wire is the data's: the map's latest keyframe; the camera at the last keyframe.
    nodes = map_stack.get("mopp/graph")[0].json()["nodes"]
    map_ns, last_ns = max(round(n["timestamp"] * 1e9) for n in nodes), round(nodes[-1]["timestamp"] * 1e9)
    expected = {"/map/scene": map_ns, "/slam/keyframes": map_ns, "/tf": last_ns, "/slam/pose": last_ns}
    assert late["log_ns"] == expected, late
    assert {t: first["log_ns"][t] for t in ("/map/scene", "/slam/keyframes")} == {"/map/scene": map_ns,
                                                                                   "/slam/keyframes": map_ns}


def test_a_websocket_without_a_foxglove_subprotocol_is_refused_with_400(map_stack) -> None:
    import aiohttp

    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "foxglove", "--port", str(port),
                                "--connect", map_stack.endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)

    async def handshake(protocols: list[str]) -> int:
        async with aiohttp.ClientSession() as session:
            try:
                async with session.ws_connect(f"ws://127.0.0.1:{port}", protocols=protocols):
                    return 101
            except aiohttp.WSServerHandshakeError as exc:
                return exc.status

    try:
        wait_for_line(process, "Foxglove bridge on ws://127.0.0.1:")
        assert asyncio.run(handshake(["some.other.v1"])) == 400
        assert asyncio.run(handshake([])) == 400
        assert asyncio.run(handshake(["foxglove.websocket.v1"])) == 101
    finally:
        process.terminate()
        process.wait(10)
        process.stdout.close()


def test_the_plan_service_takes_every_plan_parameter() -> None:
    from mopp.foxglove_bridge import PLAN_REQUEST_FIELDS, parse_plan_request
    from shared.plan import PLAN_PARAMETERS

    body = b'{"start": 3, "goal": 17, "layer": "keyframes", "thin": 2, "objectives": ["distance", "car"]}'
    assert parse_plan_request(body) == {"start": "3", "goal": "17", "objectives": "distance,car",
                                        "layer": "keyframes", "thin": "2"}
    with pytest.raises(ValueError, match="unknown parameter.*'colour'"):
        parse_plan_request(b'{"start": 3, "goal": 17, "colour": "red"}')
    assert set(PLAN_REQUEST_FIELDS) <= set(PLAN_PARAMETERS)
