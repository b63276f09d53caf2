"""``mopp ros2``: Pareto plans, the map and TF as ROS 2 topics, over rmw_zenoh, without a ROS installation.

Off by default: a separate bridge process (``mopp ros2``), a bus client like any other. It publishes

- ``/<prefix>/plan/path<i>`` (``nav_msgs/msg/Path``): path ``i`` of every plan the planner answered, whoever
  asked (the planner announces each on ``mopp/planner/plans``: ``mopp plan``, ``z_get``, the web page,
  Foxglove, the standing plans), one pose per keyframe (the camera's pose in the z-up ``map`` frame of
  mopp/frames.py);
- ``/<prefix>/map`` (``visualization_msgs/msg/MarkerArray``): edges as LINE_LISTs (namespace ``edges/<kind>``),
  keyframes as a SPHERE_LIST, vehicles as CUBEs and places where the graph has them; sent whenever the map
  changes and every ``--map-every`` seconds (the topic is volatile, so a late ``ros2 topic echo`` sees it);
- ``/tf`` (``tf2_msgs/msg/TFMessage``): ``odom -> base_link`` at SLAM's current pose (each keyframe), and
  ``/tf_static``: ``map -> odom`` and ``base_link -> camera`` (mopp/ros2_frames.py), offered transient-local;
- with ``--sim-time``: ``/clock`` (``rosgraph_msgs/msg/Clock``), the data's time;
- with ``--camera``: ``/<prefix>/camera/left/image_raw`` (``sensor_msgs/msg/Image``, mono8) and ``camera_info``.

Stamps are the data's time (the keyframe's or frame's timestamp), never the wall clock.

Late joiners: when a ROS 2 subscription appears (its rmw_zenoh liveliness token, ``MS``), the last message of
its topic is sent again at once, which is what transient-local durability would give it. Only the path topics
the current plan fills are advertised; the others are un-advertised until a plan fills them.

Plans: ``--plan START:GOAL`` (repeatable) is asked again on every map change; while one of its keyframes does
not exist yet, it waits quietly (one log line) instead of asking (mopp/client.py).

Wire layout of rmw_zenoh (rmw_zenoh_cpp 0.2+ on Zenoh 1.x: Jazzy, Kilted, Rolling; defined once in
shared/ros2_wire.py), from its sources (``liveliness_utils.cpp``, ``attachment_helpers.cpp``,
``rmw_publisher_data.cpp``):

- data key ``<domain>/<topic without leading/trailing '/'>/<pkg>::msg::dds_::<Type>_/RIHS01_<sha256>``;
- payload: CDR, little endian, with its 4-byte encapsulation header (rosbags ``serialize_cdr``);
- attachment (without it rmw_zenoh drops the sample): Zenoh's serialisation of (int64 sequence number,
  int64 source timestamp in ns, 16-byte gid), 33 bytes;
- liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP>/<enclave>/<namespace>/<node>``
  ``[/<topic>/<type>/<hash>/<qos>]``, ``/`` inside a field written ``%``.

Type hashes (RIHS01, REP 2011) and CDR come from ``rosbags`` (optional extra ``.[ros2]``). The same bridge
writes a rosbag2 for ``mopp record --ros2 DIR`` (mopp/ros2_bag.py).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mopp.bridge_inputs import pump
from mopp.client import PlannerClient, keyspace_from_args, parse_standing
from mopp.frames import pose_to_map, to_map
from mopp.options.ros2 import build_parser
from mopp.palette import PLACE_RGB, landmark_rgb
from mopp.ros2_frames import BASE_FRAME, CAMERA_FRAME, MAP_FRAME, ODOM_FRAME, base_link_in_map, camera_in_base, stamp_ns
from shared.bus import Bus
from shared.config import bus_config_from_args
from shared.keys import KeySpace
from shared.log import setup_logging
from shared.messages import Calibration, KeyframeEvent, StereoFrame, decode
from shared.plan import GraphReply, PlanAnnouncement, PlanReply
from shared.ros2_wire import (  # noqa: F401 - the wire layout, re-exported for the callers of mopp.ros2
    ADMIN_SPACE,
    DEFAULT_QOS,
    TRANSIENT_LOCAL_QOS,
    attachment,
    dds_type_name,
    gid_of,
    mangle,
    node_token,
    publisher_token,
    subscription_topic,
    topic_key,
    typestore,
)
from shared.runtime import open_tool_bus, run_async, stop_on_signals

log = logging.getLogger("mopp.ros2")
PATH_TYPE = "nav_msgs/msg/Path"
MARKERS_TYPE = "visualization_msgs/msg/MarkerArray"
TF_TYPE = "tf2_msgs/msg/TFMessage"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TOPIC, TF_STATIC_TOPIC, CLOCK_TOPIC = "/tf", "/tf_static", "/clock"
MARKER = {"CUBE": 1, "SPHERE_LIST": 7, "LINE_LIST": 5, "ADD": 0, "DELETEALL": 3}
EDGE_COLOURS = {"odometry": (0.45, 0.45, 0.45), "loop": (0.5, 0.34, 0.76), "proximity": (0.15, 0.65, 0.6),
                "closest": (0.9, 0.6, 0.1)}


# --- messages -----------------------------------------------------------------------------------


class Messages:
    """Builders of the ROS 2 messages from MOPP's graph and plan JSON (rosbags dataclasses)."""

    def __init__(self, store=None) -> None:
        self.store = store or typestore()
        self.t = self.store.types

    def stamp(self, ns: int):
        return self.t["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, ns: int, frame: str = "map"):
        return self.t["std_msgs/msg/Header"](stamp=self.stamp(ns), frame_id=frame)

    def pose(self, position, quaternion=(0.0, 0.0, 0.0, 1.0)):
        g = self.t
        return g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2])),
            orientation=g["geometry_msgs/msg/Quaternion"](x=float(quaternion[0]), y=float(quaternion[1]),
                                                          z=float(quaternion[2]), w=float(quaternion[3])))

    def point(self, p):
        return self.t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))

    def path(self, nodes: list[int], graph: dict, ns: int):
        """One Pareto path: the camera pose at each of its keyframes, each stamped with its keyframe's time (the
        data's, when the camera was there); the path itself with ``ns``, the data's time now."""
        by_id = {n["id"]: n for n in graph.get("nodes", [])}
        stamped = []
        for node in nodes:
            item = by_id.get(node)
            if item is None or len(item.get("pose") or []) != 12:
                continue
            stamped.append(self.t["geometry_msgs/msg/PoseStamped"](
                header=self.header(stamp_ns(item.get("timestamp") or 0.0)), pose=self.pose(*pose_to_map(item["pose"]))))
        return self.t[PATH_TYPE](header=self.header(ns), poses=stamped)

    def transform(self, parent: str, child: str, translation, quaternion, ns: int):
        t = self.t
        return t["geometry_msgs/msg/TransformStamped"](
            header=self.header(ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(translation[0]), y=float(translation[1]),
                                                           z=float(translation[2])),
                rotation=t["geometry_msgs/msg/Quaternion"](x=float(quaternion[0]), y=float(quaternion[1]),
                                                           z=float(quaternion[2]), w=float(quaternion[3]))))

    def tf(self, transforms: list):
        return self.t[TF_TYPE](transforms=transforms)

    def clock(self, ns: int):
        return self.t[CLOCK_TYPE](clock=self.stamp(ns))

    def image(self, frame: StereoFrame, ns: int):
        """The left image, mono8, in the ``camera`` frame."""
        return self.t[IMAGE_TYPE](header=self.header(ns, CAMERA_FRAME), height=frame.height, width=frame.width,
                                  encoding="mono8", is_bigendian=0, step=frame.width,
                                  data=np.frombuffer(frame.left, dtype=np.uint8))

    def camera_info(self, calibration: Calibration, ns: int):
        """The rectified left camera: no distortion, P with the stereo pair's intrinsics (Tx = 0 on the left)."""
        fx, fy, cx, cy = calibration.fx, calibration.fy, calibration.cx, calibration.cy
        t = self.t
        return t[CAMERA_INFO_TYPE](
            header=self.header(ns, CAMERA_FRAME), height=calibration.height, width=calibration.width,
            distortion_model="plumb_bob", d=np.zeros(5), k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=float),
            r=np.eye(3).reshape(-1), p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=float),
            binning_x=0, binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))

    def marker(self, ns: int, namespace: str, marker_id: int, kind: str, *, points=(), pose=None,
               scale=(1.0, 1.0, 1.0), colour=(0.5, 0.5, 0.5, 1.0)):
        t = self.t
        return t["visualization_msgs/msg/Marker"](
            header=self.header(ns), ns=namespace, id=marker_id, type=MARKER[kind], action=MARKER["ADD"],
            pose=pose or self.pose((0.0, 0.0, 0.0)),
            scale=t["geometry_msgs/msg/Vector3"](x=float(scale[0]), y=float(scale[1]), z=float(scale[2])),
            color=t["std_msgs/msg/ColorRGBA"](r=colour[0], g=colour[1], b=colour[2], a=colour[3]),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
            points=[self.point(p) for p in points], colors=[], texture_resource="",
            texture=t["sensor_msgs/msg/CompressedImage"](header=self.header(ns), format="",
                                                         data=np.zeros(0, dtype=np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
            mesh_use_embedded_materials=False)

    def map_markers(self, graph: dict, ns: int):
        """The map as a MarkerArray: DELETEALL first (a shrunk map leaves nothing behind), then the layers."""
        from mopp.export import graph_layers, item_position

        positions = {n["id"]: to_map(n["position"])[0] for n in graph.get("nodes", [])}
        delete_all = self.marker(ns, "", 0, "CUBE")
        delete_all.action = MARKER["DELETEALL"]
        markers = [delete_all]
        by_kind: dict[str, list] = {}
        for edge in graph.get("edges", []):
            if edge.get("a") in positions and edge.get("b") in positions:
                by_kind.setdefault(edge.get("kind", "odometry"), []).extend([positions[edge["a"]],
                                                                             positions[edge["b"]]])
        for i, (kind, points) in enumerate(sorted(by_kind.items())):
            markers.append(self.marker(ns, f"edges/{kind}", i, "LINE_LIST", points=points, scale=(0.3, 0, 0),
                                       colour=(*EDGE_COLOURS.get(kind, (0.3, 0.3, 0.3)), 1.0)))
        if positions:
            markers.append(self.marker(ns, "keyframes", 0, "SPHERE_LIST", points=list(positions.values()),
                                       scale=(0.6, 0.6, 0.6), colour=(0.33, 0.43, 0.48, 1.0)))
        layers = graph_layers(graph)
        for i, vehicle in enumerate(layers["vehicles"]):
            position = item_position(vehicle)
            if position is not None:
                truck = vehicle.get("class") == "truck"
                markers.append(self.marker(ns, f"vehicles/{vehicle.get('class', 'vehicle')}", i, "CUBE",
                                           pose=self.pose(to_map(position)[0]),
                                           scale=(8.0, 2.5, 3.2) if truck else (4.5, 1.8, 1.5),
                                           colour=(*landmark_rgb(vehicle.get("class")), 0.85)))
        places = [to_map(p)[0] for p in (item_position(q) for q in layers["places"]) if p is not None]
        if places:
            markers.append(self.marker(ns, "places", 0, "SPHERE_LIST", points=places, scale=(3.0, 3.0, 0.5),
                                       colour=(*PLACE_RGB, 0.6)))
        return self.t[MARKERS_TYPE](markers=markers)

    def cdr(self, message, msgtype: str) -> bytes:
        return bytes(self.store.serialize_cdr(message, msgtype))


# --- the bridge ---------------------------------------------------------------------------------


@dataclass
class Ros2Publisher:
    """One rmw_zenoh-style publisher: data key, liveliness token, gid and its sequence counter."""

    topic: str
    msgtype: str
    key: str
    token: str
    gid: bytes
    sequence: int = 0


class Ros2Bridge:
    """Declares the node and its publishers on the bus and publishes plans, the map, TF (and with ``camera`` the
    left image and its CameraInfo) in rmw_zenoh layout; with ``bag``, also (or, ``zenoh=False``, only) into a
    rosbag2 (mopp/ros2_bag.py)."""

    def __init__(self, bus: Bus, *, domain: int = 0, prefix: str = "mopp", node: str = "mopp_bridge",
                 namespace: str = "/", path_topics: int = 8, map_every_s: float = 5.0, poll_s: float = 1.0,
                 standing_plans: list[dict[str, object]] | None = None, keyspace: KeySpace | None = None,
                 sim_time: bool = False, camera: bool = False, image_every: int = 1, zenoh: bool = True,
                 bag=None) -> None:
        self.bus = bus
        self.client = PlannerClient(bus, keyspace)
        self.messages = Messages(bag.store if bag is not None else None)
        self.domain, self.prefix, self.node, self.namespace = domain, prefix.strip("/"), node, namespace
        self.map_every_s, self.poll_s = map_every_s, poll_s
        self.standing_plans = standing_plans or []
        self.sim_time, self.camera, self.zenoh, self.bag = sim_time, camera, zenoh, bag
        self.image_every = max(1, int(image_every))  # raw mono8: 467 kB a KITTI frame, 4.7 MB/s at 10 Hz
        self.zid = str(bus.session.info.zid())
        self.node_id = 0
        self.graph: dict | None = None
        self.version: int | None = None
        self.last_map = time.monotonic()
        self.counts = {"paths": 0, "maps": 0, "plans": 0, "tf": 0, "images": 0}
        self.publishers: dict[str, Ros2Publisher] = {}
        self._zenoh_publishers: dict[str, object] = {}
        self.latest: dict[str, tuple[object, int]] = {}  # topic -> (last message, stamp), for later subscribers
        self.tokens: dict[str, object] = {}  # topic -> its publisher's liveliness token while advertised
        self.resent = 0  # messages re-sent to new subscribers
        self.rejected = 0  # bus messages that did not decode
        self.data_ns = 0  # the data's time now: the latest keyframe's or frame's stamp
        self.live_pose = False  # a keyframe arrived live (else TF comes from the map's last keyframe)
        self.calibration: Calibration | None = None
        self.map_topic = f"/{self.prefix}/map"
        self.path_topics = [f"/{self.prefix}/plan/path{i}" for i in range(path_topics)]
        self.image_topic = f"/{self.prefix}/camera/left/image_raw"
        self.info_topic = f"/{self.prefix}/camera/left/camera_info"
        self.topics = {self.map_topic: MARKERS_TYPE, **dict.fromkeys(self.path_topics, PATH_TYPE),
                       TF_TOPIC: TF_TYPE, TF_STATIC_TOPIC: TF_TYPE}
        if sim_time:
            self.topics[CLOCK_TOPIC] = CLOCK_TYPE
        if camera:
            self.topics.update({self.image_topic: IMAGE_TYPE, self.info_topic: CAMERA_INFO_TYPE})

    def declare(self) -> None:
        """The node's token, then one publisher (token + Zenoh publisher) per topic."""
        self.bus.declare_alive(node_token(self.domain, self.zid, self.node_id, self.namespace, self.node))
        for entity_id, (topic, msgtype) in enumerate(self.topics.items(), start=1):
            type_hash = self.messages.store.hash_rihs01(msgtype)
            qos = TRANSIENT_LOCAL_QOS if topic == TF_STATIC_TOPIC else DEFAULT_QOS
            token = publisher_token(self.domain, self.zid, self.node_id, entity_id, self.namespace, self.node,
                                    topic, msgtype, type_hash, qos)
            publisher = Ros2Publisher(topic, msgtype, topic_key(self.domain, topic, msgtype, type_hash), token,
                                      gid_of(token))
            self.publishers[topic] = publisher
            self._zenoh_publishers[topic] = self.bus.publisher(publisher.key)
            if topic not in self.path_topics:  # path topics are advertised while a plan fills them
                self.tokens[topic] = self.bus.declare_alive(token)

    def advertise_paths(self, count: int) -> None:
        """Advertise the first ``count`` path topics only: a topic the current plan leaves empty disappears from
        ``ros2 topic list`` (and its old path from late joiners) until a plan fills it again."""
        for index, topic in enumerate(self.path_topics):
            if topic not in self.publishers:
                continue
            if index < count and topic not in self.tokens:
                self.tokens[topic] = self.bus.declare_alive(self.publishers[topic].token)
            elif index >= count and topic in self.tokens:
                self.tokens.pop(topic).undeclare()
                self.latest.pop(topic, None)

    def publish(self, topic: str, message, stamp_ns: int | None = None) -> None:
        """``message`` on ``topic``: to rmw_zenoh subscribers and/or the bag (its log time: ``stamp_ns``, the
        data's time)."""
        stamp = self.data_ns if stamp_ns is None else stamp_ns
        self.latest[topic] = (message, stamp)
        msgtype = self.topics[topic]
        cdr = self.messages.cdr(message, msgtype)
        if self.bag is not None:
            self.bag.write(topic, msgtype, cdr, stamp)
        publisher = self.publishers.get(topic)
        if publisher is not None:
            publisher.sequence += 1
            # The attachment's timestamp is rmw_zenoh's source timestamp (when it was sent): the wall clock.
            self._zenoh_publishers[topic].put(cdr, attachment=attachment(publisher.sequence, time.time_ns(),
                                                                         publisher.gid))

    def publish_map(self) -> None:
        if self.graph is not None:
            self.publish(self.map_topic, self.messages.map_markers(self.graph, self.data_ns))
            self.counts["maps"] += 1

    def publish_plan(self, plan: dict, graph: dict | None = None) -> None:
        """Each path of ``plan`` on its topic; ``graph`` (the caller's map) is used until this bridge has its own."""
        if self.graph is None and graph is not None:
            self.graph = graph
        paths = plan.get("paths", [])
        if len(paths) > len(self.path_topics):
            log.info("plan %s->%s has %d paths; the first %d are published (--path-topics)", plan.get("start"),
                     plan.get("goal"), len(paths), len(self.path_topics))
        self.advertise_paths(len(paths))
        for topic, path in zip(self.path_topics, paths):
            self.publish(topic, self.messages.path(path["nodes"], self.graph or {}, self.data_ns))
            self.counts["paths"] += 1
        self.counts["plans"] += 1

    # --- TF and the data's time ---------------------------------------------------------------

    def advance(self, seconds: float) -> None:
        """The data's time moved on (a keyframe or frame): with ``--sim-time`` also on /clock. The static
        transforms go out at the first data time (a bag's start is its first message's stamp)."""
        ns = stamp_ns(seconds)
        moved = ns > self.data_ns
        self.data_ns = max(ns, self.data_ns)
        if TF_STATIC_TOPIC not in self.latest:
            self.publish_static_tf()
        if moved and self.sim_time:
            self.publish(CLOCK_TOPIC, self.messages.clock(ns), ns)

    def publish_static_tf(self) -> None:
        """``map -> odom`` (identity) and ``base_link -> camera`` (the mount), on /tf_static."""
        height = self.calibration.camera_height if self.calibration is not None else None
        m, ns = self.messages, self.data_ns
        identity = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        self.publish(TF_STATIC_TOPIC, m.tf([m.transform(MAP_FRAME, ODOM_FRAME, *identity, ns),
                                            m.transform(BASE_FRAME, CAMERA_FRAME, *camera_in_base(height), ns)]), ns)

    def publish_pose(self, pose12, seconds: float) -> None:
        """``odom -> base_link`` at SLAM's pose ``pose12``, stamped with the keyframe's time."""
        self.advance(seconds)
        height = self.calibration.camera_height if self.calibration is not None else None
        ns = stamp_ns(seconds)
        self.publish(TF_TOPIC, self.messages.tf([self.messages.transform(ODOM_FRAME, BASE_FRAME,
                                                                         *base_link_in_map(pose12, height), ns)]), ns)
        self.counts["tf"] += 1

    def on_keyframe(self, keyframe: KeyframeEvent) -> None:
        self.live_pose = True
        self.publish_pose(keyframe.pose, keyframe.timestamp)

    def on_calibration(self, calibration: Calibration) -> None:
        changed = self.calibration is None or calibration.camera_height != self.calibration.camera_height
        self.calibration = calibration
        if changed and TF_STATIC_TOPIC in self.latest:  # the mount moved: send it again
            self.publish_static_tf()

    def on_frame(self, frame: StereoFrame) -> None:
        """The left image (mono8) and, once the calibration is known, its CameraInfo, at the frame's time."""
        self.advance(frame.timestamp)
        if frame.index % self.image_every:
            return
        ns = stamp_ns(frame.timestamp)
        self.publish(self.image_topic, self.messages.image(frame, ns), ns)
        if self.calibration is not None:
            self.publish(self.info_topic, self.messages.camera_info(self.calibration, ns), ns)
        self.counts["images"] += 1

    # --- the bus ------------------------------------------------------------------------------

    def on_graph(self, reply: GraphReply) -> None:
        self.graph, self.version = reply.body, reply.version
        nodes = [n for n in self.graph.get("nodes", []) if len(n.get("pose", [])) == 12]
        if nodes:
            latest = max(nodes, key=lambda n: float(n.get("timestamp") or 0.0))
            if self.live_pose:
                self.advance(float(latest.get("timestamp") or 0.0))
            else:  # started after the drive (or between keyframes): the vehicle at the map's last keyframe
                self.publish_pose(nodes[-1]["pose"], float(nodes[-1].get("timestamp") or 0.0))
                self.advance(float(latest.get("timestamp") or 0.0))
        self.publish_map()
        self.last_map = time.monotonic()

    def on_standing_plan(self, reply: PlanReply, _request: object) -> None:
        """The answer comes back as the planner's announcement: nothing to do here (it would be sent twice)."""

    async def on_announced(self, announcement: PlanAnnouncement) -> None:
        """A plan the planner answered, whoever asked: on the path topics, drawn on the map it was planned on."""
        if self.graph is None or (announcement.reply.graph_version or 0) > (self.version or 0):
            # The map only: the poll loop asks the standing plans at its next poll, once.
            graph = await self.client.changed_graph(self.version)
            if graph is not None:
                self.on_graph(graph)
        self.publish_plan(announcement.reply.to_json())

    def after_poll(self, changed: bool) -> None:
        """A volatile topic gives a late subscriber nothing: resend the map every ``map_every_s``."""
        if not changed and time.monotonic() - self.last_map >= self.map_every_s:
            self.publish_map()
            self.last_map = time.monotonic()

    async def refresh(self) -> bool:
        """One poll of the map (mopp/client.py): on a new version, the map and the standing plans."""
        before = self.version
        await self.client.refresh(before, on_graph=self.on_graph, standing=self.standing_plans,
                                  on_plan=self.on_standing_plan)
        return self.version != before

    def on_subscription(self, token: str) -> bool:
        """A new ROS 2 subscription (its liveliness token): re-send the last message of its topic, which is what
        a transient-local publisher gives it. Our topics are volatile (rmw_zenoh's default), so without this an
        RViz started after the map settled would get paths only when the next plan is answered."""
        topic = subscription_topic(token, self.domain)
        if topic not in self.publishers or topic not in self.latest:
            return False
        self.publish(topic, *self.latest[topic])
        self.resent += 1
        return True

    async def serve_late_joiners(self, stop: asyncio.Event) -> None:
        inbox = self.bus.watch_alive(f"{ADMIN_SPACE}/{int(self.domain)}/**")
        async for change in inbox:
            if stop.is_set():
                break
            if change.is_put:
                self.on_subscription(change.key)

    async def _pump(self, key: str, cls, handler, maxsize: int = 0) -> None:
        def rejected() -> None:
            self.rejected += 1

        await pump(self.bus, key, cls, handler, maxsize, rejected, log)

    def inputs(self) -> list[tuple[str, type, Callable, int]]:
        """What the bridge listens to: (key, message class, handler, inbox size; 0: unbounded)."""
        keys = self.client.keys
        listened: list[tuple[str, type, Callable, int]] = [
            (keys.planner_plans, PlanAnnouncement, self.on_announced, 0),
            (keys.slam_keyframe, KeyframeEvent, self.on_keyframe, 0),
            (keys.camera_calibration, Calibration, self.on_calibration, 0)]
        if self.camera:
            listened.append((keys.camera_stereo, StereoFrame, self.on_frame, 8))
        return listened

    async def fetch_calibration(self) -> None:
        """The source answers its calibration as a queryable: a bridge started mid-run gets it at once."""
        with contextlib.suppress(Exception):
            for reply in await self.bus.get(self.client.keys.camera_calibration, timeout=2.0):
                if reply.ok:
                    self.on_calibration(decode(Calibration, reply.payload))
                    return

    async def run(self, stop: asyncio.Event) -> None:
        self.last_map = time.monotonic()
        # Subscribed before the first poll, so the answers to the standing plans it asks are not missed.
        tasks = [asyncio.ensure_future(self._pump(key, cls, handler, size))
                 for key, cls, handler, size in self.inputs()]
        if self.zenoh:
            tasks.append(asyncio.ensure_future(self.serve_late_joiners(stop)))
        await asyncio.sleep(0.1)
        await self.fetch_calibration()
        try:
            await self.client.watch(stop, on_graph=self.on_graph, standing=self.standing_plans,
                                    on_plan=self.on_standing_plan, after_poll=self.after_poll, poll_s=self.poll_s)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


# ROS 2 names (design.ros2.org "Topic and Service name mapping"): tokens of ASCII letters, digits and
# underscores that do not start with a digit, joined by single slashes.
_NAME_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
MAX_PATH_TOPICS = 64
PERIOD_RANGE_S = (0.01, 3600.0)  # --poll and --map-every: faster floods the bus, slower is never


def _is_ros_name(text: str) -> bool:
    tokens = text.strip("/").split("/")
    return bool(text.strip("/")) and len(text) <= 200 and all(_NAME_TOKEN.fullmatch(t) for t in tokens)


def _shown(text: str) -> str:
    return repr(text if len(text) <= 40 else text[:40] + "...")


def check_options(domain: int, prefix: str) -> None:
    """ValueError with a clear message for a domain id or topic prefix ROS 2 would not take."""
    if not 0 <= domain <= 232:
        raise ValueError(f"the ROS domain id must be in 0..232, got {domain}")
    if "//" in prefix or not _is_ros_name(prefix):
        raise ValueError(f"the topic prefix must be plain, such as mopp or robot1/mopp (ASCII letters, digits "
                         f"and _, no token starting with a digit), got {_shown(prefix)}")


def check_node_options(node: str, namespace: str, path_topics: int, map_every_s: float, poll_s: float) -> None:
    """ValueError with a clear message for ``mopp ros2`` options ROS 2 (or the bridge) would not take."""
    if not _NAME_TOKEN.fullmatch(node) or len(node) > 200:
        raise ValueError(f"the node name must be ASCII letters, digits and _, not starting with a digit, "
                         f"got {_shown(node)}")
    if namespace != "/" and (not namespace.startswith("/") or namespace.endswith("/") or "//" in namespace
                             or not _is_ros_name(namespace)):
        raise ValueError(f"the namespace must be / or /name[/name...], got {_shown(namespace)}")
    if not 1 <= path_topics <= MAX_PATH_TOPICS:
        raise ValueError(f"--path-topics must be in 1..{MAX_PATH_TOPICS}, got {path_topics}")
    low, high = PERIOD_RANGE_S
    for name, value in (("--map-every", map_every_s), ("--poll", poll_s)):
        if not low <= value <= high:  # NaN fails this too
            raise ValueError(f"{name} must be {low:g}..{high:g} seconds, got {value!r}")


def bridge_from_args(bus: Bus, args: argparse.Namespace) -> Ros2Bridge | None:
    """The in-process bridge asked for with ``--ros2`` (declared), or None; ValueError on bad options."""
    if not getattr(args, "ros2", False):
        return None
    try:
        import rosbags  # noqa: F401 - the optional extra
    except ImportError:
        raise ValueError("--ros2 needs rosbags: pip install -e '.[ros2]'") from None
    check_options(args.ros2_domain, args.ros2_prefix)
    bridge = Ros2Bridge(bus, domain=args.ros2_domain, prefix=args.ros2_prefix, keyspace=keyspace_from_args(args))
    bridge.declare()
    return bridge


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        import rosbags  # noqa: F401 - checked here so the error is one line
    except ImportError:
        print("mopp ros2: rosbags is not installed; pip install -e '.[ros2]'", file=sys.stderr)
        return 2
    try:
        standing = parse_standing(args.plan)
        check_options(args.domain, args.prefix)
        check_node_options(args.node, args.node_namespace, args.path_topics, args.map_every, args.poll)
        if args.image_every < 1:
            raise ValueError(f"--image-every must be 1 or more, got {args.image_every}")
    except ValueError as exc:
        print(f"mopp ros2: {exc}", file=sys.stderr)
        return 2
    setup_logging("ros2")
    return run_async(_main(args, standing))


async def _main(args: argparse.Namespace, standing: list[dict[str, object]]) -> int:
    stop = stop_on_signals()
    bus = await open_tool_bus("mopp ros2", bus_config_from_args(args))
    if bus is None:
        return 1
    try:
        bridge = Ros2Bridge(bus, domain=args.domain, prefix=args.prefix, node=args.node,
                            namespace=args.node_namespace, path_topics=args.path_topics, map_every_s=args.map_every,
                            poll_s=args.poll, standing_plans=standing, keyspace=keyspace_from_args(args),
                            sim_time=args.sim_time, camera=args.camera, image_every=args.image_every)
        bridge.declare()
        print(f"ROS 2 node {args.node_namespace.rstrip('/')}/{args.node} (domain {args.domain}) publishing "
              f"{bridge.map_topic}, {len(bridge.path_topics)} path topics, /tf and /tf_static"
              f"{', /clock' if args.sim_time else ''}{', the camera' if args.camera else ''}; Ctrl-C stops", flush=True)
        await bridge.run(stop)
    finally:
        bus.close()
    return 0
