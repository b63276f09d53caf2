"""The fleet's merge core over plain data (services/fleet/): recognition, verification by the owner's own
geometry check, pairwise consistency, the GNC-robust merged graph, fragments. Real gtsam, real OpenCV."""

from __future__ import annotations

import numpy as np
import pytest

from services.fleet.fragments import max_clique
from services.fleet.merged_graph import FRAGMENT_OFFSET_M, merge
from services.fleet.recognition import PlaceIndex, RecognitionConfig
from services.fleet.verification import InterLoop
from services.slam.loop_closing import LoopConfig, verify_loop_geometry
from shared.keyframe_id import labeled_id
from tests.fleet_scenes import K, camera_at, place, street, track, view

SPACING = 5.0


def truths(start: float, stop: float, x: float = 0.0) -> list[np.ndarray]:
    return [camera_at(z, x) for z in np.arange(start, stop, SPACING)]


def true_loops(a_truth, b_truth, rng, every: int = 2, noise_m: float = 0.05) -> list[InterLoop]:
    """Verified-looking loops where the two vehicles' keyframes stand within a metre of each other."""
    loops = []
    for i, pa in enumerate(a_truth):
        for j, pb in enumerate(b_truth):
            if np.linalg.norm(pa[:3, 3] - pb[:3, 3]) < 1.0 and i % every == 0:
                T = np.linalg.inv(pa) @ pb
                T[:3, 3] += rng.normal(0, noise_m, 3)
                loops.append(InterLoop(labeled_id("a", i), labeled_id("b", j), T, 120))
    return loops


def position_errors(poses: dict[int, np.ndarray], label: str, truth: list[np.ndarray]) -> np.ndarray:
    return np.array([np.linalg.norm(poses[labeled_id(label, i)][:3, 3] - t[:3, 3]) for i, t in enumerate(truth)])


@pytest.fixture
def two_on_one_street():
    """Vehicle a drives z 0-200 m, b z 100-300 m of the same street; b's map drifts 0.1 degree a keyframe."""
    rng = np.random.default_rng(3)
    a_truth, b_truth = truths(0, 200), truths(100, 300)
    tracks = {"a": track("a", a_truth), "b": track("b", b_truth, drift_deg_per_kf=0.02)}
    return tracks, a_truth, b_truth, true_loops(a_truth, b_truth, rng)


def test_two_vehicles_on_one_street_merge_into_the_first_ones_frame(two_on_one_street):
    tracks, a_truth, b_truth, loops = two_on_one_street
    result = merge(tracks, loops)
    assert result.fragment_of("a") == result.fragment_of("b") == "a"
    assert len(result.accepted) == len(loops) and not result.rejected
    assert position_errors(result.poses, "a", a_truth).max() < 0.3
    assert position_errors(result.poses, "b", b_truth).max() < 1.0  # b's drift, corrected where the loops are


def test_a_wrong_inter_vehicle_loop_is_rejected_and_does_not_bend_the_map(two_on_one_street):
    tracks, a_truth, b_truth, loops = two_on_one_street
    clean = merge(tracks, loops)
    # a's keyframe at z=20 m "is" b's keyframe at z=260 m: a repeated facade that passed verification
    wrong = InterLoop(labeled_id("a", 4), labeled_id("b", 32), np.eye(4), 300)
    result = merge(tracks, loops + [wrong])
    assert [lp.a for lp in result.rejected] == [wrong.a] and len(result.accepted) == len(loops)
    moved = max(np.linalg.norm(result.poses[k][:3, 3] - clean.poses[k][:3, 3]) for k in clean.poses)
    assert moved < 0.05, f"the wrong loop moved a keyframe by {moved:.2f} m"


def test_vehicles_stay_separate_fragments_until_enough_consistent_loops(two_on_one_street):
    tracks, a_truth, b_truth, loops = two_on_one_street
    wrong = InterLoop(labeled_id("a", 4), labeled_id("b", 32), np.eye(4), 300)
    result = merge(tracks, loops[:2] + [wrong])  # two true loops and a wrong one: no consistent set of 3
    assert result.fragment_of("a") == "a" and result.fragment_of("b") == "b"
    # each fragment is its vehicle's own map; the second one is displaced so no planner edge joins them
    assert np.allclose(result.poses[labeled_id("a", 3)], tracks["a"].poses[3])
    assert result.poses[labeled_id("b", 0)][0, 3] == pytest.approx(FRAGMENT_OFFSET_M)


def test_max_clique_finds_the_largest_agreeing_set():
    neighbours = [{1, 2, 3}, {0, 2, 3}, {0, 1, 3}, {0, 1, 2}, {5}, {4}]
    assert max_clique(neighbours) == [0, 1, 2, 3]
    assert max_clique([set(), set()]) in ([0], [1])


def verified_loops(index: PlaceIndex, views: dict, query_vehicle: str) -> list[InterLoop]:
    """Recognition shortlists, the owner of each candidate verifies with SLAM's own loop check (every other
    keyframe asks: a verification that fails costs 20 ms of RANSAC)."""
    loops, config = [], LoopConfig()
    for kf, v in list(views[query_vehicle].items())[::2]:
        for candidate in index.candidates(place(query_vehicle, kf, v)):
            own = views[candidate.vehicle][candidate.keyframe]
            check = verify_loop_geometry(v.keypoints, v.descriptors, own.points_cam, own.descriptors, K, config)
            if check.verified:
                loops.append(InterLoop(labeled_id(candidate.vehicle, candidate.keyframe),
                                       labeled_id(query_vehicle, kf), check.T_a_b, check.inliers))
    return loops


def test_look_alike_streets_that_do_not_touch_stay_apart_while_a_shared_street_merges():
    """Vehicle a drives a street, c drives the same street later, b drives a copy of it 300 m away: the same
    rows of facades, and 60 % of each 10 m block's texture repeated in that block, but arranged otherwise
    (the same shop fronts and windows, in other places on the facade). Recognition proposes b's keyframes for
    a's; the owner's geometry check turns them down; a and c merge."""
    rng = np.random.default_rng(11)
    town = street(rng)
    copy = street(rng, shift_x=300.0)
    copy.points[:, 1:] = town.points[:, 1:]  # the same rows of facades, 300 m to the side
    block = (town.points[:, 2] // 10).astype(int)
    for b in np.unique(block):
        members = np.flatnonzero(block == b)
        repeated = members[rng.random(len(members)) < 0.6]
        copy.descriptors[repeated] = town.descriptors[rng.permutation(repeated)]
    a_truth, c_truth, b_truth = truths(0, 100), truths(40, 140), truths(0, 100, x=300.0)
    views = {"a": {i: view(town, p, rng) for i, p in enumerate(a_truth)},
             "c": {i: view(town, p, rng) for i, p in enumerate(c_truth)},
             "b": {i: view(copy, p, rng) for i, p in enumerate(b_truth)}}
    index = PlaceIndex(RecognitionConfig(top_k=1))
    for vehicle, held in views.items():
        for kf, v in held.items():
            index.add(place(vehicle, kf, v))
    proposed_b = [c for kf, v in views["a"].items() for c in index.candidates(place("a", kf, v)) if c.vehicle == "b"]
    assert proposed_b, "the copy must look alike to recognition, or this test checks nothing"
    loops = verified_loops(index, views, "a") + verified_loops(index, views, "b")
    assert not [lp for lp in loops if "b" in {chr(lp.a >> 45), chr(lp.b >> 45)}]
    result = merge({"a": track("a", a_truth), "b": track("b", b_truth), "c": track("c", c_truth)}, loops)
    assert result.fragment_of("c") == "a" and result.fragment_of("b") == "b"
    assert position_errors(result.poses, "c", c_truth).max() < 0.5
