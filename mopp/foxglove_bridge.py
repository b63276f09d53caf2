"""``mopp foxglove``: MOPP in Foxglove, live over the Foxglove WebSocket protocol (and into MCAP).

A bus client built on foxglove-sdk (optional extra: ``pip install -e '.[foxglove]'``, ~54 MB). It
turns what MOPP sends into Foxglove's own schemas, so the app's 3D, Image, Raw Message and Plot panels
show them without configuration:

| topic | schema | from |
|---|---|---|
| ``/camera/left`` | ``foxglove.CompressedImage`` (JPEG) | ``mopp/camera/stereo`` (left image; ``--image-every N``) |
| ``/slam/pose`` | ``foxglove.PoseInFrame`` | each ``mopp/slam/keyframe`` |
| ``/tf`` | ``foxglove.FrameTransform`` ``map`` -> ``camera`` | each keyframe |
| ``/slam/keyframes`` | ``foxglove.PosesInFrame`` | the map, whenever its version changes |
| ``/map/scene`` | ``foxglove.SceneUpdate``: edges, vehicles, labelled keyframes and places | ``mopp/graph`` |
| ``/plan/paths`` | ``foxglove.SceneUpdate``: one coloured line per Pareto path | every plan the planner announces |
| ``/plan/result`` | JSON: the planner's reply | every plan the planner announces |

Plans are answered by the Foxglove service ``/mopp/plan`` (JSON request ``{"start": 3, "goal": 17}``,
optionally any other plan parameter of shared/plan.py: ``objectives``, ``max_paths``, ``start_xy``/``goal_xy``,
``layer``, ``thin``, ...; the reply is the planner's JSON), and
``--plan START:GOAL`` asks a standing plan again whenever the map changes. Click to plan: the server offers
``clientPublish``; a point the 3D panel publishes on ``/clicked_point`` (start, then goal), ``/initialpose``
(start) or ``/move_base_simple/goal`` (goal) is snapped to the nearest keyframe (mopp/foxglove_clicks.py) and
planned. Every plan anyone asks reaches ``/plan/paths`` and ``/plan/result`` the same way: as the planner's
announcement on ``mopp/planner/plans`` (shared/plan.py ``PlanAnnouncement``).

Scene entities: one per keyframe (``keyframe/<id>``) and per place (``place/<id>``), each with a text label
and its id as metadata, so the 3D panel names what is clicked.

Frames: the ``map`` frame of mopp/frames.py (z up: x forward, y left of the first camera).

Stamps: the data's time, never the wall clock, so a recording replays on the data's timeline and a live view
lines the camera up with the map. Each message's ``timestamp`` field and its log time (the MCAP log time, the
WebSocket message time) are the same: a camera image at its frame's time; ``/slam/pose`` and ``/tf`` at their
keyframe's; ``/slam/keyframes``, ``/map/scene``, ``/plan/paths`` and ``/plan/result`` at the map's latest
keyframe (mopp/ros2_frames.py ``stamp_ns``, ``map_stamp_ns``, as the ROS 2 bridge does). A replay's times
start near 0 (KITTI's ``times.txt``), so Foxglove shows them as 1970: that is the data's clock.

Late joiners: the last message of each state topic (:data:`LATCHED_TOPICS`: the map, the scene, the
keyframes, tf, the pose and the plan) is kept and sent to a client the moment it subscribes, to that
client alone, so an app opened after the map has settled shows it at once instead of waiting for the map
to change (a bridge started after the drive, which saw no keyframe live, sends the camera at the map's
last keyframe). Both WebSocket subprotocols are served, ``foxglove.sdk.v1`` and the classic
``foxglove.websocket.v1`` (mopp/foxglove_gateway.py).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from collections.abc import Callable

import cv2
import numpy as np

from mopp.bridge_inputs import pump
from mopp.client import PlanError, PlannerClient, keyspace_from_args, parse_standing
from mopp.foxglove_clicks import ClickError, clicked, nearest_keyframe
from mopp.frames import pose_to_map, to_map
from mopp.options.foxglove import build_parser
from mopp.palette import PLACE_RGB, SEGMENT_RGB, landmark_rgb, route_colour
from mopp.ros2_frames import map_stamp_ns, stamp_ns
from shared.bus import Bus
from shared.config import bus_config_from_args
from shared.keys import KeySpace
from shared.log import setup_logging
from shared.messages import KeyframeEvent, PosesEvent, StereoFrame
from shared.plan import PLAN_PARAMETERS, GraphReply, PlanAnnouncement, PlanReply, plan_parameters
from shared.runtime import open_tool_bus, run_async, stop_on_signals

try:
    import foxglove
    from foxglove import channels as fc
    from foxglove import messages as fm
except ImportError:  # the optional extra is not installed: main() says so in one line
    foxglove = None

log = logging.getLogger("mopp.foxglove")
EDGE_COLOURS = {"odometry": (0.45, 0.45, 0.45), "loop": (0.5, 0.34, 0.76), "proximity": (0.15, 0.65, 0.6),
                "closest": (0.9, 0.6, 0.1)}
VEHICLE_SIZE = {"car": (4.5, 1.8, 1.5), "truck": (8.0, 2.5, 3.2)}
MAP_FRAME = "map"
PLAN_SERVICE = "/mopp/plan"
# The planner's reply (services/planner/requests.py plan_reply), for the Raw Message and Plot panels.
PLAN_JSON_SCHEMA = json.dumps({
    "type": "object",
    "properties": {"start": {"type": "integer"}, "goal": {"type": "integer"},
                   "objectives": {"type": "array", "items": {"type": "string"}},
                   "paths": {"type": "array", "items": {"type": "object", "properties": {
                       "nodes": {"type": "array", "items": {"type": "integer"}},
                       "cost": {"type": "array", "items": {"type": "number"}}}}},
                   "complete": {"type": "boolean"}, "reason": {"type": ["string", "null"]}}}).encode()
# The request of the /mopp/plan service: every plan parameter (shared/plan.py), typed where it is not text.
PLAN_REQUEST_FIELDS = {"start": {"type": "integer"}, "goal": {"type": "integer"}, "max_paths": {"type": "integer"},
                       "all_paths": {"type": "boolean"}, "layer": {"type": "string", "enum": ["places", "keyframes"]},
                       "thin": {"type": "integer"}}
TOPICS = ("/camera/left", "/slam/pose", "/tf", "/slam/keyframes", "/map/scene", "/plan/paths", "/plan/result")
# State, not a stream: a new subscriber gets the last message at once (the camera is a stream, and 10 Hz anyway).
LATCHED_TOPICS = frozenset(TOPICS) - {"/camera/left"}


def parse_plan_request(payload: bytes | str) -> dict[str, str]:
    """The JSON body of a ``/mopp/plan`` service call -> plan parameters; ValueError says what is wrong."""
    try:
        body = json.loads(payload or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ValueError('the request is not JSON; send e.g. {"start": 3, "goal": 17}') from None
    if not isinstance(body, dict):
        raise ValueError('the request must be a JSON object, e.g. {"start": 3, "goal": 17}')
    return plan_parameters(body)


def _colour(rgb: tuple[float, float, float], alpha: float = 1.0):
    return fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=alpha)


def _hex_colour(text: str, alpha: float = 1.0):
    return _colour(tuple(int(text[i:i + 2], 16) / 255 for i in (1, 3, 5)), alpha)


def _pose(position, quaternion=(0.0, 0.0, 0.0, 1.0)):
    return fm.Pose(position=fm.Vector3(x=float(position[0]), y=float(position[1]), z=float(position[2])),
                   orientation=fm.Quaternion(x=float(quaternion[0]), y=float(quaternion[1]), z=float(quaternion[2]),
                                             w=float(quaternion[3])))


def _point(p):
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _label(position, text: str, font_size: float):
    """A text that faces the viewer at a constant size on screen (a keyframe's or place's name)."""
    return fm.TextPrimitive(pose=_pose(position), billboard=True, font_size=font_size, scale_invariant=True,
                            color=_colour((0.1, 0.1, 0.1)), text=text)


def _stamp(ns: int) -> object:
    """Integer nanoseconds of the data's time as a Foxglove Timestamp (the message's own ``timestamp``)."""
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def graph_scene(graph: dict, stamp) -> object:
    """The map as a SceneUpdate: one LineList entity per edge kind, cubes for vehicles, places and segments."""
    from mopp.export import graph_layers, item_position

    positions = {n["id"]: to_map(n["position"])[0] for n in graph.get("nodes", [])}
    by_kind: dict[str, list] = {}
    for edge in graph.get("edges", []):
        if edge.get("a") in positions and edge.get("b") in positions:
            by_kind.setdefault(edge.get("kind", "odometry"), []).extend(
                [_point(positions[edge["a"]]), _point(positions[edge["b"]])])
    entities = [fm.SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id=f"edges/{kind}",
                               lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, points=points,
                                                       thickness=2.0, scale_invariant=True,
                                                       color=_colour(EDGE_COLOURS.get(kind, (0.3, 0.3, 0.3))))])
                for kind, points in sorted(by_kind.items())]
    # One entity per keyframe and per place, with its id, a label and its attributes as metadata: what the 3D
    # panel shows when one is clicked, and what a click to plan is snapped to (FoxgloveBridge.on_click).
    timestamps = {n["id"]: n.get("timestamp") for n in graph.get("nodes", [])}
    entities.extend(fm.SceneEntity(
        timestamp=stamp, frame_id=MAP_FRAME, id=f"keyframe/{node}",
        metadata=[fm.KeyValuePair(key="keyframe", value=str(node)),
                  fm.KeyValuePair(key="timestamp", value=f"{timestamps.get(node) or 0.0:.3f}")],
        spheres=[fm.SpherePrimitive(pose=_pose(p), size=fm.Vector3(x=0.6, y=0.6, z=0.6),
                                    color=_colour((0.33, 0.43, 0.48)))],
        texts=[_label(p, f"kf {node}", 10.0)]) for node, p in positions.items())
    layers = graph_layers(graph)
    cubes = []
    for vehicle in layers["vehicles"]:
        position = item_position(vehicle)
        if position is not None:
            size = VEHICLE_SIZE.get(str(vehicle.get("class")), (4.5, 1.8, 1.5))
            centre = to_map(position)[0]
            cubes.append(fm.CubePrimitive(pose=_pose(centre), size=fm.Vector3(x=size[0], y=size[1], z=size[2]),
                                          color=_colour(landmark_rgb(vehicle.get("class")), 0.85)))
    if cubes:
        entities.append(fm.SceneEntity(timestamp=stamp, frame_id=MAP_FRAME, id="vehicles", cubes=cubes))
    places = {p.get("id"): item_position(p) for p in layers["places"]}
    places = {k: to_map(v)[0] for k, v in places.items() if v is not None}
    if places:
        segment_points = [_point(places[s[k]]) for s in layers["segments"] if s.get("a") in places
                          and s.get("b") in places for k in ("a", "b")]
        if segment_points:
            entities.append(fm.SceneEntity(
                timestamp=stamp, frame_id=MAP_FRAME, id="segments",
                lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, points=segment_points,
                                        thickness=4.0, scale_invariant=True, color=_colour(SEGMENT_RGB))]))
        entities.extend(fm.SceneEntity(
            timestamp=stamp, frame_id=MAP_FRAME, id=f"place/{place}",
            metadata=[fm.KeyValuePair(key="place", value=str(place))],
            spheres=[fm.SpherePrimitive(pose=_pose(p), size=fm.Vector3(x=3.0, y=3.0, z=0.5),
                                        color=_colour(PLACE_RGB, 0.6))],
            texts=[_label(p + [0, 0, 1.5], f"place {place}", 13.0)]) for place, p in places.items())
    return fm.SceneUpdate(entities=entities)


def camera_messages(pose, stamp) -> tuple[object, object]:
    """The camera ``pose`` (3x4 row-major, SLAM frame) as a PoseInFrame and a ``map -> camera`` FrameTransform."""
    position, quaternion = pose_to_map(pose)
    transform = fm.FrameTransform(
        timestamp=stamp, parent_frame_id=MAP_FRAME, child_frame_id="camera",
        translation=fm.Vector3(x=position[0], y=position[1], z=position[2]),
        rotation=fm.Quaternion(x=quaternion[0], y=quaternion[1], z=quaternion[2], w=quaternion[3]))
    return fm.PoseInFrame(timestamp=stamp, frame_id=MAP_FRAME, pose=_pose(position, quaternion)), transform


def paths_scene(plan: dict, graph: dict | None, stamp) -> object:
    """Each Pareto path as a coloured line (earlier paths replaced: a deletion of all, then the new ones)."""
    positions = {n["id"]: to_map(n["position"])[0] for n in (graph or {}).get("nodes", [])}
    entities = []
    for i, path in enumerate(plan.get("paths", [])):
        points = [_point(positions[n] + [0, 0, 0.3]) for n in path.get("nodes", []) if n in positions]
        cost = ", ".join(f"{o}={c:g}" for o, c in zip(plan.get("objectives", []), path.get("cost", [])))
        entities.append(fm.SceneEntity(
            timestamp=stamp, frame_id=MAP_FRAME, id=f"path{i}",
            metadata=[fm.KeyValuePair(key="cost", value=cost)],
            lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, points=points, thickness=4.0,
                                    scale_invariant=True, color=_hex_colour(route_colour(i)))]))
    return fm.SceneUpdate(deletions=[fm.SceneEntityDeletion(timestamp=stamp, type=fm.SceneEntityDeletionType.All)],
                          entities=entities)


class FoxgloveBridge:
    """Logs MOPP's bus traffic onto Foxglove channels of ``context`` (a server, an MCAP file, or both)."""

    def __init__(self, bus: Bus, context, *, image_every: int = 1, jpeg_quality: int = 80, poll_s: float = 1.0,
                 standing_plans: list[dict[str, object]] | None = None, keyspace: KeySpace | None = None) -> None:
        self.bus = bus
        self.client = PlannerClient(bus, keyspace)
        self.keys = self.client.keys
        self.image_every = max(1, image_every)
        self.jpeg_quality = jpeg_quality
        self.poll_s = poll_s
        self.standing_plans = standing_plans or []
        self.graph: dict | None = None
        self.version: int | None = None
        self.counts = dict.fromkeys(TOPICS, 0)
        self.rejected = 0
        self.latest: dict[str, tuple[object, object, int]] = {}  # topic -> (channel, message, log time)
        self.plan_hooks: list[Callable[[dict, dict | None], None]] = []  # (plan, graph), for each plan drawn
        self.click_ends: dict[int, dict[str, int]] = {}  # client -> the start and goal its clicks set
        self._clicks: set[asyncio.Task] = set()
        self.image = fc.CompressedImageChannel("/camera/left", context=context)
        self.pose = fc.PoseInFrameChannel("/slam/pose", context=context)
        self.tf = fc.FrameTransformChannel("/tf", context=context)
        self.keyframes = fc.PosesInFrameChannel("/slam/keyframes", context=context)
        self.scene = fc.SceneUpdateChannel("/map/scene", context=context)
        self.paths = fc.SceneUpdateChannel("/plan/paths", context=context)
        self.result = foxglove.Channel("/plan/result", message_encoding="json", context=context,
                                       schema=foxglove.Schema(name="mopp.Plan", encoding="jsonschema",
                                                              data=PLAN_JSON_SCHEMA))

    def _log(self, channel, topic: str, message, log_time: int) -> None:
        channel.log(message, log_time=log_time)
        self.counts[topic] += 1
        if topic in LATCHED_TOPICS:
            self.latest[topic] = (channel, message, log_time)

    def send_latest(self, topic: str, sink_id: int) -> bool:
        """Send ``topic``'s last message to the one sink ``sink_id`` (a client that just subscribed)."""
        latest = self.latest.get(topic) or self._camera_from_map(topic)
        if latest is None:
            return False
        channel, message, log_time = latest
        channel.log(message, log_time=log_time, sink_id=sink_id)
        return True

    def _camera_from_map(self, topic: str) -> tuple[object, object, int] | None:
        """/slam/pose or /tf for a bridge that started after the drive (no keyframe seen live): the camera
        at the map's last keyframe. Only for late joiners, so a recording holds one pose per live keyframe."""
        nodes = [n for n in (self.graph or {}).get("nodes", []) if len(n.get("pose", [])) == 12]
        if topic not in ("/slam/pose", "/tf") or not nodes:
            return None
        ns = stamp_ns(nodes[-1].get("timestamp") or 0.0)  # that keyframe's time, as a live one would have
        pose, transform = camera_messages(nodes[-1]["pose"], _stamp(ns))
        return (self.pose, pose, ns) if topic == "/slam/pose" else (self.tf, transform, ns)

    def subscription_listener(self, loop: asyncio.AbstractEventLoop) -> LateJoiners:
        return LateJoiners(self, loop)

    # --- bus messages -> channels -------------------------------------------------------------

    def on_frame(self, frame: StereoFrame) -> None:
        if frame.index % self.image_every:
            return
        image = np.frombuffer(frame.left, dtype=np.uint8).reshape(frame.height, frame.width)
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if ok:
            ns = stamp_ns(frame.timestamp)
            self._log(self.image, "/camera/left", fm.CompressedImage(timestamp=_stamp(ns), frame_id="camera",
                                                                     data=jpeg.tobytes(), format="jpeg"), ns)

    def on_keyframe(self, keyframe: KeyframeEvent) -> None:
        ns = stamp_ns(keyframe.timestamp)
        pose, transform = camera_messages(keyframe.pose, _stamp(ns))
        self._log(self.pose, "/slam/pose", pose, ns)
        self._log(self.tf, "/tf", transform, ns)

    def on_graph(self, reply: GraphReply) -> None:
        graph = self.graph = reply.body
        ns = map_stamp_ns(graph)
        stamp = _stamp(ns)
        self.version = reply.version
        poses = [_pose(*pose_to_map(n["pose"])) for n in graph.get("nodes", []) if len(n.get("pose", [])) == 12]
        self._log(self.keyframes, "/slam/keyframes", fm.PosesInFrame(timestamp=stamp, frame_id=MAP_FRAME,
                                                                     poses=poses), ns)
        self._log(self.scene, "/map/scene", graph_scene(graph, stamp), ns)

    def on_plan(self, plan: dict) -> None:
        ns = map_stamp_ns(self.graph)  # the map the paths are drawn on (on_announced brings it up to date)
        self._log(self.paths, "/plan/paths", paths_scene(plan, self.graph, _stamp(ns)), ns)
        self._log(self.result, "/plan/result", plan, ns)
        for hook in self.plan_hooks:
            try:
                hook(plan, self.graph)
            except Exception:
                log.exception("plan hook failed")

    # --- plans --------------------------------------------------------------------------------

    async def plan(self, params: dict[str, str]) -> dict:
        """Ask the planner; ValueError with its message. The answer reaches /plan/paths and /plan/result as the
        planner's announcement (:meth:`on_announced`), like every plan anyone asks."""
        try:
            reply = await self.client.plan(params)
        except PlanError as exc:
            raise ValueError(exc.refused if exc.refused is not None else str(exc)) from None
        return reply.as_sent()

    def on_standing_plan(self, reply: PlanReply, _request: object) -> None:
        """Nothing: the answer comes back as the planner's announcement (it would be drawn twice)."""

    def click(self, client_id: int, topic: str, payload: bytes) -> None:
        """A message a client published (the SDK's thread hands it to the loop): planned in the background."""
        task = asyncio.ensure_future(self.on_click(client_id, topic, payload))
        self._clicks.add(task)
        task.add_done_callback(self._clicks.discard)

    async def on_click(self, client_id: int, topic: str, payload: bytes) -> dict | None:
        """Click to plan: the point snapped to the nearest keyframe sets the start or the goal of this client (a
        ``/clicked_point`` sets them in turn); with both set, the plan is asked, and its answer reaches
        /plan/paths as the planner's announcement. A bad message or a refused plan is one log line."""
        try:
            role, xy = clicked(topic, payload)
            if self.graph is None:
                await self.refresh_graph()
            node, off = nearest_keyframe(self.graph, xy)
        except ClickError as exc:
            log.warning("click on %s ignored: %s", topic[:60], exc)
            return None
        ends = self.click_ends.setdefault(client_id, {})
        if role == "next":
            role = "goal" if "start" in ends and "goal" not in ends else "start"
            if role == "start":
                ends.clear()
        ends[role] = node
        log.info("click: %s at keyframe %d (%.1f m from the point)", role, node, off)
        if "start" not in ends or "goal" not in ends:
            return None
        try:
            return await self.plan({"start": str(ends["start"]), "goal": str(ends["goal"])})
        except ValueError as exc:
            log.warning("click to plan %d -> %d refused: %s", ends["start"], ends["goal"], exc)
            return None

    async def on_announced(self, announcement: PlanAnnouncement) -> None:
        """A plan the planner answered, whoever asked: drawn on /plan/paths, sent on /plan/result."""
        plan = announcement.reply.to_json()
        if self.graph is None or (announcement.reply.graph_version or 0) > (self.version or 0):
            # The paths are drawn on the map they were planned on. The map only: the poll loop asks the
            # standing plans at its next poll, once.
            graph = await self.client.changed_graph(self.version)
            if graph is not None:
                self.on_graph(graph)
        self.on_plan(plan)

    def service_handler(self, loop: asyncio.AbstractEventLoop) -> Callable:
        """The ``/mopp/plan`` service handler; foxglove calls it on its own thread."""
        def handle(request) -> bytes:
            params = parse_plan_request(request.payload)
            plan = asyncio.run_coroutine_threadsafe(self.plan(params), loop).result(60.0)
            return json.dumps(plan).encode()
        return handle

    # --- running ------------------------------------------------------------------------------

    async def refresh_graph(self) -> bool:
        """One poll of the map (mopp/client.py): on a new version, the map channels and the standing plans."""
        before = self.version
        await self.client.refresh(before, on_graph=self.on_graph, standing=self.standing_plans,
                                  on_plan=self.on_standing_plan)
        return self.version != before

    async def _pump(self, key: str, cls, handler, maxsize: int) -> None:
        def rejected() -> None:
            self.rejected += 1

        await pump(self.bus, key, cls, handler, maxsize, rejected, log)

    async def run(self, stop: asyncio.Event) -> None:
        keys = self.keys
        tasks = [asyncio.ensure_future(self._pump(keys.planner_plans, PlanAnnouncement, self.on_announced, maxsize=0)),
                 asyncio.ensure_future(self._pump(keys.camera_stereo, StereoFrame, self.on_frame, maxsize=4)),
                 asyncio.ensure_future(self._pump(keys.slam_keyframe, KeyframeEvent, self.on_keyframe, maxsize=0)),
                 asyncio.ensure_future(self._pump(keys.slam_poses, PosesEvent, lambda _m: None, maxsize=1)),
                 asyncio.ensure_future(self.client.watch(stop, on_graph=self.on_graph, standing=self.standing_plans,
                                                         on_plan=self.on_standing_plan, poll_s=self.poll_s))]
        try:
            await stop.wait()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


class LateJoiners:
    """A foxglove ServerListener: each new subscription gets its topic's last message (FoxgloveBridge.latest),
    and what a client publishes on a click topic (mopp/foxglove_clicks.py) goes to FoxgloveBridge.on_click.

    The SDK calls it on its own thread; the work is done on the event loop, which owns the bridge's state.
    """

    def __init__(self, bridge: FoxgloveBridge, loop: asyncio.AbstractEventLoop) -> None:
        self.bridge = bridge
        self.loop = loop
        self.client_topics: dict[tuple[int, int], str] = {}  # (client, its channel id) -> topic

    def on_client_advertise(self, client, channel) -> None:
        self.client_topics[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self.client_topics.pop((client.id, client_channel_id), None)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        topic = self.client_topics.get((client.id, client_channel_id))
        if topic is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.bridge.click, client.id, topic, bytes(data))

    def on_subscribe(self, client, channel) -> None:
        if channel.topic in LATCHED_TOPICS and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.bridge.send_latest, channel.topic, client.id)

    def on_unsubscribe(self, client, channel) -> None:
        return None


def require_foxglove(prog: str) -> bool:
    if foxglove is None:
        print(f"{prog}: foxglove-sdk is not installed; pip install -e '.[foxglove]' (about 54 MB)", file=sys.stderr)
        return False
    return True


def plan_service(bridge: FoxgloveBridge, loop: asyncio.AbstractEventLoop):
    schema = {"type": "object", "properties": {name: PLAN_REQUEST_FIELDS.get(name, {"type": "string"})
                                               for name in PLAN_PARAMETERS}}
    request = foxglove.MessageSchema(encoding="json", schema=foxglove.Schema(
        name="mopp.PlanRequest", encoding="jsonschema", data=json.dumps(schema).encode()))
    response = foxglove.MessageSchema(encoding="json", schema=foxglove.Schema(
        name="mopp.Plan", encoding="jsonschema", data=PLAN_JSON_SCHEMA))
    return foxglove.Service(PLAN_SERVICE, schema=foxglove.ServiceSchema("mopp.Plan", request=request,
                                                                        response=response),
                            handler=bridge.service_handler(loop))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not require_foxglove("mopp foxglove"):
        return 2
    try:
        standing = parse_standing(args.plan)
    except ValueError as exc:
        print(f"mopp foxglove: {exc}", file=sys.stderr)
        return 2
    setup_logging("foxglove")
    return run_async(_serve(args, standing))


async def _serve(args: argparse.Namespace, standing: list[dict[str, object]]) -> int:
    stop = stop_on_signals()
    bus = await open_tool_bus("mopp foxglove", bus_config_from_args(args))
    if bus is None:
        return 1
    from mopp.ros2 import bridge_from_args

    try:
        ros2 = bridge_from_args(bus, args)
    except ValueError as exc:
        print(f"mopp foxglove: {exc}", file=sys.stderr)
        bus.close()
        return 2
    context = foxglove.Context()
    bridge = FoxgloveBridge(bus, context, image_every=args.image_every, jpeg_quality=args.jpeg_quality,
                            poll_s=args.poll, standing_plans=standing, keyspace=keyspace_from_args(args))
    from mopp.foxglove_gateway import SUBPROTOCOLS, start_gateway  # aiohttp: only for the live server

    writer = foxglove.open_mcap(args.record, allow_overwrite=True, context=context) if args.record else None
    loop = asyncio.get_running_loop()
    try:  # the SDK server on a private loopback port; the public one is the gateway's (both subprotocols)
        server = foxglove.start_server(name="mopp", host="127.0.0.1", port=0, context=context,
                                       capabilities=[foxglove.Capability.Services,
                                                     foxglove.Capability.ClientPublish],
                                       supported_encodings=["json"],
                                       server_listener=bridge.subscription_listener(loop),
                                       services=[plan_service(bridge, loop)])
    except Exception as exc:
        print(f"mopp foxglove: cannot start the Foxglove server: {exc}", file=sys.stderr)
        bus.close()
        return 1
    try:
        gateway, port = await start_gateway(args.host, args.port, server.port)
    except OSError as exc:
        print(f"mopp foxglove: cannot serve on {args.host}:{args.port}: {exc.strerror or exc}", file=sys.stderr)
        server.stop()
        bus.close()
        return 1
    print(f"Foxglove bridge on ws://{args.host}:{port} (open it in Foxglove: Open connection -> "
          f"Foxglove WebSocket; subprotocols {' and '.join(SUBPROTOCOLS)}); Ctrl-C stops", flush=True)
    try:
        await asyncio.gather(bridge.run(stop), *([ros2.run(stop)] if ros2 else []))
    finally:
        await gateway.cleanup()
        server.stop()
        if writer is not None:
            writer.close()
        bus.close()
    return 0
