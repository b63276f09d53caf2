"""Per-edge counting (both rules) and the tracker under it, on scripted detections."""

from __future__ import annotations

import dataclasses

import pytest

from services.detector.box_tracking import VEHICLE_CONFUSION, BoxKalman, ByteTracker, track_class
from services.detector.counting import EdgeCounter, GroundPlane, merge_split_boxes, relabel_short_trucks
from services.detector.detect import Detection


def car(x: float, y: float = 180.0, w: float = 60.0, h: float = 40.0, score: float = 0.8, cls: str = "car"):
    return Detection(cls, score, (x, y, x + w, y + h))


def tall_truck(x: float, score: float = 0.8):
    """A truck box standing on the road 35 rows below KITTI's horizon, 110 rows tall: 5 m on a flat road."""
    return car(x, y=110.0, w=90.0, h=110.0, score=score, cls="truck")


def feed(counter: EdgeCounter, frames: dict[int, list | None], upto: int, start: int = 0) -> None:
    """Add frames ``start..upto``: listed ones as given, unlisted ones with no detections."""
    for i in range(start, upto + 1):
        counter.add_frame(i, frames.get(i, []))


def test_one_car_across_a_keyframe_boundary_counts_once_when_tracked_twice_with_max_per_frame():
    frames = {i: [car(100 + 8 * i)] for i in range(10)}
    tracked, reference = EdgeCounter(), EdgeCounter(rule="max_per_frame")
    for counter in (tracked, reference):
        feed(counter, frames, 5)
    first = (tracked.close_edge(0, 1, 5), reference.close_edge(0, 1, 5))
    for counter in (tracked, reference):
        feed(counter, frames, 9, start=6)
    second = (tracked.close_edge(1, 2, 9), reference.close_edge(1, 2, 9))
    assert first[0].counts == {"car": 1, "truck": 0} and second[0].counts == {"car": 0, "truck": 0}
    # The reference rule counts the same car on both edges: the flaw tracking fixes.
    assert first[1].counts["car"] == 1 and second[1].counts["car"] == 1
    assert first[0].rule == "tracked" and first[1].rule == "max_per_frame"


def test_vehicle_appearing_just_before_a_boundary_is_counted_on_the_next_edge_not_lost():
    frames = {i: [car(300 + 5 * i)] for i in range(4, 10)}  # confirmed at frame 6 (3 hits)
    counter = EdgeCounter(min_hits=3)
    feed(counter, frames, 4)
    assert counter.close_edge(0, 1, 4).counts["car"] == 0
    feed(counter, frames, 9, start=5)
    assert counter.close_edge(1, 2, 9).counts["car"] == 1


def test_occlusion_shorter_than_max_age_keeps_identity_longer_one_counts_again():
    def run(gap: int) -> int:
        frames = {i: [car(200 + 4 * i)] for i in range(5)}
        frames.update({i: [car(200 + 4 * i)] for i in range(5 + gap, 10 + gap)})
        counter = EdgeCounter(max_age=5)
        feed(counter, frames, 10 + gap)
        return counter.close_edge(0, 1, 10 + gap).counts["car"]

    assert run(gap=4) == 1
    assert run(gap=8) == 2


def test_track_shorter_than_min_hits_is_not_counted():
    frames = {0: [car(100)], 1: [car(104)], 5: [car(600, score=0.9)]}
    counter = EdgeCounter(min_hits=3)
    feed(counter, frames, 8)
    count = counter.close_edge(0, 1, 8)
    assert count.counts["car"] == 0
    assert count.frames_processed == 9 and count.frames_skipped == 0


def test_skipped_frames_are_reported_and_do_not_break_a_track():
    counter = EdgeCounter(min_hits=3, keep_detections=True)
    for i in range(12):
        # The detector keeps up with every third frame only; the car moves 10 px per frame.
        counter.add_frame(i, [car(100 + 10 * i)] if i % 3 == 0 else None)
    count = counter.close_edge(0, 1, 11)
    assert count.counts["car"] == 1
    assert (count.frames_processed, count.frames_skipped) == (4, 8)
    assert [frame for frame, _ in count.detections] == [0, 3, 6, 9]


def test_frame_indices_never_given_count_as_skipped():
    counter = EdgeCounter(rule="max_per_frame", first_frame=10)
    counter.add_frame(12, [car(100)])
    counter.add_frame(15, [])
    count = counter.close_edge(3, 4, 19)
    assert (count.first_frame, count.last_frame) == (10, 19)
    assert (count.frames_processed, count.frames_skipped) == (2, 8)


def test_max_per_frame_is_the_per_class_maximum_over_single_frames():
    frames = {
        0: [car(100), car(300), tall_truck(500)],
        1: [car(100), car(300), car(700)],
        2: [car(100, score=0.2), car(300, score=0.25)],  # under the threshold: not counted
    }
    counter = EdgeCounter(rule="max_per_frame", score_threshold=0.3)
    feed(counter, frames, 2)
    assert counter.close_edge(0, 1, 2).counts == {"car": 3, "truck": 1}


def test_two_cars_at_once_and_a_truck_count_separately_when_tracked():
    frames = {i: [car(100 + 3 * i), car(500 - 3 * i), tall_truck(900)] for i in range(6)}
    counter = EdgeCounter()
    feed(counter, frames, 5)
    assert counter.close_edge(0, 1, 5).counts == {"car": 2, "truck": 1}


def test_track_class_is_the_majority_vote():
    labels = ["car", "truck", "car", "car", "truck", "car"]
    frames = {i: [car(100 + 2 * i, cls=cls)] for i, cls in enumerate(labels)}
    counter = EdgeCounter()
    feed(counter, frames, 5)
    assert counter.close_edge(0, 1, 5).counts == {"car": 1, "truck": 0}


def test_detections_added_ahead_of_the_keyframe_stay_for_the_next_edge():
    frames = {i: [car(100 + 5 * i)] for i in range(6, 12)}  # confirmed at frame 8
    counter = EdgeCounter()
    feed(counter, frames, 11)  # detector is ahead: SLAM closes edge 0->1 at frame 7 only now
    first = counter.close_edge(0, 1, 7)
    second = counter.close_edge(1, 2, 11)
    assert first.counts["car"] == 0 and first.frames_processed == 8
    assert second.counts["car"] == 1 and second.frames_processed == 4


def test_a_car_split_into_two_side_by_side_boxes_counts_once():
    def halves(x: float) -> list:
        return [Detection("car", 0.6, (x, 200, x + 36, 230)),
                Detection("car", 0.5, (x + 34, 201, x + 72, 231))]

    frames = {i: (halves(100 + 6 * i) if i % 2 else [car(100 + 6 * i, y=200, w=72, h=31)]) for i in range(8)}
    for rule in ("tracked", "max_per_frame"):
        counter = EdgeCounter(rule=rule)
        feed(counter, frames, 7)
        assert counter.close_edge(0, 1, 7).counts["car"] == 1, rule
    counter = EdgeCounter(rule="max_per_frame", merge_split=False)
    feed(counter, frames, 7)
    assert counter.close_edge(0, 1, 7).counts["car"] == 2


def test_split_merge_leaves_real_neighbours_alone():
    behind_with_gap = [car(400, w=50, h=42), car(470, w=50, h=42)]  # two cars from behind, lanes apart
    parked_side_views = [car(100, w=120, h=45), car(215, w=120, h=45)]  # each already a full side view
    different_heights = [car(600, w=40, h=40), car(638, w=40, h=25)]
    for dets in (behind_with_gap, parked_side_views, different_heights):
        assert len(merge_split_boxes(dets)) == 2
    pieces = [Detection("car", 0.4, (0, 0, 35, 30)), Detection("truck", 0.7, (33, 0, 70, 30))]
    merged = merge_split_boxes(pieces)
    assert len(merged) == 1 and merged[0].cls == "truck" and merged[0].box == (0.0, 0.0, 70.0, 30.0)


def test_low_score_detections_extend_a_track_but_do_not_start_one():
    tracker = ByteTracker(high_threshold=0.5, low_threshold=0.1, min_hits=2)
    tracker.update(0, [car(100, score=0.9)])
    step = tracker.update(1, [car(103, score=0.2), car(600, score=0.2)])
    assert [t.track_id for t in step.matched] == [1] and step.newly_confirmed[0].track_id == 1
    assert len(tracker.tracks) == 1


def test_kalman_filter_learns_constant_velocity():
    kf = BoxKalman((0, 0, 20, 10))
    for i in range(1, 15):
        kf.predict(1)
        kf.update((5 * i, 0, 5 * i + 20, 10))
    kf.predict(2)
    assert kf.box()[0] == pytest.approx(5 * 16, abs=1.0)


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="valid rules"):
        EdgeCounter(rule="average")
    counter = EdgeCounter()
    counter.add_frame(3, [])
    with pytest.raises(ValueError, match="increase"):
        counter.add_frame(3, [])
    counter.close_edge(0, 1, 5)
    with pytest.raises(ValueError, match="already closed"):
        counter.add_frame(4, [])
    with pytest.raises(ValueError, match="before this edge"):
        counter.close_edge(1, 2, 5)
    with pytest.raises(ValueError, match="min_hits"):
        ByteTracker(min_hits=0)


def test_edge_count_as_dict_is_plain_data():
    counter = EdgeCounter(keep_detections=True)
    counter.add_frame(0, [car(10)])
    out = counter.close_edge(0, 1, 0).as_dict()
    assert out["counts"] == {"car": 0, "truck": 0} and out["rule"] == "tracked"
    assert out["detections"] == [[0, [["car", 0.8, 10.0, 180.0, 70.0, 220.0]]]]


KITTI_GROUND = GroundPlane(horizon_row=185.2, camera_height=1.65, image_rows=376)  # KITTI's left camera


def test_object_height_on_a_flat_road_by_similar_triangles():
    ground = GroundPlane(horizon_row=185.0, camera_height=1.65, image_rows=376)
    assert ground.object_height((0, 150, 50, 250)) == pytest.approx(1.65 * 100 / 65)
    assert ground.object_height((0, 0, 50, 250)) is None  # cut by the top of the image
    assert ground.object_height((0, 200, 50, 375)) is None  # cut by the bottom
    assert ground.object_height((0, 180, 50, 195)) is None  # too close to the horizon to measure


def test_a_truck_label_on_a_car_sized_box_becomes_a_car_and_a_tall_truck_stays():
    car_sized = Detection("truck", 0.7, (100, 180, 160, 220))  # 1.9 m tall on the road
    far = Detection("truck", 0.7, (100, 190, 110, 200))  # bottom 15 rows under the horizon: not measured
    kept = relabel_short_trucks([car_sized, tall_truck(400), far], KITTI_GROUND)
    assert [d.cls for d in kept] == ["car", "truck", "truck"]
    frames = {i: [Detection("truck", 0.8, (100 + 4 * i, 180, 160 + 4 * i, 220))] for i in range(6)}
    counts = {}
    for ground in (KITTI_GROUND, None):
        counter = EdgeCounter(ground=ground)
        feed(counter, frames, 5)
        counts[ground is None] = counter.close_edge(0, 1, 5).counts
    assert counts == {False: {"car": 1, "truck": 0}, True: {"car": 0, "truck": 1}}


def test_track_class_weighs_labels_by_how_the_detector_confuses_them():
    mostly_truck = {"car": [3, 2.4], "truck": [7, 5.6]}
    assert track_class(mostly_truck) == "truck"  # no table: plain majority
    assert track_class(mostly_truck, VEHICLE_CONFUSION) == "car"  # close cars are often called trucks
    assert track_class({"car": [1, 0.8], "truck": [9, 7.2]}, VEHICLE_CONFUSION) == "truck"
    assert track_class({"person": [2, 1.0], "bicycle": [2, 1.5]}, VEHICLE_CONFUSION) == "bicycle"  # tie: score


def test_a_far_vehicle_counts_once_it_has_been_wide_enough_twice():
    narrow = {i: [car(300 + 2 * i, w=30, h=20)] for i in range(8)}
    counter = EdgeCounter(min_count_width=40, wide_hits=2)
    feed(counter, narrow, 7)
    assert counter.close_edge(0, 1, 7).counts["car"] == 0  # confirmed, but never 40 px wide
    growing = {i: [car(316 + 2 * (i - 8), w=30 + 2 * (i - 8), h=20)] for i in range(8, 16)}  # 40 px at 13
    feed(counter, growing, 13, start=8)
    assert counter.close_edge(1, 2, 13).counts["car"] == 0  # wide on one frame only
    feed(counter, growing, 15, start=14)
    assert counter.close_edge(2, 3, 15).counts["car"] == 1


def truck_and_part(i: int, part_from: int, x: float = 300.0) -> list:
    """Frame ``i`` of a truck 90 px wide (5 m tall on the road) moving right, plus from ``part_from`` on a
    second box on its front 40 px, as the detector returns for a cab next to a cargo box."""
    whole = tall_truck(x + 3 * i)
    part = Detection("truck", 0.6, (x + 3 * i + 50, 112.0, x + 3 * i + 90, 220.0))
    return [whole, part] if i >= part_from else [whole]


def test_a_second_box_inside_a_counted_truck_on_the_same_frame_is_not_counted_again():
    frames = {i: truck_and_part(i, part_from=4) for i in range(12)}
    counts = {}
    for rule_on in (True, False):
        counter = EdgeCounter(nested_fraction=0.9 if rule_on else None)
        feed(counter, frames, 11)
        counts[rule_on] = counter.close_edge(0, 1, 11).counts
        if rule_on:
            ((part_id, (cls, holder)),) = counter.duplicate_tracks.items()
            assert cls == "truck" and holder in counter.counted_tracks and part_id not in counter.counted_tracks
    assert counts == {True: {"car": 0, "truck": 1}, False: {"car": 0, "truck": 2}}


def test_nested_rule_uses_measured_boxes_only_and_trucks_only():
    # The whole truck is missed on the frames where the part becomes countable: only its predicted box is
    # there, which is not trusted, so the part counts.
    frames = {i: truck_and_part(i, part_from=4) for i in range(12)}
    for i in (5, 6, 7, 8):
        frames[i] = frames[i][1:]
    counter = EdgeCounter()
    feed(counter, frames, 11)
    assert counter.close_edge(0, 1, 11).counts["truck"] == 2
    # A car box inside a counted car's box is more often a second car behind it: both count.
    near = {i: [car(200 + 3 * i, y=170, w=200, h=90)] for i in range(12)}
    for i in range(4, 12):
        near[i].append(car(300 + 3 * i, y=180, w=90, h=60, score=0.6))
    counter = EdgeCounter()
    feed(counter, near, 11)
    assert counter.close_edge(0, 1, 11).counts["car"] == 2 and not counter.duplicate_tracks


def test_a_truck_part_inside_a_car_counted_box_still_counts_as_a_truck():
    frames = {i: truck_and_part(i, part_from=4) for i in range(12)}
    for dets in frames.values():
        dets[0] = Detection("car", 0.8, dets[0].box)  # the whole box labelled car on every frame
    counter = EdgeCounter(ground=None)
    feed(counter, frames, 11)
    assert counter.close_edge(0, 1, 11).counts == {"car": 1, "truck": 1}  # classes differ: not a duplicate


def test_nested_fraction_must_be_a_fraction():
    with pytest.raises(ValueError, match="nested_fraction"):
        EdgeCounter(nested_fraction=1.5)


def test_a_box_cut_by_the_top_of_the_detectors_band_is_not_measured():
    """A 720-row camera with its horizon at row 360 and the detector's band from row 324: a close truck whose
    top is cut by the band would measure 2.06 m (a car) from its visible part; it is left unmeasured instead."""
    whole = GroundPlane(horizon_row=360.0, camera_height=1.65, image_rows=720)
    band = dataclasses.replace(whole, first_row=324.0)
    cut_truck = Detection("truck", 0.8, (100, 325.0, 400, 500.0))
    assert whole.object_height(cut_truck.box) == pytest.approx(1.65 * 175 / 140)
    assert band.object_height(cut_truck.box) is None
    assert band.object_height((0, 340, 50, 480)) == pytest.approx(1.65 * 140 / 120)  # inside the band: measured
    assert [d.cls for d in relabel_short_trucks([cut_truck], whole)] == ["car"]
    assert [d.cls for d in relabel_short_trucks([cut_truck], band)] == ["truck"]
