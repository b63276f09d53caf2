"""A ROS 2 stereo camera driver as rmw_zenoh writes one, without ROS: for testing and measuring ``mopp ros2cam``.

Declares a node token and one publisher token per topic (shared/ros2_wire.py), and puts CDR payloads
(mopp/camera_bag.py builds the messages) with rmw_zenoh's attachment (sequence number, source time, gid)
on the rmw_zenoh data keys. There is no ROS 2 install here, so this stands where a real driver would; its
bytes follow rmw_zenoh_cpp's sources (docs/sources.md).
"""

from __future__ import annotations

import time

from shared import ros2_wire
from shared.bus import Bus

STEREO_TOPICS = {"left": "/stereo/left/image_raw", "right": "/stereo/right/image_raw",
                 "left_info": "/stereo/left/camera_info", "right_info": "/stereo/right/camera_info",
                 "gnss": "/gps/fix"}
STEREO_TYPES = {"left": "sensor_msgs/msg/Image", "right": "sensor_msgs/msg/Image",
                "left_info": "sensor_msgs/msg/CameraInfo", "right_info": "sensor_msgs/msg/CameraInfo",
                "gnss": "sensor_msgs/msg/NavSatFix"}


class Driver:
    """A node ``stereo_driver`` publishing ``topics`` (name -> topic) of ``types`` (name -> msgtype)."""

    def __init__(self, bus: Bus, topics: dict[str, str] | None = None, types: dict[str, str] | None = None,
                 domain: int = 0, node: str = "stereo_driver") -> None:
        self.bus, self.store = bus, ros2_wire.typestore()
        topics, types = topics or STEREO_TOPICS, types or STEREO_TYPES
        zid = str(bus.session.info.zid())
        bus.declare_alive(ros2_wire.node_token(domain, zid, 0, "/", node))
        self.publishers: dict[str, list] = {}
        for entity, (name, topic) in enumerate(topics.items(), start=1):
            msgtype = types[name]
            type_hash = self.store.hash_rihs01(msgtype)
            token = ros2_wire.publisher_token(domain, zid, 0, entity, "/", node, topic, msgtype, type_hash)
            bus.declare_alive(token)
            key = ros2_wire.topic_key(domain, topic, msgtype, type_hash)
            self.publishers[name] = [bus.publisher(key), msgtype, ros2_wire.gid_of(token), 0, key]

    def key(self, name: str) -> str:
        """The data key of topic ``name``."""
        return self.publishers[name][4]

    def put(self, name: str, message=None, raw: bytes | None = None) -> None:
        """Publish ``message`` (or ``raw`` bytes as they are) on topic ``name``, with its attachment."""
        entry = self.publishers[name]
        publisher, msgtype, gid, sequence, _ = entry
        entry[3] = sequence = sequence + 1
        payload = raw if raw is not None else bytes(self.store.serialize_cdr(message, msgtype))
        publisher.put(payload, attachment=ros2_wire.attachment(sequence, time.time_ns(), gid))


__all__ = ["STEREO_TOPICS", "STEREO_TYPES", "Driver"]
