"""``mopp replay --source`` on a real router: an EuRoC folder (its frames at 752x480 and its IMU batches)
and the KITTI raw street (its OXTS packets as GNSS fixes, in time order with the frames)."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from shared import keys
from shared.messages import Calibration, EndOfSequence, GnssFix, ImuSamples, StereoFrame, decode
from tests.conftest import require_shared

pytestmark = pytest.mark.integration
# Frames are published with congestion control DROP (a slow reader never stalls the camera): at this
# machine's load a large frame is occasionally dropped between the replay and the test's subscriber, so
# the frames checked are the ones that arrived: in order, all but a few, and the end counts every one sent.
MAY_DROP = 2


def arrived_in_order(frames, count: int) -> list[int]:
    indices = [f.index for f in frames]
    assert indices == sorted(set(indices)) and set(indices) <= set(range(count))
    assert len(indices) >= count - MAY_DROP, f"only {len(indices)} of {count} frames arrived"
    return indices


def replay(source, endpoint: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "services.replay", "--source", str(source), "--wait-for", "", "--no-progress",
            "--connect", endpoint, *extra]


async def collect(bus, command: list[str]) -> tuple[int, str, dict[str, list]]:
    channels = {"frame": (keys.CAMERA_STEREO, StereoFrame), "imu": (keys.CAMERA_IMU, ImuSamples),
                "gnss": (keys.CAMERA_GNSS, GnssFix), "calibration": (keys.CAMERA_CALIBRATION, Calibration),
                "end": (keys.CAMERA_END, EndOfSequence)}
    queues = {name: bus.subscribe(key) for name, (key, _) in channels.items()}
    process = await asyncio.create_subprocess_exec(*command, stderr=subprocess.PIPE)
    _, err = await asyncio.wait_for(process.communicate(), 120)
    await asyncio.sleep(0.3)
    got: dict[str, list] = {}
    for name, queue in queues.items():
        got[name] = []
        while queue.pending():
            got[name].append(decode(channels[name][1], (await queue.get()).payload))
    return process.returncode, err.decode(), got


def test_replay_of_an_euroc_folder_sends_its_frames_and_imu(make_stack, endpoint) -> None:
    source = require_shared("data", "euroc-v101-mini")
    stack = make_stack(["router"])
    code, err, got = stack.call(lambda bus: collect(bus, replay(source, endpoint, "--rate", "0")))
    assert code == 0 and "Traceback" not in err, err
    [calibration] = got["calibration"]
    assert (calibration.width, calibration.height) == (752, 480) and calibration.baseline == pytest.approx(0.11, 0.02)
    arrived_in_order(got["frame"], 50)
    assert {(f.width, f.height) for f in got["frame"]} == {(752, 480)}
    samples = [t for batch in got["imu"] for t in batch.timestamps]
    assert len(samples) >= 490 and samples == sorted(samples)
    assert got["end"][0].frames == 50 and got["gnss"] == []


def test_replay_of_the_kitti_raw_street_sends_its_gnss_fixes(make_stack, endpoint) -> None:
    source = require_shared("data", "kitti-raw-0926", "sequences", "r0926")
    stack = make_stack(["router"])
    code, err, got = stack.call(lambda bus: collect(bus, replay(source, endpoint, "--rate", "0", "--end", "30",
                                                                 "--no-verify")))
    assert code == 0 and "Traceback" not in err, err
    arrived_in_order(got["frame"], 30)
    fixes = got["gnss"]
    assert fixes and all(f.sequence == "r0926" for f in fixes)
    assert [f.timestamp for f in fixes] == sorted(f.timestamp for f in fixes)
    from shared.sources.kitti import GNSS_MARGIN_S, KittiSource

    last_frame_time = float(KittiSource.open(source, 0, 30).timestamps[-1])
    assert fixes[-1].timestamp <= last_frame_time + GNSS_MARGIN_S  # only those of the frames' time span
    assert fixes[0].latitude == pytest.approx(49.0324, abs=1e-3)


def test_replay_of_a_ros2_bag_sends_its_frames_and_navsat_fixes(make_stack, endpoint, tmp_path) -> None:
    pytest.importorskip("rosbags", reason="rosbags is the optional extra '.[ros2]'")
    from mopp.camera_bag import write_bag
    from shared.sources.kitti import KittiSource

    kitti = KittiSource.open(require_shared("data", "kitti-raw-0926", "sequences", "r0926"), 0, 5)
    bag = write_bag(tmp_path / "drive", kitti, 5, raw=True, gnss=True)
    stack = make_stack(["router"])
    code, err, got = stack.call(lambda bus: collect(bus, replay(bag, endpoint, "--rate", "0")))
    assert code == 0 and "Traceback" not in err, err
    arrived_in_order(got["frame"], 5)
    assert got["calibration"][0].sequence == "drive" and got["calibration"][0].width == 1242
    assert [round(f.timestamp, 6) for f in got["gnss"]] == [round(float(t), 6) for t in kitti.timestamps]
    assert got["end"][0].frames == 5
