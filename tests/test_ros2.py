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


def test_tf_chain_puts_the_camera_where_slam_says_it_is() -> None:
    """odom -> base_link (from SLAM's pose) composed with base_link -> camera (the mount) is the camera pose in
    map (mopp/frames.py pose_to_map), for a turned, raised camera with and without a known height."""
    from scipy.spatial.transform import Rotation

    from mopp.frames import pose_to_map
    from mopp.ros2_frames import base_link_in_map, camera_in_base

    turn = Rotation.from_euler("xyz", [4.0, 35.0, -2.0], degrees=True).as_matrix()
    pose = np.c_[turn, [3.0, -1.2, 40.0]].reshape(-1)
    camera_position, camera_quaternion = pose_to_map(pose)
    for height in (None, 1.65):
        base_t, base_q = base_link_in_map(pose, height)
        mount_t, mount_q = camera_in_base(height)
        base = Rotation.from_quat(base_q)
        assert np.allclose(base_t + base.apply(mount_t), camera_position)
        assert np.allclose((base * Rotation.from_quat(mount_q)).as_matrix(),
                           Rotation.from_quat(camera_quaternion).as_matrix())
    # base_link is z up: a camera turned about its down axis turns base_link about z only (a yaw).
    level = np.c_[Rotation.from_euler("y", 30, degrees=True).as_matrix(), [0.0, 0.0, 0.0]].reshape(-1)
    roll, pitch, yaw = Rotation.from_quat(base_link_in_map(level)[1]).as_euler("xyz", degrees=True)
    assert np.allclose([roll, pitch, yaw], [0.0, 0.0, -30.0])


def test_tf_image_camera_info_and_clock_decode_with_rosbags() -> None:
    from mopp.ros2 import CAMERA_INFO_TYPE, CLOCK_TYPE, IMAGE_TYPE, TF_TYPE
    from shared.messages import Calibration, StereoFrame

    messages = Messages()
    store = messages.store
    tf = messages.tf([messages.transform("odom", "base_link", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 2_500_000_000)])
    decoded = store.deserialize_cdr(messages.cdr(tf, TF_TYPE), TF_TYPE).transforms[0]
    assert (decoded.header.frame_id, decoded.child_frame_id, decoded.header.stamp.sec,
            decoded.header.stamp.nanosec) == ("odom", "base_link", 2, 500_000_000)
    assert store.deserialize_cdr(messages.cdr(messages.clock(7), CLOCK_TYPE), CLOCK_TYPE).clock.nanosec == 7
    pixels = bytes(range(24))
    frame = StereoFrame(sequence="00", index=3, timestamp=0.3, width=6, height=4, left=pixels, right=pixels)
    image = store.deserialize_cdr(messages.cdr(messages.image(frame, 300_000_000), IMAGE_TYPE), IMAGE_TYPE)
    assert (image.width, image.height, image.step, image.encoding, image.header.frame_id) == (6, 4, 6, "mono8",
                                                                                               "camera")
    assert bytes(image.data) == pixels
    calibration = Calibration(sequence="00", fx=700.0, fy=701.0, cx=600.0, cy=180.0, baseline=0.54, width=1241,
                              height=376, camera_height=1.65)
    info = store.deserialize_cdr(messages.cdr(messages.camera_info(calibration, 1), CAMERA_INFO_TYPE),
                                 CAMERA_INFO_TYPE)
    assert list(info.k) == [700.0, 0, 600.0, 0, 701.0, 180.0, 0, 0, 1] and list(info.d) == [0.0] * 5
    assert (info.p[0], info.p[3], info.p[5], info.width, info.height) == (700.0, 0.0, 701.0, 1241, 376)


def test_a_click_is_read_from_each_publish_topic_and_bad_ones_are_one_clear_line() -> None:
    from mopp.foxglove_clicks import ClickError, clicked, nearest_keyframe

    assert clicked("/initialpose", b'{"pose": {"pose": {"position": {"x": 1.5, "y": -2, "z": 0}}, "covariance": []}}') \
        == ("start", (1.5, -2.0))
    for topic, payload, reason in [("/clicked_point", b"\xff", "not JSON"), ("/clicked_point", b"[1]", "position"),
                                   ("/clicked_point", b'{"point": {"x": "1", "y": 2}}', "finite number"),
                                   ("/clicked_point", b'{"point": {"x": 1e999, "y": 2}}', "finite number"),
                                   ("/chatter", b"{}", "not a click topic")]:
        with pytest.raises(ClickError, match=reason):
            clicked(topic, payload)
    with pytest.raises(ClickError, match="no keyframes yet"):
        nearest_keyframe({"nodes": []}, (0.0, 0.0))
    # map frame (x forward = camera z, y left = -camera x): the point (4, -1) is keyframe 2 of GRAPH
    assert nearest_keyframe(GRAPH, (4.1, -1.0)) == (2, 0.1)


def test_record_ros2_refuses_an_existing_directory_in_one_line(tmp_path) -> None:
    """rosbags never overwrites a bag: said before any bus is opened (no router needed)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "mopp.cli", "record", "--ros2", str(tmp_path)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [f"mopp record: {tmp_path} exists already; a rosbag2 is written into "
                                                "a new directory"]
