"""The fleet service's state (services/fleet/state.py), bus-free: two vehicles' messages in, the owner's real
verification answering, the merged map out in the planner's schemas; refusals counted, never merged."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from services.fleet.republish import FRAME_STRIDE
from services.fleet.state import FleetState
from services.slam.keyframes import Keyframe
from services.slam.places import held_place, place_descriptor
from services.slam.verify import answer
from shared.keyframe_id import labeled_id, split_id
from shared.messages import KeyframeEvent, PosesEvent, VerifyReply, decode, pose_to_list
from shared.runtime import Stats
from shared.runtime.catch_up import snapshot_digest
from tests.fleet_scenes import K, camera_at, street, view


def drive(name: str, truth: list[np.ndarray], town, rng):
    """A vehicle's keyframe events (poses in its own frame) and the places its SLAM holds."""
    origin = np.linalg.inv(truth[0])
    events, held = [], {}
    for i, world in enumerate(truth):
        v = view(town, world, rng)
        kf = Keyframe(i, 10 * i, float(i), origin @ world, v.keypoints, v.descriptors, v.points_cam.astype(float),
                      np.zeros((20, 64), np.float32))
        events.append(KeyframeEvent(i, 10 * i, float(i), pose_to_list(origin @ world), i - 1 if i else None,
                                    10 * (i - 1) if i else None, 5.0 if i else 0.0, "00"))
        held[i] = held_place(kf)
    return events, held


@pytest.fixture(scope="module")
def fleet():
    rng = np.random.default_rng(2)
    town = street(rng, length=200.0)
    a_truth = [camera_at(z) for z in np.arange(0, 100, 5.0)]
    b_truth = [camera_at(z, x=0.5) for z in np.arange(50, 150, 5.0)]
    return {"car1": drive("car1", a_truth, town, rng), "car2": drive("car2", b_truth, town, rng)}, b_truth


def run(state: FleetState, fleet, answer_with=answer) -> None:
    for name, (events, _) in fleet.items():
        for event in events:
            state.on_keyframe(name, event)
    for name, (_events, held) in fleet.items():
        for kf_id, place in held.items():
            for ask in state.on_descriptor(name, place_descriptor(name, kf_id, place)):
                reply = answer_with(ask.request.encode(), fleet[ask.owner][1], K)
                state.on_verify_reply(ask, decode(VerifyReply, reply.encode()))


def test_two_vehicles_merge_and_come_out_in_the_planners_schemas(fleet):
    vehicles, b_truth = fleet
    state = FleetState(Stats(), logging.getLogger("test"))
    run(state, vehicles)
    result = state.merge()
    assert result.fragment_of("b") == "a" and len(result.accepted) >= 3 and not result.rejected
    sent = state.merged_messages()
    keyframes = [m for kind, m in sent if kind == "keyframe"]
    assert len(keyframes) == 40 and {split_id(k.id)[0] for k in keyframes} == {"a", "b"}
    b5 = next(k for k in keyframes if k.id == labeled_id("b", 5))
    assert b5.frame_index == 2 * FRAME_STRIDE + 50 and b5.prev_id == labeled_id("b", 4)
    assert np.allclose(np.reshape(b5.pose, (3, 4))[:, 3], b_truth[5][:3, 3], atol=0.5)  # in car1's frame
    loops = [m for kind, m in sent if kind == "loop"]
    assert loops and all(split_id(lp.a)[0] == "a" and split_id(lp.b)[0] == "b" for lp in loops)
    poses = [m for kind, m in sent if kind == "poses"]
    assert len(poses) == 1 and decode(PosesEvent, poses[0].encode()).version == 1
    assert state.merged_messages() == [("poses", PosesEvent(2, poses[0].ids, poses[0].poses))]  # nothing new
    snapshot = state.graph_snapshot()
    assert len(snapshot.keyframes) == 40 and decode(PosesEvent, snapshot.poses).version == 2
    # the digest a mopp/fleet planner checks is what was published, the snapshot's counts without building it
    counted = snapshot_digest(snapshot)
    assert state.graph_digest() == {"keyframe": counted["keyframe"], "loop": counted["loop"]}
    assert state.counts_digest() == {"counts": len(state.counts_snapshot().edges)}
    # what the fleet's own digest checks compare with each vehicle's: what it holds of that vehicle
    assert state.vehicle_graph_digest("car1") == {"keyframe": 20, "loop": 0}
    assert state.vehicle_graph_digest("car2")["keyframe"] == 20
    assert state.vehicle_graph_digest("car9") == {"keyframe": 0, "loop": 0}  # not joined yet: behind anything
    assert state.vehicle_counts_digest("car1") == {"counts": len(state.vehicles["car1"].edges)}


def test_bad_descriptors_and_relative_poses_are_refused_counted_and_never_merged(fleet):
    vehicles, _ = fleet
    state = FleetState(Stats(), logging.getLogger("test"))
    events, held = vehicles["car1"]
    assert state.on_descriptor("car2", place_descriptor("car1", 0, held[0])) == []  # names another vehicle
    assert state.stats.counters["descriptors_refused"] == 1

    def skewed(payload, places, K):  # an owner answering a scaled "rotation"
        reply = answer(payload, places, K)
        if reply.verified:
            reply.relative_pose = [v * 1.2 if i % 4 != 3 else v for i, v in enumerate(reply.relative_pose)]
        return reply

    run(state, vehicles, skewed)
    assert state.stats.counters["relative_poses_refused"] > 0 and not state.inter_loops
    assert state.merge().fragment_of("b") == "b"


def test_the_services_vehicle_names_and_namespaces():
    import argparse

    from services.fleet.options import vehicles_argument
    from services.fleet.service import root_of

    assert vehicles_argument("car1,car-2") == ["car1", "car-2"]
    for bad in ("car1,a*b", "fleet", "car/1"):
        with pytest.raises(argparse.ArgumentTypeError, match="valid key chunk|reserved"):
            vehicles_argument(bad)
    assert root_of("mopp/fleet") == "mopp" and root_of("mopp") == "mopp" and root_of("site/mopp/fleet") == "site/mopp"


def test_a_lying_owners_wrong_loop_is_rejected_by_the_robust_back_end(fleet):
    """A verified reply that is wrong (an owner's repeated facade, or a lying one): the merge turns it off and
    no keyframe moves."""
    from services.fleet.state import Ask
    from services.fleet.verification import verify_request

    vehicles, _ = fleet
    state = FleetState(Stats(), logging.getLogger("test"))
    run(state, vehicles)
    clean = state.merge().poses
    # car1's keyframe 2 (z = 10 m) "is" car2's keyframe 15 (z = 125 m)
    held = vehicles["car2"][1][15]
    ask = Ask("car1", 2, "car2", 15, verify_request(2, place_descriptor("car2", 15, held)))
    wrong = VerifyReply(2, 15, True, "verified", 300, 280, pose_to_list(np.eye(4)))
    assert state.on_verify_reply(ask, wrong) is not None
    result = state.merge()
    assert [(lp.a, lp.b) for lp in result.rejected] == [(labeled_id("a", 2), labeled_id("b", 15))]
    assert max(np.linalg.norm(result.poses[k][:3, 3] - clean[k][:3, 3]) for k in clean) < 0.05
    assert state.summary()["inter_loops_rejected"] == [[labeled_id("a", 2), labeled_id("b", 15)]]
