"""The walking skeleton end to end: real router, real service processes, real Zenoh."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mopp.testing import Stack, free_port
from shared import keys
from shared.messages import KeyframeEvent

pytestmark = pytest.mark.integration

ALL = ["router", "planner", "detector", "slam"]


@pytest.fixture(scope="module")
def full_stack(tmp_path_factory):
    """One router, planner, detector and SLAM for this module's tests (a start costs ~10-20 s here). The tests
    that use it leave it as they found it, except the last, which kills SLAM."""
    stack = Stack(ALL, f"tcp/127.0.0.1:{free_port()}", tmp_path_factory.mktemp("logs"))
    stack.start()
    try:
        yield stack
    finally:
        stack.stop()


def mopp(*args: str, endpoint: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    return subprocess.run([sys.executable, "-m", "mopp.cli", *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


def stats_of(stack, service: str) -> dict:
    stats = stack.stats(service)
    assert stats, f"{service} did not answer its stats"
    return stats


def test_all_services_come_up_and_status_lists_them(full_stack):
    stack = full_stack
    result = mopp("status", "--json", endpoint=stack.endpoint)
    assert result.returncode == 0, result.stderr
    status = json.loads(result.stdout)
    assert set(status["alive"]) == set(ALL)
    assert {"slam", "detector", "planner"} <= set(status["stats"])
    assert stack.child("planner").running()


def test_status_fails_clearly_without_a_router(endpoint):
    result = mopp("status", endpoint=endpoint, timeout=30)
    assert result.returncode == 1
    assert "cannot reach the router" in result.stderr


def test_plan_query_is_answered(make_stack, endpoint):
    make_stack(["router", "planner"])
    result = mopp("plan", "--start", "0", "--goal", "1", endpoint=endpoint)
    # An empty map cannot hold keyframe 0: the planner must say so, and the CLI must fail clearly.
    assert result.returncode == 1
    assert "planner refused the request" in result.stderr and "0" in result.stderr


def test_plan_without_planner_fails_clearly(make_stack, endpoint):
    make_stack(["router"])
    result = mopp("plan", "--start", "0", "--goal", "1", endpoint=endpoint)
    assert result.returncode == 1
    assert "no planner answered" in result.stderr


GARBAGE = [b"", b"\x00\xff garbage", b"\x93\x01\x02\x03", b"\xc1"]
# what each service subscribes to, among the keys flooded below
SUBSCRIBED = {
    "slam": [keys.CAMERA_STEREO, keys.CAMERA_CALIBRATION, keys.CAMERA_END],
    "detector": [keys.CAMERA_STEREO, keys.SLAM_KEYFRAME, keys.CAMERA_END, keys.CAMERA_CALIBRATION],
    "planner": [keys.SLAM_KEYFRAME, keys.SLAM_LOOP, keys.SLAM_POSES, keys.detector_edge(1, 2)],
}


@pytest.mark.slow  # over 10 s on the shared 2-core machine: out of the fast loop
def test_malformed_messages_are_rejected_logged_and_survived(full_stack):
    stack = full_stack
    wrong_version = KeyframeEvent(1, 10, 1.0, [0.0] * 12, None, None, 0.0).encode().replace(b"\xa1v\x01", b"\xa1v\x63")
    payloads = [*GARBAGE, wrong_version]
    flooded = sorted({key for key_list in SUBSCRIBED.values() for key in key_list})
    good = KeyframeEvent(7, 70, 7.0, [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0], None, None, 0.0)

    async def flood(bus):
        for key in flooded:
            for payload in payloads:
                bus.put(key, payload)
        await asyncio.sleep(0.5)
        bus.put(keys.SLAM_KEYFRAME, good.encode())  # a valid message after the garbage still counts
        await asyncio.sleep(0.5)

    stack.call(flood)
    for service, subscribed in SUBSCRIBED.items():
        counters = stats_of(stack, service)["counters"]
        # Frames go through a bounded drop-oldest inbox: a burst loses old frames, and says so.
        dropped = counters.get("frames_dropped_by_queue", 0)
        assert counters.get("rejected", 0) + dropped == len(payloads) * len(subscribed), (service, counters)
        for key in subscribed:
            seen = counters.get(f"rejected:{key}", 0) + (dropped if key == keys.CAMERA_STEREO else 0)
            assert seen == len(payloads), (service, key, counters)
        assert stack.child(service).running(), stack.logs(service)
    graph = stack.get(keys.GRAPH)[0].json()
    assert [n["id"] for n in graph["nodes"]] == [7]
    logs = stack.logs()
    assert "rejected message" in logs and "unsupported schema version 99" in logs


@pytest.mark.slow  # over 10 s on the shared 2-core machine: out of the fast loop
def test_killing_one_service_leaves_the_others_up(full_stack):  # last of the full_stack tests: it kills SLAM
    stack = full_stack
    slam = stack.child("slam").process
    slam.send_signal(signal.SIGKILL)
    slam.wait(10)
    time.sleep(0.5)
    alive = stack.call(lambda bus: bus.alive_keys(keys.ALIVE_PATTERN))
    assert {keys.service_of_alive_key(k) for k in alive} == {"router", "planner", "detector"}
    for name in ("planner", "detector"):
        assert stats_of(stack, name)["service"] == name


def test_mopp_up_supervises_the_replay_with_its_dataset(endpoint, tmp_path):
    """``mopp up --services ...,replay --kitti ...``: the replay is a service (liveliness, stats), replays its
    dataset once into the SLAM it waits for, and is not replayed again by the restarting supervisor."""
    from tests.conftest import require_shared

    root = require_shared("data", "kitti-mini")
    up = subprocess.Popen([sys.executable, "-m", "mopp.cli", "up", "--listen", endpoint, "--services",
                           "router,slam,replay", "--kitti", str(root), "--sequence", "06", "--rate", "2",
                           "--log-dir", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline, status = time.monotonic() + 120, {}
        while time.monotonic() < deadline:
            result = mopp("status", "--json", endpoint=endpoint, timeout=30)
            status = json.loads(result.stdout) if result.returncode == 0 else {}
            slam = status.get("stats", {}).get("slam", {}).get("counters", {})
            if slam.get("sequences_finished"):
                break
            time.sleep(1.0)
        assert set(status.get("alive", [])) == {"router", "slam", "replay"}, (status, up.poll())
        assert status["stats"]["replay"]["counters"]["frames_sent"] == 51
        slam = status["stats"]["slam"]["counters"]
        # frames are sent drop-when-congested (a busy machine may lose one on the way, as the fault test
        # knows); of those that arrived, SLAM's bounded queue may drop the oldest (counted), the rest are tracked
        assert slam["frames_tracked"] == slam["received:stereo_frame"], slam
        assert slam["received:stereo_frame"] + slam.get("frames_dropped_by_queue", 0) >= 45, slam
        assert slam["frames_tracked"] > 0 and slam["received:calibration"] == 1, slam
        time.sleep(2.0)
        replay_log = (tmp_path / "replay.log").read_text()
        assert replay_log.count("replay done") == 1, replay_log
    finally:
        up.send_signal(signal.SIGINT)
        output, _ = up.communicate(timeout=60)
    assert "all services up" in output and "exited with code" not in output, output
