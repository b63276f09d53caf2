"""The detector's frame bookkeeping: edges close only when all their frames are known, in any order."""

from __future__ import annotations

from services.detector.counting import EdgeCounter
from services.detector.detect import Detection
from services.detector.pipeline import CountingPipeline


def car(x: float, score: float = 0.9) -> Detection:
    return Detection("car", score, (x, 150.0, x + 80.0, 200.0))


def drive(frames: int, car_frames: range) -> dict[int, list[Detection]]:
    """One car in view (moving slowly right) during ``car_frames``; nothing otherwise."""
    return {i: ([car(300 + 5 * i)] if i in car_frames else []) for i in range(frames)}


def pipeline() -> CountingPipeline:
    return CountingPipeline(EdgeCounter(classes=("car", "truck")))


def test_keyframes_before_the_frames_wait_for_them():
    p = pipeline()
    assert p.add_keyframe(None, 0, 0) == []
    assert p.add_keyframe(0, 1, 10) == []  # SLAM is ahead: no frame processed yet
    detections = drive(25, range(3, 9))
    out = []
    for i in range(10):
        out += p.add_frame(i, detections[i])
    assert out == [] and p.pending() == [(0, 1)]  # frame 10 (the keyframe's own) not known yet
    out += p.add_frame(10, detections[10])
    assert [(c.a, c.b, c.counts["car"]) for c in out] == [(0, 1, 1)]
    assert out[0].frames_processed == 11 and out[0].frames_skipped == 0


def test_keyframes_after_the_frames_close_at_once_and_the_car_counts_once():
    p = pipeline()
    detections = drive(30, range(8, 16))  # the car straddles the boundary at frame 10
    for i in range(30):
        p.add_frame(i, detections[i])
    p.add_keyframe(None, 0, 0)
    first = p.add_keyframe(0, 1, 10)
    second = p.add_keyframe(1, 2, 20)
    assert first[0].counts["car"] + second[0].counts["car"] == 1


def test_dropped_frames_are_skipped_and_reported():
    p = pipeline()
    p.add_keyframe(None, 0, 0)
    p.add_keyframe(0, 1, 9)
    for i in (0, 1, 2, 6, 7):  # 3, 4, 5 dropped by the queue
        assert p.add_frame(i, []) == []
    (count,) = p.add_frame(9, [])  # 8 dropped too; 9 closes the edge
    assert count.frames_processed == 6 and count.frames_skipped == 4


def test_end_of_sequence_closes_edges_whose_last_frames_were_lost():
    p = pipeline()
    p.add_keyframe(None, 0, 0)
    p.add_keyframe(0, 1, 5)
    for i in range(3):
        p.add_frame(i, [])
    assert p.pending() == [(0, 1)]
    (count,) = p.end_of_sequence(last_index=5)
    assert (count.a, count.b, count.frames_skipped) == (0, 1, 3)
    assert p.pending() == []


def test_duplicates_and_late_frames_never_count_twice():
    p = pipeline()
    p.add_keyframe(None, 0, 0)
    for i in range(6):
        p.add_frame(i, [car(300 + 5 * i)])
    assert p.add_frame(3, [car(315)]) == []  # a late duplicate
    assert p.out_of_order == 1
    (count,) = p.add_keyframe(0, 1, 5)
    assert p.add_keyframe(0, 1, 5) == []  # the same keyframe again: already closed
    assert count.counts["car"] == 1


def test_a_corrupt_frame_counts_as_skipped():
    p = pipeline()
    p.add_keyframe(None, 0, 0)
    p.add_keyframe(0, 1, 3)
    p.add_frame(0, [])
    p.add_frame(1, None)  # corrupt: no detections
    p.add_frame(2, [])
    (count,) = p.add_frame(3, [])
    assert (count.frames_processed, count.frames_skipped) == (3, 1)


def test_a_keyframe_announced_after_its_frames_were_counted_gets_an_explicit_zero():
    p = pipeline()
    p.add_keyframe(None, 0, 0)
    for i in range(12):
        p.add_frame(i, [])
    (second,) = p.add_keyframe(1, 2, 10, prev_frame_index=5)  # keyframe 1 (frame 5) not seen yet
    (late,) = p.add_keyframe(0, 1, 5, prev_frame_index=0)  # arrives late: frames 1..5 already counted
    assert (late.a, late.b, late.frames_processed, late.frames_skipped) == (0, 1, 0, 5)
    assert sum(late.counts.values()) == 0 and p.late_keyframes == 1
    assert p.add_keyframe(0, 1, 5) == []  # and only once
