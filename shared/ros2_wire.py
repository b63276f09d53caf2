"""The wire layout of ROS 2 over rmw_zenoh, for both directions (``mopp ros2`` publishes, the live camera
source ``services/ros2cam`` subscribes).

Target: rmw_zenoh_cpp 0.2+ on Zenoh 1.x (Jazzy, Kilted, Rolling), from its sources
(``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``: token and topic key layout, QoS string;
``attachment_helpers.cpp``: the per-sample attachment). There is no ROS 2 install here: the bytes are
checked against those sources and a public rmw_zenoh key (tests/test_ros2.py, tests/test_ros2_camera.py).

- data key ``<domain>/<topic without leading/trailing '/'>/<pkg>::msg::dds_::<Type>_/RIHS01_<sha256>``;
- payload: CDR, little endian, with its 4-byte encapsulation header (rosbags ``serialize_cdr``);
- attachment (without it rmw_zenoh drops the sample): Zenoh's serialisation of (int64 sequence number,
  int64 source timestamp in ns, 16-byte gid), 33 bytes;
- liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node>``
  ``[/<topic>/<type>/<hash>/<qos>]``, ``/`` inside a field written ``%``.

Type hashes (RIHS01, REP 2011) and CDR come from ``rosbags`` (optional extra ``.[ros2]``).
"""

from __future__ import annotations

import hashlib

ADMIN_SPACE = "@ros2_lv"
# Reliable, volatile, keep-last 10: written as rmw_zenoh writes the QoS of a default publisher/subscription
# (every field equal to the default is left empty).
DEFAULT_QOS = "::,10:,:,:,,"
# Reliable, transient-local (durability 1), keep-last 1: a latched topic such as /tf_static
# (``<reliability>:<durability>:<history>,<depth>:<deadline>:<lifespan>:<liveliness>``).
TRANSIENT_LOCAL_QOS = ":1:,1:,:,:,,"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
GID_BYTES = 16
ATTACHMENT_BYTES = 33  # int64 + int64 + (1-byte length + 16-byte gid)


def typestore():
    """rosbags' Jazzy type set (the type hashes used here are the same from Humble to Lyrical)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def dds_type_name(msgtype: str) -> str:
    """``nav_msgs/msg/Path`` -> ``nav_msgs::msg::dds_::Path_`` (the DDS-mangled name rmw_zenoh keys use).

    >>> dds_type_name("sensor_msgs/msg/Image")
    'sensor_msgs::msg::dds_::Image_'
    """
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A liveliness-token field: every ``/`` becomes ``%`` (so an empty namespace ``/`` is ``%``)."""
    return name.replace("/", "%")


def topic_key(domain: int, topic: str, msgtype: str, type_hash: str) -> str:
    return f"{int(domain)}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


def node_token(domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/") -> str:
    # A node's entity id is its node id.
    return (f"{ADMIN_SPACE}/{int(domain)}/{zid}/{node_id}/{node_id}/{NODE}/{mangle(enclave)}/{mangle(namespace)}/"
            f"{mangle(node)}")


def entity_token(kind: str, domain: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str,
                 topic: str, msgtype: str, type_hash: str, qos: str = DEFAULT_QOS, enclave: str = "/") -> str:
    """The token of a publisher (``MP``) or subscription (``MS``) of ``node``."""
    return (f"{ADMIN_SPACE}/{int(domain)}/{zid}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/{mangle(namespace)}/"
            f"{mangle(node)}/{mangle(topic)}/{dds_type_name(msgtype)}/{type_hash}/{qos}")


def publisher_token(domain: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str, topic: str,
                    msgtype: str, type_hash: str, qos: str = DEFAULT_QOS, enclave: str = "/") -> str:
    return entity_token(PUBLISHER, domain, zid, node_id, entity_id, namespace, node, topic, msgtype, type_hash,
                        qos, enclave)


def subscription_token(domain: int, zid: str, node_id: int, entity_id: int, namespace: str, node: str, topic: str,
                       msgtype: str, type_hash: str, qos: str = DEFAULT_QOS, enclave: str = "/") -> str:
    return entity_token(SUBSCRIPTION, domain, zid, node_id, entity_id, namespace, node, topic, msgtype, type_hash,
                        qos, enclave)


def attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment: Zenoh-serialised (int64, int64, 16 bytes), 33 bytes."""
    from zenoh.ext import Int64, z_serialize

    if len(gid) != GID_BYTES:
        raise ValueError(f"a gid has {GID_BYTES} bytes, got {len(gid)}")
    return z_serialize((Int64(sequence), Int64(timestamp_ns), bytes(gid))).to_bytes()


def parse_attachment(raw: bytes | None) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, gid) of an attachment; ValueError for anything else."""
    from zenoh import ZBytes
    from zenoh.ext import Int64, z_deserialize

    if raw is None or len(raw) != ATTACHMENT_BYTES:
        raise ValueError(f"an rmw_zenoh attachment has {ATTACHMENT_BYTES} bytes, got "
                         f"{'none' if raw is None else len(raw)}")
    try:
        sequence, stamp, gid = z_deserialize(tuple[Int64, Int64, bytes], ZBytes(raw))
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own kinds for malformed bytes
        raise ValueError(f"an rmw_zenoh attachment that does not parse ({exc})") from None
    if len(gid) != GID_BYTES:
        raise ValueError(f"an rmw_zenoh attachment's gid has {len(gid)} bytes, expected {GID_BYTES}")
    return int(sequence), int(stamp), bytes(gid)


def gid_of(token: str) -> bytes:
    """A stable 16-byte gid derived from an entity's liveliness token (rmw_zenoh hashes the token too)."""
    return hashlib.blake2b(token.encode(), digest_size=GID_BYTES).digest()


__all__ = ["ADMIN_SPACE", "DEFAULT_QOS", "TRANSIENT_LOCAL_QOS", "attachment", "dds_type_name", "entity_token",
           "gid_of", "mangle", "node_token", "parse_attachment", "publisher_token", "subscription_token", "topic_key",
           "typestore"]


def subscription_topic(token: str, domain: int) -> str | None:
    """The topic of an rmw_zenoh subscription's liveliness token in ``domain`` (None for any other token).

    >>> subscription_topic("@ros2_lv/0/ab/3/9/MS/%/%/rviz/%mopp%map/visualization_msgs::msg::dds_::MarkerArray_/"
    ...                    "RIHS01_x/::,10:,:,:,,", 0)
    '/mopp/map'
    >>> subscription_topic("@ros2_lv/0/ab/3/9/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/h/q", 0) is None
    True
    """
    fields = token.split("/")
    if len(fields) < 10 or fields[0] != ADMIN_SPACE or fields[1] != str(int(domain)) or fields[5] != "MS":
        return None
    return fields[9].replace("%", "/")
