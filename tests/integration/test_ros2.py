"""``mopp ros2`` on a real router and planner: what a ROS 2 node on rmw_zenoh would receive, byte by byte."""

from __future__ import annotations

import struct
import subprocess
import sys
import time

import pytest
import zenoh

from tests.integration.webstack import plan_of, wait_for_line

pytest.importorskip("rosbags", reason="rosbags is the optional extra '.[ros2]'")
pytestmark = pytest.mark.integration


def test_bridge_publishes_paths_and_map_in_the_rmw_zenoh_layout(map_stack) -> None:
    from mopp.ros2 import MARKERS_TYPE, PATH_TYPE, Messages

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
                                    "--connect", map_stack.endpoint], stdout=subprocess.PIPE,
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
    assert {k for k, _, _ in samples} == set(expected_paths) | {map_key}

    graph = map_stack.get("mopp/graph")[0].json()
    sequences: dict[str, list[int]] = {}
    for key, payload, attachment in samples:
        assert attachment is not None and len(attachment) == 33
        sequence, stamp_ns, gid_length = struct.unpack_from("<qqB", attachment)
        assert gid_length == 16 and abs(stamp_ns - time.time_ns()) < 120e9
        sequences.setdefault(key, []).append(sequence)
        if key == map_key:
            markers = store.deserialize_cdr(payload, MARKERS_TYPE).markers
            assert sum(len(m.points) // 2 for m in markers if m.ns.startswith("edges/")) == len(graph["edges"])
        else:
            path = store.deserialize_cdr(payload, PATH_TYPE)
            assert len(path.poses) == len(expected_paths[key]["nodes"])
    assert all(s == list(range(1, len(s) + 1)) for s in sequences.values()), sequences

    node_tokens = [t for t in tokens if "/NN/" in t]
    publishers = [t for t in tokens if "/MP/" in t]
    assert len(node_tokens) == 1 and node_tokens[0].endswith("/NN/%/%/mopp_bridge")
    assert len(publishers) == 1 + len(expected_paths)  # the map and the path topics the plan fills (of 8)
    assert f"/%robot1%mopp%map/visualization_msgs::msg::dds_::MarkerArray_/{map_hash}/::,10:,:,:,," in \
        next(t for t in publishers if "MarkerArray" in t)
    zid = node_tokens[0].split("/")[2]
    assert all(t.split("/")[2] == zid and t.split("/")[3] == "0" for t in publishers)


def test_every_plan_the_web_page_answers_reaches_ros2(map_stack) -> None:
    """``mopp web --ros2``: the plans users ask on the page are published as nav_msgs/Path."""
    import json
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
