"""SLAM's side of the fleet: the place descriptor it publishes per keyframe and the verify queryable's answer
(services/slam/places.py, services/slam/verify.py), on synthetic street views with real OpenCV."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from services.slam.keyframes import Keyframe
from services.slam.places import PLACE_FEATURES, held_place, place_descriptor, vehicle_of_namespace
from services.slam.verify import answer
from shared.messages import MessageError, PlaceDescriptor, VerifyReply, VerifyRequest, decode, pose_from_list
from tests.fleet_scenes import K, camera_at, street, view


def keyframe(kf_id: int, v) -> Keyframe:
    return Keyframe(kf_id, kf_id * 10, kf_id * 1.0, np.eye(4), v.keypoints, v.descriptors, v.points_cam.astype(float),
                    np.zeros((20, 64), np.float32))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(5)
    town = street(rng, length=120.0, per_metre=30)
    return town, view(town, camera_at(20.0), rng), view(town, camera_at(22.0, x=0.8), rng), rng


def test_the_descriptor_carries_a_bounded_even_subset_and_round_trips(scene):
    town, owner, _, _ = scene
    held = held_place(keyframe(3, owner))
    assert len(owner.keypoints) > PLACE_FEATURES == len(held.keypoints)
    message = decode(PlaceDescriptor, place_descriptor("car1", 3, held).encode())
    keypoints, descriptors = message.features()
    assert message.vehicle == "car1" and message.n == PLACE_FEATURES and np.array_equal(descriptors, held.descriptors)
    assert len(place_descriptor("car1", 3, held).encode()) < 20_000  # no image: 2 kB of words, 40 B a feature
    assert vehicle_of_namespace("mopp/car1") == "car1"


def test_the_owner_verifies_the_same_place_seen_by_another_vehicle(scene):
    _, owner, other, _ = scene
    held = {7: held_place(keyframe(7, owner))}
    query = place_descriptor("car2", 4, held_place(keyframe(4, other)))
    reply = decode(VerifyReply, answer(VerifyRequest(7, query.encode()).encode(), held, K).encode())
    assert reply.verified and reply.inliers >= 50 and (reply.candidate, reply.keyframe) == (7, 4)
    T = pose_from_list(reply.relative_pose)
    assert np.allclose(T[:3, 3], [0.8, 0.0, 2.0], atol=0.15)  # the other camera stood 2 m on, 0.8 m right


def test_another_place_or_an_unknown_keyframe_is_refused_in_the_reply(scene):
    town, owner, _, rng = scene
    held = {7: held_place(keyframe(7, owner))}
    elsewhere = place_descriptor("car2", 4, held_place(keyframe(4, view(town, camera_at(80.0), rng))))
    refused = answer(VerifyRequest(7, elsewhere.encode()).encode(), held, K)
    assert not refused.verified and refused.relative_pose == [] and "matches" in refused.reason
    unknown = answer(VerifyRequest(9, elsewhere.encode()).encode(), held, K)
    assert not unknown.verified and "not held" in unknown.reason


def test_a_malformed_or_non_finite_request_is_one_message_error(scene):
    _, owner, other, _ = scene
    held = {7: held_place(keyframe(7, owner))}
    with pytest.raises(MessageError, match="not msgpack|expected a map"):
        answer(b"\x00garbage", held, K)
    query = place_descriptor("car2", 4, held_place(keyframe(4, other)))
    body = msgpack.unpackb(query.encode(), raw=False)
    body["keypoints"] = np.full((query.n, 2), np.nan, np.float32).tobytes()
    with pytest.raises(MessageError, match="finite"):
        answer(VerifyRequest(7, msgpack.packb(body, use_bin_type=True)).encode(), held, K)


def test_a_vehicle_named_fleet_or_not_a_key_chunk_is_refused_in_one_line():
    import argparse

    from services.slam.service import refuse_fleet_namespace
    from shared.keys import vehicle_namespace
    from shared.runtime import ServiceConfigError

    with pytest.raises(ServiceConfigError, match="'fleet' is reserved"):
        refuse_fleet_namespace(argparse.Namespace(namespace="mopp/fleet"))
    refuse_fleet_namespace(argparse.Namespace(namespace="mopp/car1"))
    for bad in ("car/1", "1car", "ca*r", "fleet"):
        with pytest.raises(ValueError, match="not a valid key chunk|reserved"):
            vehicle_namespace(bad)
