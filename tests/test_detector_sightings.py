"""Stereo points of detected objects and per-track sightings (services/detector/sightings.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.detector.counting import EdgeCounter
from services.detector.pipeline import CountingPipeline
from services.detector.sightings import MAX_OBSERVATIONS, LocatedDetection, box_point
from shared.camera import StereoCamera
from shared.messages import EdgeCounts, MessageError, decode

CAMERA = StereoCamera(fx=700.0, fy=700.0, cx=400.0, cy=120.0, baseline=0.54, width=800, height=240)


def stereo_scene(object_disparity: int, background_disparity: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A textured background far away and a textured box (x 300-400, y 80-160) near, as a rectified pair."""
    rng = np.random.default_rng(1)
    height, width = 240, 800
    background = rng.integers(0, 255, (height, width + 256)).astype(np.uint8)
    thing = rng.integers(0, 255, (80, 100)).astype(np.uint8)
    right = background[:, :width].copy()
    left = np.roll(right, background_disparity, axis=1)
    right[80:160, 300 - object_disparity:400 - object_disparity] = thing
    left[80:160, 300:400] = thing
    return left, right


@pytest.mark.parametrize("disparity", [10, 25, 60])
def test_box_point_measures_the_object_not_the_background(disparity):
    left, right = stereo_scene(disparity)
    x, y, z = box_point(left, right, (300, 80, 400, 160), CAMERA)
    assert z == pytest.approx(CAMERA.fx * CAMERA.baseline / disparity, rel=0.03)
    assert x == pytest.approx((350 - CAMERA.cx) * z / CAMERA.fx, rel=0.05)
    assert y == pytest.approx((120 - CAMERA.cy) * z / CAMERA.fy, abs=0.05)


def test_box_point_refuses_what_it_cannot_measure():
    left, right = stereo_scene(20)
    flat = np.full_like(left, 128)
    assert box_point(flat, flat, (300, 80, 400, 160), CAMERA) is None, "no texture, no depth"
    assert box_point(left, right, (300, 80, 303, 83), CAMERA) is None, "a box a few pixels wide"
    assert box_point(left, right, (-50, 80, 30, 160), CAMERA) is None, "no room to search in the right image"
    assert box_point(left, right, (300, 80, 400, 160), CAMERA) is not None


def car(frame: int, x: float, z: float) -> list[LocatedDetection]:
    """A car box drifting right as the camera passes it, with its stereo point."""
    x1 = 100 + 10 * frame
    return [LocatedDetection("car", 0.9, (x1, 100, x1 + 120, 160), (x, 0.5, z))]


def test_a_counted_track_yields_one_sighting_when_it_ends():
    pipeline = CountingPipeline(EdgeCounter(classes=("car", "truck")))
    for frame in range(12):
        pipeline.add_frame(frame, car(frame, 2.0, 20.0 - frame))
    for frame in range(12, 30):
        pipeline.add_frame(frame, [])
    (first,) = pipeline.add_keyframe(0, 1, 5)
    assert first.counts["car"] == 1 and not first.sightings, "the car is still in view when edge 0-1 closes"
    (second,) = pipeline.add_keyframe(1, 2, 29)
    (sighting,) = second.sightings
    assert (sighting.cls, sighting.a, sighting.b) == ("car", 0, 1), "it names the edge it was counted on"
    assert len(sighting.points) == MAX_OBSERVATIONS
    assert [p[3] for p in sighting.points] == sorted(p[3] for p in sighting.points), "nearest first"
    message = EdgeCounts(1, 2, second.counts, second.rule, second.frames_processed, second.frames_skipped,
                         sightings=[s.as_wire() for s in second.sightings])
    assert decode(EdgeCounts, message.encode()).sightings == message.sightings


def test_tracks_alive_at_the_end_go_with_the_last_edge():
    pipeline = CountingPipeline(EdgeCounter(classes=("car", "truck")))
    for frame in range(8):
        pipeline.add_frame(frame, car(frame, 2.0, 15.0))
    pipeline.add_keyframe(0, 1, 7)
    closed = pipeline.end_of_sequence(7)
    assert not closed
    (orphan,) = pipeline.orphan_sightings
    assert (orphan.a, orphan.b) == (0, 1)


@pytest.mark.parametrize("bad", [
    {"track": 1, "cls": "car", "a": 0, "b": 1},
    {"track": 1, "cls": "car", "a": 0, "b": 1, "points": [[5, 1.0, 2.0]]},
    {"track": 1, "cls": "car", "a": 0, "b": 1, "points": [[5, 1.0, 2.0, float("nan")]]},
    {"track": "1", "cls": "car", "a": 0, "b": 1, "points": []},
    {"track": 1, "cls": "", "a": 0, "b": 1, "points": []},
])
def test_malformed_sightings_are_rejected(bad):
    message = EdgeCounts(0, 1, {"car": 1}, "tracked", 10, 0, sightings=[bad])
    with pytest.raises(MessageError, match="sighting"):
        decode(EdgeCounts, message.encode())


def approaching(frame: int, cls: str, width: float) -> list[LocatedDetection]:
    """One vehicle straight ahead growing as the camera drives up to it (box ``width`` px, 0.4 as tall)."""
    return [LocatedDetection(cls, 0.6, (400 - width / 2, 150 - 0.4 * width, 400 + width / 2, 150),
                             (0.0, 0.5, 700.0 * 2.5 / width))]


def test_a_far_truck_counted_as_a_car_is_sighted_as_the_truck_it_is_close_up():
    # Issue 25: far away (under 40 px) the detector calls a truck "car"; the track counts on its first two wide
    # boxes, still labelled car, and every nearer box says truck. The edge keeps the car it counted; the
    # sighting (the landmark's class) takes the whole track's wide boxes.
    pipeline = CountingPipeline(EdgeCounter(classes=("car", "truck")))
    widths = [30.0 + 2 * k for k in range(5)] + [41.0, 43.0] + [46.0 + 6 * k for k in range(14)]
    for frame, width in enumerate(widths):
        pipeline.add_frame(frame, approaching(frame, "car" if frame < 7 else "truck", width))
    (counted,) = pipeline.add_keyframe(0, 1, 6)
    assert counted.counts == {"car": 1, "truck": 0}, "counted on its second wide box, when all said car"
    for frame in range(len(widths), len(widths) + 12):
        pipeline.add_frame(frame, [])
    (last,) = pipeline.add_keyframe(1, 2, len(widths) + 11)
    (sighting,) = last.sightings
    assert (sighting.cls, sighting.a, sighting.b) == ("truck", 0, 1)


def test_a_sighting_keeps_its_counted_class_when_no_wide_box_says_otherwise():
    pipeline = CountingPipeline(EdgeCounter(classes=("car", "truck")))
    for frame in range(10):
        pipeline.add_frame(frame, approaching(frame, "car", 50.0 + frame))
    (counted,) = pipeline.add_keyframe(0, 1, 9)
    for frame in range(10, 22):
        pipeline.add_frame(frame, [])
    (edge,) = pipeline.add_keyframe(1, 2, 21)
    assert counted.counts["car"] == 1 and [s.cls for s in edge.sightings] == ["car"]
