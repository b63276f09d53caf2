"""``mopp ros2`` on a real router and planner: what a ROS 2 node on rmw_zenoh would receive, byte by byte."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time

import pytest
import zenoh

from tests.integration.webstack import plan_of, wait_for_line

pytest.importorskip("rosbags", reason="rosbags is the optional extra '.[ros2]'")
pytestmark = pytest.mark.integration


def test_bridge_publishes_paths_map_and_tf_in_the_rmw_zenoh_layout(map_stack) -> None:
    """Started after the drive with --sim-time: paths, map, TF and /clock, all stamped with the data's time."""
    from mopp.ros2 import CLOCK_TYPE, MARKERS_TYPE, PATH_TYPE, TF_TYPE, Messages

    store = Messages().store
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{map_stack.endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    samples = []
    with zenoh.open(conf) as session:
        # What an rmw_zenoh subscription of domain 7 declares: every topic of the domain.
        session.declare_subscriber("7/**", lambda s: samples.append(
            (str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment else None)))
        process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "ros2", "--domain", "7", "--prefix",
                                    "robot1/mopp", "--plan", "16:28", "--map-every", "0.5", "--poll", "0.3",
                                    "--sim-time", "--connect", map_stack.endpoint], stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
        try:
            wait_for_line(process, "ROS 2 node /mopp_bridge (domain 7)")
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and sum("MarkerArray" in k for k, _, _ in samples) < 2:
                time.sleep(0.1)
            tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/7/**", timeout=5) if r.ok]
        finally:
            process.terminate()
            process.wait(10)
            process.stdout.close()

    path_hash, map_hash = store.hash_rihs01(PATH_TYPE), store.hash_rihs01(MARKERS_TYPE)
    plan = plan_of(map_stack, 16, 28)
    expected_paths = {f"7/robot1/mopp/plan/path{i}/nav_msgs::msg::dds_::Path_/{path_hash}": p
                      for i, p in enumerate(plan["paths"][:8])}
    map_key = f"7/robot1/mopp/map/visualization_msgs::msg::dds_::MarkerArray_/{map_hash}"
    tf_hash, clock_hash = store.hash_rihs01(TF_TYPE), store.hash_rihs01(CLOCK_TYPE)
    tf_key, static_key = (f"7/{t}/tf2_msgs::msg::dds_::TFMessage_/{tf_hash}" for t in ("tf", "tf_static"))
    clock_key = f"7/clock/rosgraph_msgs::msg::dds_::Clock_/{clock_hash}"
    assert {k for k, _, _ in samples} == set(expected_paths) | {map_key, tf_key, static_key, clock_key}

    graph = map_stack.get("mopp/graph")[0].json()
    # The data's time: keyframe timestamps (0.1 s per frame of the test map), not the wall clock.
    node_ns = {n["id"]: round(n["timestamp"] * 1e9) for n in graph["nodes"]}
    last = graph["nodes"][-1]

    def ns(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    sequences: dict[str, list[int]] = {}
    transforms: dict[str, list] = {}
    for key, payload, attachment in samples:
        assert attachment is not None and len(attachment) == 33
        sequence, source_ns, gid_length = struct.unpack_from("<qqB", attachment)
        assert gid_length == 16 and abs(source_ns - time.time_ns()) < 120e9  # rmw's source time: when sent
        sequences.setdefault(key, []).append(sequence)
        if key == map_key:
            markers = store.deserialize_cdr(payload, MARKERS_TYPE).markers
            assert sum(len(m.points) // 2 for m in markers if m.ns.startswith("edges/")) == len(graph["edges"])
            assert {ns(m.header.stamp) for m in markers} == {max(node_ns.values())}
        elif key in (tf_key, static_key):
            transforms.setdefault(key, []).extend(store.deserialize_cdr(payload, TF_TYPE).transforms)
        elif key == clock_key:
            assert ns(store.deserialize_cdr(payload, CLOCK_TYPE).clock) == max(node_ns.values())
        else:
            path = store.deserialize_cdr(payload, PATH_TYPE)
            nodes = expected_paths[key]["nodes"]
            assert len(path.poses) == len(nodes)
            assert [ns(p.header.stamp) for p in path.poses] == [node_ns[n] for n in nodes]
    assert all(s == list(range(1, len(s) + 1)) for s in sequences.values()), sequences
    # TF: map -> odom -> base_link -> camera; odom -> base_link at the map's last keyframe (the bridge came
    # after the drive), at its time. The test map has no calibration: the camera sits at base_link, turned to
    # its optical axes (x right, y down, z forward).
    static = {(t.header.frame_id, t.child_frame_id): t for t in transforms[static_key]}
    assert set(static) == {("map", "odom"), ("base_link", "camera")}
    optical = static[("base_link", "camera")].transform.rotation
    assert [round(v, 6) for v in (optical.x, optical.y, optical.z, optical.w)] == [0.5, -0.5, 0.5, -0.5]
    moving = transforms[tf_key][-1]
    assert (moving.header.frame_id, moving.child_frame_id) == ("odom", "base_link")
    assert ns(moving.header.stamp) == node_ns[last["id"]]
    x, y, z = last["position"]
    assert [round(v, 6) for v in (moving.transform.translation.x, moving.transform.translation.y,
                                  moving.transform.translation.z)] == [round(v, 6) for v in (z, -x, -y)]

    node_tokens = [t for t in tokens if "/NN/" in t]
    publishers = [t for t in tokens if "/MP/" in t]
    assert len(node_tokens) == 1 and node_tokens[0].endswith("/NN/%/%/mopp_bridge")
    # the map, /tf, /tf_static, /clock and the path topics the plan fills (of 8)
    assert len(publishers) == 4 + len(expected_paths)
    assert next(t for t in publishers if "%tf_static/" in t).endswith("/:1:,1:,:,:,,")  # transient-local
    assert f"/%robot1%mopp%map/visualization_msgs::msg::dds_::MarkerArray_/{map_hash}/::,10:,:,:,," in \
        next(t for t in publishers if "MarkerArray" in t)
    zid = node_tokens[0].split("/")[2]
    assert all(t.split("/")[2] == zid and t.split("/")[3] == "0" for t in publishers)


def test_every_plan_the_web_page_answers_reaches_ros2(map_stack) -> None:
    """``mopp web --ros2``: the plans users ask on the page, and those any other client asks (a bare Zenoh
    query, as ``z_get`` or ``mopp plan`` sends it), are published as nav_msgs/Path: the planner announces each."""
    import urllib.request

    from mopp.ros2 import PATH_TYPE, Messages
    from tests.conftest import free_port

    store = Messages().store
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{map_stack.endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    samples = []
    port = free_port()
    with zenoh.open(conf) as session:
        session.declare_subscriber("9/mopp/plan/**", lambda s: samples.append((str(s.key_expr), s.payload.to_bytes())))
        process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "web", "--port", str(port), "--ros2",
                                    "--ros2-domain", "9", "--connect", map_stack.endpoint],
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            wait_for_line(process, "MOPP web page on")
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/plan?start=16&goal=28", timeout=30) as reply:
                plan = json.load(reply)
            wanted = min(len(plan["paths"]), 8)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and len(samples) < wanted:
                time.sleep(0.1)
        finally:
            process.terminate()
            process.wait(10)
            process.stdout.close()
    assert sorted(k.split("/")[3] for k, _ in samples) == sorted(f"path{i}" for i in range(wanted))
    by_topic = {k.split("/")[3]: store.deserialize_cdr(payload, PATH_TYPE) for k, payload in samples}
    assert [len(by_topic[f"path{i}"].poses) for i in range(wanted)] == [len(p["nodes"]) for p in plan["paths"][:8]]


def test_a_ros2_subscriber_that_comes_later_gets_the_map_and_the_paths_at_once(map_stack) -> None:
    """What transient-local durability gives a ROS 2 user: the bridge re-sends a topic's last message when a
    subscription's liveliness token appears. --map-every is an hour, so the periodic resend cannot help."""
    from mopp.ros2 import MARKERS_TYPE, PATH_TYPE, Messages

    store = Messages().store
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{map_stack.endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    path_hash, map_hash = store.hash_rihs01(PATH_TYPE), store.hash_rihs01(MARKERS_TYPE)
    arrived: dict[str, float] = {}
    paths = len(plan_of(map_stack, 16, 28)["paths"])
    assert 0 < paths < 40
    process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "ros2", "--domain", "9", "--plan", "16:28",
                                "--map-every", "3600", "--poll", "0.3", "--path-topics", "40",
                                "--connect", map_stack.endpoint],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_line(process, "ROS 2 node /mopp_bridge (domain 9)")
        with zenoh.open(conf) as session:
            published: list[str] = []
            session.declare_subscriber("9/**", lambda s: published.append(str(s.key_expr)))
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not any("Path_" in k for k in published):
                time.sleep(0.1)
            assert any("Path_" in k for k in published), "the standing plan was never published"
            time.sleep(2.0)  # the map and the plan have settled: nothing more is sent unless asked for
            advertised = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/9/**/MP/**", timeout=5)
                          if r.ok]
            topics = {"/mopp/map": ("visualization_msgs::msg::dds_::MarkerArray_", map_hash),
                      "/mopp/plan/path0": ("nav_msgs::msg::dds_::Path_", path_hash)}
            started = time.monotonic()
            for topic in topics:
                key = f"9{topic}/{topics[topic][0]}/{topics[topic][1]}"
                session.declare_subscriber(key, lambda s, t=topic: arrived.setdefault(t, time.monotonic() - started))
            # rmw_zenoh's subscription tokens (liveliness_utils.cpp), as an RViz node would declare them
            tokens = [session.liveliness().declare_token(
                f"@ros2_lv/9/{session.info.zid()}/5/{10 + i}/MS/%/%/rviz/{topic.replace('/', '%')}/{kind}/{type_hash}/"
                "::,10:,:,:,,") for i, (topic, (kind, type_hash)) in enumerate(topics.items())]
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and len(arrived) < len(topics):
                time.sleep(0.05)
            for token in tokens:
                token.undeclare()
    finally:
        process.terminate()
        process.wait(10)
        process.stdout.close()
    assert set(arrived) == {"/mopp/map", "/mopp/plan/path0"}, arrived
    assert max(arrived.values()) < 2.0, arrived
    # only the path topics the plan fills stay advertised (of the 40 declared at start), and the map's
    path_tokens = sorted(int(t.split("/")[9].rsplit("path", 1)[1]) for t in advertised if "%plan%path" in t)
    assert path_tokens == list(range(paths)) and sum("MarkerArray" in t for t in advertised) == 1


def test_record_ros2_writes_a_rosbag2_that_the_rosbags_reader_reads_back(map_stack, frames_root, tmp_path) -> None:
    """``mopp record --ros2 DIR`` through a replay: metadata.yaml and MCAP storage, every topic with its ROS 2
    type, counts that agree three ways (metadata, messages read, the command's summary), fields decoded, and
    every stamp the data's time (the frame's or keyframe's), which is also each message's log time."""
    from rosbags.rosbag2 import Reader

    from mopp.ros2 import Messages
    from shared import keys

    store = Messages().store
    bag = tmp_path / "bag"
    recorder = subprocess.Popen([sys.executable, "-m", "mopp.cli", "record", "--ros2", str(bag), "--until-end",
                                 "--settle", "1", "--plan", "16:28", "--connect", map_stack.endpoint],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{map_stack.endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        wait_for_line(recorder, "recording into")
        time.sleep(0.5)  # its subscriptions reach the router
        with zenoh.open(conf) as session:
            for event in map_stack.events:  # SLAM's keyframes, live (the planner has them: no map change)
                session.put(keys.SLAM_KEYFRAME, event.encode())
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
    summary = output.split(f"recorded the rosbag2 {bag}: ", 1)[1].splitlines()[0]
    printed = {topic: int(n) for topic, n in (item.rsplit(" ", 1) for item in summary.split(", "))}

    assert (bag / "metadata.yaml").is_file() and len(list(bag.glob("*.mcap"))) == 1
    # What ros2 bag's MCAP storage plugin expects, read by the independent mcap reader: profile ros2,
    # ros2msg schemas, CDR messages.
    mcap_reader = pytest.importorskip("mcap.reader", reason="the mcap reader is in the test extra")
    with next(bag.glob("*.mcap")).open("rb") as stream:
        reader = mcap_reader.make_reader(stream)
        header, mcap_summary = reader.get_header(), reader.get_summary()
    assert header.profile == "ros2"
    assert {s.encoding for s in mcap_summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in mcap_summary.channels.values()} == {"cdr"}
    frame_ns = [round(float(t) * 1e9) for t in (frames_root / "sequences" / "00" / "times.txt").read_text().split()]
    keyframe_ns = {round(e.timestamp * 1e9) for e in map_stack.events}
    plan = plan_of(map_stack, 16, 28)
    graph = map_stack.get("mopp/graph")[0].json()
    node_ns = {n["id"]: round(n["timestamp"] * 1e9) for n in graph["nodes"]}
    types = {"/mopp/camera/left/image_raw": "sensor_msgs/msg/Image",
             "/mopp/camera/left/camera_info": "sensor_msgs/msg/CameraInfo",
             "/mopp/map": "visualization_msgs/msg/MarkerArray",
             "/tf": "tf2_msgs/msg/TFMessage", "/tf_static": "tf2_msgs/msg/TFMessage",
             **{f"/mopp/plan/path{i}": "nav_msgs/msg/Path" for i in range(min(len(plan["paths"]), 8))}}

    def ns(stamp) -> int:
        return stamp.sec * 1_000_000_000 + stamp.nanosec

    with Reader(bag) as reader:
        assert "storage_identifier: mcap" in (bag / "metadata.yaml").read_text()
        assert {c.topic: c.msgtype for c in reader.connections} == types
        durability = {c.topic: c.ext.offered_qos_profiles[0].durability.name for c in reader.connections}
        assert durability["/tf_static"] == "TRANSIENT_LOCAL" and durability["/tf"] == "VOLATILE"
        metadata_counts = {c.topic: c.msgcount for c in reader.connections}
        messages: dict[str, list] = {}
        for connection, log_ns, raw in reader.messages():
            messages.setdefault(connection.topic, []).append((log_ns, store.deserialize_cdr(raw, connection.msgtype)))
    assert metadata_counts == {t: len(m) for t, m in messages.items()} == printed

    images = messages["/mopp/camera/left/image_raw"]
    assert images and all(ns(m.header.stamp) == log_ns for log_ns, m in images)
    assert {log_ns for log_ns, _ in images} <= set(frame_ns)  # frames may be skipped at --rate 0, not invented
    image = images[-1][1]
    assert (image.encoding, image.step, len(image.data)) == ("mono8", image.width, image.width * image.height)
    infos = messages["/mopp/camera/left/camera_info"]
    assert infos and {ns(m.header.stamp) for _, m in infos} <= set(frame_ns)
    info = infos[-1][1]
    assert (info.width, info.height) == (image.width, image.height) and info.k[0] > 0 and info.k[0] == info.p[0]

    tf = [(log_ns, t) for log_ns, m in messages["/tf"] for t in m.transforms]
    assert {(t.header.frame_id, t.child_frame_id) for _, t in tf} == {("odom", "base_link")}
    assert {ns(t.header.stamp) for _, t in tf} <= keyframe_ns | set(node_ns.values())
    assert all(ns(t.header.stamp) == log_ns for log_ns, t in tf) and len(tf) >= len(map_stack.events)
    static = [(t.header.frame_id, t.child_frame_id) for _, m in messages["/tf_static"] for t in m.transforms]
    assert set(static) == {("map", "odom"), ("base_link", "camera")}

    markers = messages["/mopp/map"][-1][1].markers
    assert sum(len(m.points) // 2 for m in markers if m.ns.startswith("edges/")) == len(graph["edges"])
    for i, path in enumerate(plan["paths"][:8]):
        poses = messages[f"/mopp/plan/path{i}"][-1][1].poses
        assert [ns(p.header.stamp) for p in poses] == [node_ns[n] for n in path["nodes"]]
    latest_data = max(frame_ns + list(node_ns.values()))
    assert max(log_ns for m in messages.values() for log_ns, _ in m) <= latest_data  # no wall clock anywhere


def test_a_standing_plan_waits_quietly_for_a_goal_that_does_not_exist_yet(map_stack) -> None:
    """``--plan 16:N`` before keyframe N exists: one log line, no refusal on the planner's error counter at the
    map changes meanwhile, and the paths as soon as N arrives. Last in this module: it extends the shared map."""
    from mopp.ros2 import PATH_TYPE, Messages
    from shared import keys
    from shared.messages import KeyframeEvent

    store = Messages().store
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{map_stack.endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    last = map_stack.events[-1]
    goal = last.id + 3

    def planner_errors(session) -> int:
        reply = session.get(keys.stats("planner"), timeout=5).recv().ok
        return json.loads(reply.payload.to_bytes())["counters"].get("plan_errors", 0)

    paths: list[bytes] = []
    with zenoh.open(conf) as session:
        errors_before = planner_errors(session)
        session.declare_subscriber("11/mopp/plan/**", lambda s: paths.append(s.payload.to_bytes()))
        process = subprocess.Popen([sys.executable, "-m", "mopp.cli", "ros2", "--domain", "11", "--plan",
                                    f"16:{goal}", "--poll", "0.2", "--connect", map_stack.endpoint],
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            wait_for_line(process, "ROS 2 node /mopp_bridge (domain 11)")
            version = map_stack.get("mopp/graph")[0].json()["version"]
            for step in range(1, 4):  # three map changes; the goal is the last keyframe of them
                pose = list(last.pose)
                pose[11] += 3.0 * step  # on along the world's z
                event = KeyframeEvent(id=last.id + step, frame_index=last.frame_index + 5 * step,
                                      timestamp=last.timestamp + 0.5 * step, pose=pose, prev_id=last.id + step - 1,
                                      prev_frame_index=last.frame_index + 5 * (step - 1), distance=3.0, sequence="00")
                session.put(keys.SLAM_KEYFRAME, event.encode())
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline and map_stack.get("mopp/graph")[0].json()["version"] == version:
                    time.sleep(0.1)
                version = map_stack.get("mopp/graph")[0].json()["version"]
                time.sleep(0.5)  # two polls of the bridge at this version
                assert step == 3 or not paths, (step, len(paths))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not paths:
                time.sleep(0.1)
            errors_after = planner_errors(session)
        finally:
            process.terminate()
            output = process.communicate(timeout=10)[0]
    assert output.count(f"waiting for keyframe {goal}") == 1, output
    assert "refused" not in output, output
    assert errors_after == errors_before == 0
    assert paths and store.deserialize_cdr(paths[0], PATH_TYPE).poses, output
