"""``mopp ros2cam`` against a ROS 2 camera driver built from the same rmw_zenoh layout, on a real router.

There is no ROS 2 install here (none on Debian 12 or PyPI): the driver below writes what an rmw_zenoh
publisher writes, checked against rmw_zenoh_cpp's sources (``liveliness_utils.cpp``: data key and
token layout; ``attachment_helpers.cpp``: sequence number, source time, gid), with rosbags' CDR and RIHS01
type hashes (tests/test_ros2.py checks a hash against a public rmw_zenoh key). The source must declare
itself like a ROS 2 node, pair the driver's left/right images, take its calibration from camera_info, and
pass the frames through unchanged; a corrupt message and an image of the wrong size are one line each
naming the topic, and the rest plays.
"""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from shared import keys
from shared.messages import Calibration, EndOfSequence, GnssFix, StereoFrame, decode
from shared.sources.kitti import KittiSource
from tests.conftest import require_shared

rosbags = pytest.importorskip("rosbags", reason="rosbags is the optional extra '.[ros2]'")

from mopp import camera_bag  # noqa: E402
from mopp.ros2_camera_driver import STEREO_TOPICS, Driver  # noqa: E402
from shared import ros2_wire  # noqa: E402 - after the skip

pytestmark = pytest.mark.integration

FRAMES = 8
BROKEN_LEFT = {3: "corrupt", 5: "wrong size"}  # frames whose left image is bad: those pairs cannot form
TOPICS = STEREO_TOPICS


async def drive(bus, source: KittiSource, process) -> dict:
    ts = camera_bag.store()
    frames, calibrations, ends, fixes = (bus.subscribe(k) for k in (keys.CAMERA_STEREO, keys.CAMERA_CALIBRATION,
                                                                      keys.CAMERA_END, keys.CAMERA_GNSS))
    driver = Driver(bus)
    deadline = time.monotonic() + 60
    while len([k for k in await bus.alive_keys(f"{ros2_wire.ADMIN_SPACE}/0/**", 1.0) if "/MS/" in k]) < 5:
        assert time.monotonic() < deadline and process.returncode is None, "the camera node did not appear"
        await asyncio.sleep(0.3)
    tokens = await bus.alive_keys(f"{ros2_wire.ADMIN_SPACE}/0/**", 1.0)
    for i in range(FRAMES):
        stamp = 1.7e9 + float(source.timestamps[i])
        left, right = source.read(i)
        for side, image in (("left", left), ("right", right)):
            info = camera_bag.camera_info_msg(ts, stamp, f"camera_{side}", source.calibration, side == "right")
            driver.put(f"{side}_info", info)
            if side == "left" and BROKEN_LEFT.get(i) == "corrupt":
                driver.put(side, raw=b"\x00\x01\x00\x00garbage")
                continue
            if side == "left" and BROKEN_LEFT.get(i) == "wrong size":
                image = image[:200, :600]
            driver.put(side, camera_bag.image_msg(ts, stamp, f"camera_{side}", image))
        driver.put("gnss", camera_bag.navsat_msg(ts, stamp, 49.0 + 1e-5 * i, 8.4, 112.0))
        await asyncio.sleep(0.1)
    end = await asyncio.wait_for(ends.get(), 30)
    got = {"tokens": tokens, "end": decode(EndOfSequence, end.payload), "frames": [], "calibration": [], "gnss": []}
    while fixes.pending():
        got["gnss"].append(decode(GnssFix, (await fixes.get()).payload))
    while frames.pending():
        got["frames"].append(decode(StereoFrame, (await frames.get()).payload))
    while calibrations.pending():
        got["calibration"].append(decode(Calibration, (await calibrations.get()).payload))
    got["keys"] = [driver.key(name) for name in TOPICS]
    return got


def test_the_live_ros2_camera_source_over_rmw_zenoh(make_stack, endpoint) -> None:
    source = KittiSource.open(require_shared("data", "kitti-raw-0926", "sequences", "r0926"), 0, FRAMES)
    stack = make_stack(["router"])
    expected = FRAMES - len(BROKEN_LEFT)  # the first images, there before both camera_infos, are kept for them
    process = subprocess.Popen([sys.executable, "-m", "services.ros2cam", "--connect", endpoint,
                                "--frames", str(FRAMES - len(BROKEN_LEFT)), "--idle-end", "3",
                                "--gnss-topic", TOPICS["gnss"]],
                               stderr=subprocess.PIPE, text=True)
    try:
        got = stack.call(lambda bus: drive(bus, source, process))
        _, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0 and "Traceback" not in err, err
    node = [t for t in got["tokens"] if t.endswith("/NN/%/%/mopp_camera")]
    assert len(node) == 1
    image_hash = camera_bag.store().hash_rihs01("sensor_msgs/msg/Image")
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", image_hash)
    subscriptions = {t.split("/")[9]: t for t in got["tokens"] if "/MS/" in t and "/mopp_camera/" in t}
    assert set(subscriptions) == {mangled.replace("/", "%") for mangled in TOPICS.values()}
    assert subscriptions["%stereo%left%image_raw"].endswith(
        f"/sensor_msgs::msg::dds_::Image_/{image_hash}/{ros2_wire.DEFAULT_QOS}")
    assert got["keys"][0] == f"0/stereo/left/image_raw/sensor_msgs::msg::dds_::Image_/{image_hash}"
    [calibration] = got["calibration"]
    assert (calibration.fx, calibration.width, calibration.height) == (source.calibration.fx, 1242, 375)
    assert calibration.baseline == pytest.approx(source.calibration.baseline, rel=1e-9)
    frames = got["frames"]
    stamps = [round(f.timestamp - 1.7e9, 4) for f in frames]
    good = [i for i in range(FRAMES) if i not in BROKEN_LEFT]
    assert stamps == [round(float(source.timestamps[i]), 4) for i in good][-len(frames):]
    assert len(frames) == expected and got["end"].frames == len(frames)
    for frame in frames:
        i = [round(float(t), 4) for t in source.timestamps].index(round(frame.timestamp - 1.7e9, 4))
        left, right = frame.images()
        want_left, want_right = source.read(i)
        assert np.array_equal(left, want_left) and np.array_equal(right, want_right)
    fixes = got["gnss"]
    assert len(fixes) >= FRAMES - 2 and all(f.sequence == "ros2" and f.accuracy == pytest.approx(0.3) for f in fixes)
    assert [round(f.timestamp - 1.7e9, 4) for f in fixes] == sorted(round(f.timestamp - 1.7e9, 4) for f in fixes)
    topic_lines = [line for line in err.splitlines() if "/stereo/left/image_raw:" in line]
    assert len(topic_lines) == 2, err
    assert any("corrupt message" in line for line in topic_lines)
    assert any("image 600x200 disagrees with its camera_info (1242x375)" in line for line in topic_lines)


@pytest.mark.parametrize("argv,message", [
    (["--left-topic", "/cam/image", "--right-topic", "/cam/image"], "--left-topic and --right-topic must differ"),
    (["--domain", "300"], "the ROS domain id must be in 0..232, got 300"),
    (["--left-info", "/cam/*"], "not a ROS 2 topic name: '/cam/*'"),
])
def test_bad_options_are_one_line_before_joining_the_bus(argv, message) -> None:
    result = subprocess.run([sys.executable, "-m", "services.ros2cam", *argv], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    [line] = [line for line in result.stderr.splitlines() if line.strip()]
    assert line == f"mopp ros2cam: {message}"


def test_mopp_up_runs_the_camera_as_a_service_with_its_topics(make_stack) -> None:
    import argparse

    from mopp.cli import ros2cam_args

    options = argparse.Namespace(left_topic="/robot/left/image_raw", right_topic="/robot/right/image_raw",
                                 compressed=False)
    stack = make_stack(["router", "ros2cam"], extra_args={"ros2cam": ros2cam_args(options, ["router", "ros2cam"])})

    async def tokens(bus):
        deadline = time.monotonic() + 30
        while True:
            found = [k for k in await bus.alive_keys(f"{ros2_wire.ADMIN_SPACE}/0/**", 1.0) if "/mopp_camera/" in k]
            if len(found) >= 4 or time.monotonic() > deadline:
                return found

    found = stack.call(tokens)
    assert {t.split("/")[9] for t in found} == {"%robot%left%image_raw", "%robot%right%image_raw",
                                                "%robot%left%camera_info", "%robot%right%camera_info"}
    [stats] = stack.get(keys.stats("ros2cam"))
    assert stats.json()["calibrated"] is False and stats.json()["frames"] == 0
