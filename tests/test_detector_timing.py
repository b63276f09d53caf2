"""Per-frame timing of the detector (services/detector/timing.py) and the demo's summary lines for it."""

from __future__ import annotations

from mopp.demo import detector_timing_lines
from services.detector.timing import WINDOW, FrameTiming


def test_percentiles_over_the_frames_and_the_queue_depth():
    timing = FrameTiming()
    assert timing.report(0)["detect_ms"] == {"p50": None, "p95": None, "max": None, "n": 0}
    for i in range(1, 101):
        timing.add(i / 1000, i / 10000)
        timing.queued(i % 7)
    report = timing.report(3)
    assert report["detect_ms"] == {"p50": 50.5, "p95": 95.0, "max": 100.0, "n": 100}
    assert report["stereo_ms"]["p50"] in (5.0, 5.1)  # 5.05 ms, rounded to 0.1
    assert report["queue_now"] == 100 % 7 and report["queue_max"] == 6 and report["frames_dropped"] == 3


def test_the_window_keeps_the_latest_frames():
    timing = FrameTiming()
    for _ in range(WINDOW):
        timing.add(1.0, 0.0)
    for _ in range(WINDOW):
        timing.add(0.01, 0.0)
    assert timing.report(0)["detect_ms"]["max"] == 10.0  # the slow first frames have left the window


def test_the_demo_warns_only_when_frames_were_dropped():
    timing = FrameTiming()
    timing.add(0.025, 0.004)
    stats = {"network": "torch onnxruntime fp32, 256x832; auto chose onnxruntime (...)",
             "frame_timing": timing.report(0)}
    lines = detector_timing_lines(stats)
    assert len(lines) == 1 and "detect p50 25.0" in lines[0] and "frames dropped 0" in lines[0]
    assert "auto chose" not in lines[0]  # the form, not the probe's details
    stats["frame_timing"] = timing.report(61)
    lines = detector_timing_lines(stats)
    assert len(lines) == 2 and lines[1].startswith("WARNING: the detector dropped 61 frames")
    assert detector_timing_lines({}) == ["detector: no per-frame timing reported"]
