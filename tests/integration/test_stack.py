"""The walking skeleton end to end: real router, real service processes, real Zenoh."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from shared import keys
from shared.messages import KeyframeEvent

pytestmark = pytest.mark.integration

ALL = ["router", "planner", "detector", "slam"]


def mopp(*args: str, endpoint: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    return subprocess.run([sys.executable, "-m", "shared.cli", *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


def stats_of(stack, service: str) -> dict:
    (reply,) = stack.get(keys.stats(service))
    assert reply.ok, reply.text()
    return reply.json()


def test_all_services_come_up_and_status_lists_them(make_stack, endpoint):
    stack = make_stack(ALL)
    result = mopp("status", "--json", endpoint=endpoint)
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


def test_killing_one_service_leaves_the_others_up(make_stack, endpoint):
    stack = make_stack(ALL)
    slam = stack.child("slam").process
    slam.send_signal(signal.SIGKILL)
    slam.wait(10)
    time.sleep(0.5)
    alive = stack.call(lambda bus: bus.alive_keys(keys.ALIVE_PATTERN))
    assert {keys.service_of_alive_key(k) for k in alive} == {"router", "planner", "detector"}
    for name in ("planner", "detector"):
        assert stats_of(stack, name)["service"] == name


GARBAGE = [b"", b"\x00\xff garbage", b"\x93\x01\x02\x03", b"\xc1"]


def test_malformed_messages_are_rejected_logged_and_survived(make_stack):
    stack = make_stack(ALL)
    wrong_version = KeyframeEvent(1, 10, 1.0, [0.0] * 12, None, None, 0.0)
    wrong_version_bytes = wrong_version.encode().replace(b"\xa1v\x01", b"\xa1v\x63")
    subscribed = [keys.CAMERA_STEREO, keys.CAMERA_CALIBRATION, keys.SLAM_KEYFRAME, keys.SLAM_LOOP,
                  keys.SLAM_POSES, keys.detector_edge(1, 2)]

    async def flood(bus):
        for key in subscribed:
            for payload in [*GARBAGE, wrong_version_bytes]:
                bus.put(key, payload)
        await __import__("asyncio").sleep(1.0)

    stack.call(flood)
    total = 0
    for service in ("slam", "detector", "planner"):
        stats = stats_of(stack, service)
        total += stats["counters"].get("rejected", 0)
        assert stack.child(service).running(), stack.logs(service)
    # every service rejects what arrives on the keys it subscribes to; nobody accepts garbage
    assert total >= len(GARBAGE) + 1
    assert "rejected message" in stack.logs()
    assert "unsupported schema version" in stack.logs()
