"""The detector service reports per-frame timing in its stats: real router and detector processes, real frames.

Ten grey KITTI 06 stereo pairs (kitti-mini; skipped when ../shared is absent), cut to a centred 16:9 crop, go
to a running detector at 5 Hz with a calibration that carries the camera height; its ``mopp/stats/detector``
then holds the p50/p95 of the detect and stereo steps over those frames, the queue's depth, the frames
dropped, the network form the start-up probe chose and the band rule's band for that camera.
"""

from __future__ import annotations

import asyncio
import time

import cv2
import pytest

from services.detector.band import road_band
from shared import keys
from shared.messages import Calibration, StereoFrame
from tests.conftest import require_shared

pytestmark = [pytest.mark.integration, pytest.mark.slow]
FRAMES = 10
WIDTH = 658  # a 16:9 crop of the 1226x370 frames


def test_detector_stats_hold_per_frame_timing_queue_and_drops(make_stack, tmp_path):
    sequence = require_shared("data", "kitti-mini", "sequences", "06")
    lefts = sorted((sequence / "image_0").glob("*.png"))[:FRAMES]
    stack = make_stack(["router", "detector"], env={"MOPP_CACHE": str(tmp_path / "cache")})

    rows, cols = cv2.imread(str(lefts[0]), cv2.IMREAD_GRAYSCALE).shape
    x0, width = (cols - WIDTH) // 2, WIDTH

    async def send(bus) -> None:
        bus.put(keys.CAMERA_CALIBRATION, Calibration("06", 707.09, 707.09, 601.89 - x0, 183.11, 0.537, width, rows,
                                                     camera_height=1.65).encode())
        await asyncio.sleep(0.5)  # the calibration is a control message; let it land before the first frame
        for index, left in enumerate(lefts):
            right = sequence / "image_1" / left.name
            frame = StereoFrame.from_arrays("06", index, index / 10,
                                            cv2.imread(str(left), cv2.IMREAD_GRAYSCALE)[:, x0:x0 + width],
                                            cv2.imread(str(right), cv2.IMREAD_GRAYSCALE)[:, x0:x0 + width])
            bus.put(keys.CAMERA_STEREO, frame.encode())
            await asyncio.sleep(0.2)

    stack.call(send)
    deadline, stats = time.monotonic() + 30, {}
    while time.monotonic() < deadline:
        replies = [r for r in stack.get(keys.stats("detector"), timeout=2.0) if r.ok]
        stats = replies[0].json() if replies else {}
        if stats.get("frame_timing", {}).get("detect_ms", {}).get("n") == FRAMES:
            break
        time.sleep(0.3)
    timing = stats["frame_timing"]
    assert timing["detect_ms"]["n"] == timing["stereo_ms"]["n"] == FRAMES, stack.logs("detector")
    for step in ("detect_ms", "stereo_ms"):
        assert 0 < timing[step]["p50"] <= timing[step]["p95"] <= timing[step]["max"]
    assert timing["detect_ms"]["p50"] > timing["stereo_ms"]["p50"]  # the network dominates
    assert timing["frames_dropped"] == 0 and 0 <= timing["queue_max"] <= 20
    assert f"auto chose {stats['probe']['chosen']} (probe" in stats["network"]  # probed in the fresh cache
    assert stats["camera_height"] == 1.65
    assert stats["band"] == pytest.approx(road_band((rows, width), 183.11, 1.65, (256, 832)), abs=1e-4)
