"""The rmw_zenoh layout of ``mopp ros2``, checked against the format documented in rmw_zenoh's sources.

References (rmw_zenoh_cpp, Jazzy and later): ``liveliness_utils.cpp`` (token and topic key layout, QoS
string), ``attachment_helpers.cpp`` (sequence number, source timestamp, 16-byte gid), and the public key
``0/mopp/plan/path0/nav_msgs::msg::dds_::Path_/RIHS01_1957a5bb...334b`` seen from a real rmw_zenoh node.
"""

from __future__ import annotations

import re
import struct

import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags", reason="rosbags is the optional extra '.[ros2]'")

from mopp.ros2 import (  # noqa: E402 - after the skip
    MARKERS_TYPE,
    PATH_TYPE,
    Messages,
    attachment,
    dds_type_name,
    mangle,
    node_token,
    publisher_token,
    topic_key,
)

PATH_HASH = "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"
GRAPH = {"version": 3, "nodes": [{"id": i, "position": [0.5 * i, 0.0, 2.0 * i],
                                  "pose": [1, 0, 0, 0.5 * i, 0, 1, 0, 0, 0, 0, 1, 2.0 * i]} for i in range(6)],
         "edges": [{"a": i, "b": i + 1, "kind": "odometry"} for i in range(5)] + [{"a": 0, "b": 5, "kind": "loop"}],
         "vehicles": [{"id": 9, "class": "truck", "position": [3.0, 0.0, 4.0]}]}


def test_type_hashes_are_rihs01_sha256_and_match_the_public_key() -> None:
    store = Messages().store
    assert store.hash_rihs01(PATH_TYPE) == PATH_HASH
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", store.hash_rihs01(MARKERS_TYPE))
    from rosbags.typesys import Stores, get_typestore

    for distro in (Stores.ROS2_KILTED, Stores.ROS2_LYRICAL):  # the same hashes on later distros
        other = get_typestore(distro)
        assert other.hash_rihs01(PATH_TYPE) == PATH_HASH
        assert other.hash_rihs01(MARKERS_TYPE) == store.hash_rihs01(MARKERS_TYPE)


def test_data_key_layout() -> None:
    assert dds_type_name(PATH_TYPE) == "nav_msgs::msg::dds_::Path_"
    assert topic_key(0, "/mopp/plan/path0", PATH_TYPE, PATH_HASH) == \
        f"0/mopp/plan/path0/nav_msgs::msg::dds_::Path_/{PATH_HASH}"
    assert topic_key(42, "robot1/mopp/map/", MARKERS_TYPE, "RIHS01_x") == \
        "42/robot1/mopp/map/visualization_msgs::msg::dds_::MarkerArray_/RIHS01_x"


def test_attachment_is_two_int64_and_a_length_prefixed_16_byte_gid() -> None:
    gid = bytes(range(100, 116))
    raw = attachment(7, 1_765_000_000_123_456_789, gid)
    assert len(raw) == 33
    sequence, timestamp, length = struct.unpack_from("<qqB", raw)
    assert (sequence, timestamp, length, raw[17:]) == (7, 1_765_000_000_123_456_789, 16, gid)
    with pytest.raises(ValueError, match="16 bytes"):
        attachment(1, 1, b"short")


def parse_qos(text: str) -> list[list[str]]:
    """As rmw_zenoh's keyexpr_to_qos splits it: 6 ':' parts; history, deadline, lifespan 2 ',' parts, liveliness 3."""
    parts = text.split(":")
    assert len(parts) == 6, text
    shape = [p.split(",") for p in parts]
    assert [len(p) for p in shape] == [1, 1, 2, 2, 2, 3], text
    assert all(field == "" or field.isdigit() for p in shape for field in p), text
    return shape


def test_liveliness_tokens_follow_rmw_zenoh() -> None:
    node = node_token(0, "a1b2c3", 0, "/", "mopp_bridge")
    assert node == "@ros2_lv/0/a1b2c3/0/0/NN/%/%/mopp_bridge"
    pub = publisher_token(0, "a1b2c3", 0, 3, "/", "mopp_bridge", "/mopp/plan/path0", PATH_TYPE, PATH_HASH)
    fields = pub.split("/")
    assert len(fields) == 13 and "" not in fields  # AdminSpace .. TopicQoS, no empty field
    assert fields[:9] == ["@ros2_lv", "0", "a1b2c3", "0", "3", "MP", "%", "%", "mopp_bridge"]
    assert fields[9:12] == ["%mopp%plan%path0", "nav_msgs::msg::dds_::Path_", PATH_HASH]
    assert parse_qos(fields[12])[2] == ["", "10"]  # keep-last, depth 10
    assert mangle("/robot1/ns") == "%robot1%ns"
    assert node_token(3, "z", 1, "/robot1", "n").split("/")[7] == "%robot1"


def test_path_and_markers_decode_with_rosbags() -> None:
    messages = Messages()
    raw = messages.cdr(messages.path([0, 2, 5], GRAPH, 1_700_000_000_500_000_000), PATH_TYPE)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little endian, encapsulation options 0
    path = messages.store.deserialize_cdr(raw, PATH_TYPE)
    assert path.header.frame_id == "map" and path.header.stamp.sec == 1_700_000_000
    assert path.header.stamp.nanosec == 500_000_000
    # map frame: x forward (camera z), y left (-camera x), z up (-camera y).
    got = [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in path.poses]
    assert got == [(0.0, 0.0, 0.0), (4.0, -1.0, 0.0), (10.0, -2.5, 0.0)]
    q = path.poses[0].pose.orientation
    assert np.isclose(np.linalg.norm([q.x, q.y, q.z, q.w]), 1.0)

    raw = messages.cdr(messages.map_markers(GRAPH, 1_700_000_000_000_000_000), MARKERS_TYPE)
    markers = messages.store.deserialize_cdr(raw, MARKERS_TYPE).markers
    assert markers[0].action == 3  # DELETEALL
    lines = {m.ns: len(m.points) // 2 for m in markers if m.type == 5}
    assert lines == {"edges/loop": 1, "edges/odometry": 5}
    assert [len(m.points) for m in markers if m.ns == "keyframes"] == [6]
    truck = next(m for m in markers if m.ns == "vehicles/truck")
    assert truck.type == 1 and (truck.pose.position.x, truck.pose.position.y) == (4.0, -3.0)


def test_a_subscription_token_has_the_publisher_layout_with_ms() -> None:
    """liveliness_utils.cpp: the same fields for MP and MS; the type field is the DDS name, the QoS string
    the default subscription's."""
    from shared.ros2_wire import parse_attachment, subscription_token

    token = subscription_token(0, "aabb", 0, 3, "/", "mopp_camera", "/stereo/left/image_raw",
                               "sensor_msgs/msg/Image", "RIHS01_x")
    assert token == ("@ros2_lv/0/aabb/0/3/MS/%/%/mopp_camera/%stereo%left%image_raw/sensor_msgs::msg::dds_::Image_/"
                     "RIHS01_x/::,10:,:,:,,")
    gid = bytes(range(16))
    assert parse_attachment(attachment(9, 1_700_000_000_000_000_001, gid)) == (9, 1_700_000_000_000_000_001, gid)
    for bad in (None, b"", b"\x00" * 32, attachment(9, 1, gid)[:-1] + b"\x00\x00"):
        with pytest.raises(ValueError):
            parse_attachment(bad)
