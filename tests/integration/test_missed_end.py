"""SLAM down when the sequence ends: restarted, it still runs its final optimisation.

Real router and SLAM processes with a state directory, a real replay of the KITTI 06 mini clip (51 frames;
skipped when ../shared is absent). SLAM is killed with -9 the moment the last frame is on the bus, i.e.
before the end message can be handled (SLAM waits 0.5 s for stragglers before it optimises), then started
again. The replay keeps answering ``mopp/camera/end`` until SLAM reports the sequence finished.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import pytest

from shared import keys
from shared.messages import StereoFrame, decode
from tests.conftest import require_shared

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_slam_killed_at_the_end_of_the_sequence_finishes_it_after_its_restart(make_stack, endpoint, tmp_path):
    root = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    last = len(list((root / "sequences" / "06" / "image_0").glob("*.png"))) - 1
    stack = make_stack(["router", "slam"], env={"MOPP_STATE_DIR": str(tmp_path / "state")})
    slam = stack.child("slam")

    async def watch(bus) -> None:
        frames = bus.subscribe(keys.CAMERA_STEREO)
        await asyncio.sleep(0.5)  # the subscription reaches the router before the first frame
        replays.append(subprocess.Popen(
            [sys.executable, "-m", "services.replay", "--kitti", str(root), "--sequence", "06", "--rate", "2",
             "--wait-for", "slam", "--no-progress", "--connect", endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        async for sample in frames:
            if decode(StereoFrame, sample.payload).index == last:
                os.kill(slam.process.pid, signal.SIGKILL)
                return

    replays: list[subprocess.Popen] = []
    try:
        stack.call(lambda bus: asyncio.wait_for(watch(bus), 120))
        slam.process.wait(10)
        stack.supervisor.start_child(slam)
        counters: dict = {}
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not counters.get("sequences_finished"):
            replies = [r for r in stack.get(keys.stats("slam"), timeout=2.0) if r.ok]
            counters = replies[0].json()["counters"] if replies else {}
            time.sleep(0.5)
        assert counters.get("missed_ends_finished") == 1, stack.logs("slam")
        assert counters.get("sequences_finished") == 1
        assert counters.get("recovered_items", 0) > 0  # the restarted SLAM continued the stored map
        output, _ = replays[0].communicate(timeout=30)  # it stops answering the end once SLAM has finished
        assert replays[0].returncode == 0, output
    finally:
        for replay in replays:
            replay.kill()
