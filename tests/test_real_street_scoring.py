"""The real-street scorer (bench/bench_real_street.py): pass frames, sides, pairs, doubles, misses, extras."""

from __future__ import annotations

import numpy as np
import pytest

from bench.bench_real_street import (
    TRUTH,
    Landmark,
    TruthVehicle,
    frame_poses,
    graph_landmarks,
    landmark_pass,
    match,
    read_truth,
)

FX, CX, WIDTH = 700.0, 600.0, 1200


def straight_graph(frames: int = 100, step: float = 0.8) -> dict:
    """Keyframes every 5 frames of a camera driving straight along +z at ``step`` m per frame."""
    nodes = [{"id": k, "frame_index": f, "timestamp": f / 10, "pose": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, f * step]}
             for k, f in enumerate(range(0, frames, 5))]
    return {"nodes": nodes, "vehicles": []}


def test_a_parked_car_passes_when_it_leaves_the_image_on_its_side() -> None:
    poses = frame_poses(straight_graph(), 100)
    assert poses[7, 2, 3] == pytest.approx(7 * 0.8)  # positions interpolated between keyframes
    # 3 m to the left, 40 m ahead: it leaves the image when it is 3 * FX / CX = 3.5 m ahead, at z = 36.5 m
    frame, side, u, lateral = landmark_pass(np.array([-3.0, 1.0, 40.0]), poses, FX, CX, WIDTH)
    assert side == "L" and frame == 45 and 0 <= u < 100 and lateral == pytest.approx(-3.0)
    frame, side, _, _ = landmark_pass(np.array([3.0, 1.0, 60.0]), poses, FX, CX, WIDTH)
    assert side == "R" and frame == 70


def test_pairs_doubles_misses_and_extras() -> None:
    graph = straight_graph()
    graph["vehicles"] = [{"id": i, "class": "car", "position": p} for i, p in enumerate(
        [[-3, 1, 40.0], [-3, 1, 41.0], [3, 1, 60.0], [-3, 1, 75.0], [-7.5, 1, 45.0]])]
    landmarks = graph_landmarks(graph, frame_poses(graph, 100), FX, CX, WIDTH)
    assert [lm.pass_frame for lm in landmarks] == [45, 46, 70, 89, 45]
    truth = [TruthVehicle("L1", "L", "car", 20, 46, True, "a"), TruthVehicle("R1", "R", "car", 40, 71, True, "b"),
             TruthVehicle("R2", "R", "van", 60, 90, True, "c"), TruthVehicle("L2", "L", "trailer", 5, 20, False, "d")]
    result = match(landmarks, truth, 99)
    # two landmarks on one car: the one passing at the truth's frame pairs, the other is its double
    assert {lm: t.id for lm, t in result["pairs"].items()} == {1: "L1", 2: "R1"}
    assert [(lm.id, t.id) for lm, t in result["doubles"]] == [(0, "L1")]
    # nothing on the left at frame 89; and #4 passes with L1 but 4.5 m further out: the pavement, not L1
    assert [lm.id for lm in result["extras"]] == [3, 4]
    assert [t.id for t in result["misses"]] == ["R2"]  # the trailer is listed but not counted


def test_vehicles_in_view_at_the_end_pair_by_their_image_column() -> None:
    truth = [TruthVehicle("L9", "L", "car", 90, 99, True, "near", u_last=300.0),
             TruthVehicle("L10", "L", "car", 95, 99, True, "far", u_last=520.0)]
    landmarks = [Landmark(7, "car", "L", 99, 90, 99, u=510.0), Landmark(8, "car", "L", 99, 90, 99, u=280.0)]
    pairs = match(landmarks, truth, 99)["pairs"]
    assert (pairs[7].id, pairs[8].id) == ("L10", "L9")


def test_the_truth_table_reads() -> None:
    truth = read_truth(TRUTH)
    counted = [t for t in truth if t.counted]
    assert len(counted) == 30 and {t.side for t in counted} == {"L", "R"}
    assert all(0 <= t.first <= t.last <= 199 for t in truth) and len({t.id for t in truth}) == len(truth)
    assert all(t.u_last is not None for t in truth if t.last == 199)
