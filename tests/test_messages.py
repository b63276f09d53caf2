"""The wire contract (shared/messages.py): every message round-trips; anything else is a MessageError."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from shared.camera import StereoCamera
from shared.messages import (
    ALL_MESSAGES,
    MAX_MESSAGE_BYTES,
    Calibration,
    CountsSnapshot,
    EdgeCounts,
    EndOfSequence,
    GnssFix,
    GraphSnapshot,
    ImuSamples,
    KeyframeEvent,
    LoopEvent,
    MessageError,
    PlaceDescriptor,
    PlacesSnapshot,
    PosesEvent,
    SlamStatus,
    StereoFrame,
    VerifyReply,
    VerifyRequest,
    decode,
    pose_from_list,
    pose_to_list,
)

POSE = [1.0, 0, 0, 1.5, 0, 1.0, 0, 0, 0, 0, 1.0, 2.5]
KEYFRAME = KeyframeEvent(3, 30, 3.0, POSE, 2, 20, 4.2, "00")
PLACE = PlaceDescriptor("car1", 4, 40, bytes(2048), 2, np.array([[1, 2], [3, 4]], np.float32).tobytes(), bytes(64))
SAMPLES = [
    StereoFrame.from_arrays("00", 7, 0.7, np.full((4, 6), 9, np.uint8), np.zeros((4, 6), np.uint8)),
    Calibration("00", 718.9, 718.9, 607.2, 185.2, 0.537, 1241, 376),
    EndOfSequence("00", 51, 50),
    KEYFRAME,
    LoopEvent(1, 9, POSE, 120, 3.5),
    PosesEvent(2, [1, 2], [POSE, POSE]),
    SlamStatus(12, "lost", "KLT tracking failed"),
    EdgeCounts(2, 3, {"car": 4, "truck": 0}, "tracked", 10, 1, revision=2, first_frame=20, last_frame=30),
    GraphSnapshot([KEYFRAME.encode()], [], PosesEvent(1, [3], [POSE]).encode()),
    CountsSnapshot([EdgeCounts(2, 3, {"car": 1}, "tracked", 10, 0).encode()]),
    GnssFix("r0926", 1.25, 49.0093, 8.4376, 112.9, 0.3),
    ImuSamples("v101", [0.0, 0.005], [[0.0, 0.1, -0.2], [0.01, 0.1, -0.2]], [[9.8, 0.0, 0.1], [9.7, 0.0, 0.1]]),
    PLACE,
    PlacesSnapshot([PLACE.encode()]),
    VerifyRequest(7, PLACE.encode()),
    VerifyReply(7, 4, True, "verified", 90, 80, POSE),
]


def test_labelled_keyframe_ids_are_valid_and_a_huge_plain_one_is_not():
    from shared.keyframe_id import labeled_id

    labelled = labeled_id("b", 17)
    assert decode(LoopEvent, LoopEvent(labelled, labeled_id("a", 3), POSE, 50, 1.0).encode()).a == labelled
    with pytest.raises(MessageError, match="keyframe id"):
        decode(LoopEvent, LoopEvent(10**12, 1, POSE, 50, 1.0).encode())


def test_place_descriptor_with_non_finite_keypoints_or_wrong_sizes_is_refused():
    nan = np.array([[np.nan, 2]], np.float32).tobytes()
    for bad, match in ((PlaceDescriptor("car1", 1, 1, bytes(2048), 1, nan, bytes(32)), "finite"),
                       (PlaceDescriptor("car1", 1, 1, bytes(10), 0, b"", b""), "words"),
                       (PlaceDescriptor("car1", 1, 1, bytes(2048), 2, bytes(16), bytes(32)), "descriptors")):
        with pytest.raises(MessageError, match=match):
            decode(PlaceDescriptor, bad.encode())


def test_verify_reply_with_non_finite_pose_is_refused():
    with pytest.raises(MessageError, match="non-finite"):
        decode(VerifyReply, VerifyReply(1, 2, True, "verified", 90, 80, [float("nan")] * 12).encode())
    assert decode(VerifyReply, VerifyReply(1, 2, False, "12 matches < 30", 12, 0).encode()).relative_pose == []


def body(message) -> dict:
    return msgpack.unpackb(message.encode(), raw=False)


def packed(fields: dict) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: m.SCHEMA)
def test_every_message_round_trips(message):
    assert decode(type(message), message.encode()) == message


def test_the_samples_cover_every_schema():
    assert {type(m) for m in SAMPLES} == set(ALL_MESSAGES)


def test_stereo_frame_images_come_back_as_arrays():
    frame = decode(StereoFrame, SAMPLES[0].encode())
    left, right = frame.images()
    assert left.shape == (4, 6) and int(left[0, 0]) == 9 and not right.any()


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1", "not msgpack"),
    (b"", "not msgpack"),
    (packed([1, 2, 3]), "expected a map"),
    (packed({"schema": "keyframe"}), "unsupported schema version"),
    (b"\x00" * (MAX_MESSAGE_BYTES + 1), "exceeds"),
], ids=["garbage", "empty", "a list", "no version", "oversized"])
def test_malformed_payloads_are_message_errors(payload, reason):
    with pytest.raises(MessageError, match=reason):
        decode(KeyframeEvent, payload)


def test_another_schema_is_refused_by_name():
    with pytest.raises(MessageError, match="expected schema 'keyframe', got 'loop'"):
        decode(KeyframeEvent, SAMPLES[4].encode())


def test_another_version_is_refused():
    fields = {**body(KEYFRAME), "v": 2}
    with pytest.raises(MessageError, match="unsupported schema version 2"):
        decode(KeyframeEvent, packed(fields))


@pytest.mark.parametrize("change, reason", [
    ({"id": "3"}, "field 'id' has type str"),
    ({"id": True}, "field 'id' has type bool"),
    ({"pose": POSE[:11]}, "12 numbers"),
    ({"pose": [float("nan")] * 12}, "non-finite"),
    ({"distance": -1.0}, "distance must be finite and >= 0"),
    ({"prev_frame_index": None}, "both be set or both be null"),
    ({"colour": "red"}, "unexpected field"),
], ids=["str id", "bool id", "short pose", "nan pose", "negative distance", "half a prev", "extra field"])
def test_wrong_fields_are_refused_with_the_reason(change, reason):
    with pytest.raises(MessageError, match=reason):
        decode(KeyframeEvent, packed({**body(KEYFRAME), **change}))


def test_a_missing_field_is_named_and_defaults_may_be_left_out():
    fields = body(KEYFRAME)
    del fields["timestamp"]
    with pytest.raises(MessageError, match="missing field 'timestamp'"):
        decode(KeyframeEvent, packed(fields))
    fields = body(KEYFRAME)
    del fields["sequence"]  # has a default
    assert decode(KeyframeEvent, packed(fields)).sequence == ""


def test_ints_are_widened_where_floats_are_expected():
    message = decode(KeyframeEvent, packed({**body(KEYFRAME), "timestamp": 3, "distance": 4}))
    assert message.timestamp == 3.0 and isinstance(message.distance, float)


def test_stereo_frame_checks_image_sizes():
    fields = {**body(SAMPLES[0]), "left": b"\x00" * 5}
    with pytest.raises(MessageError, match="left image has 5 bytes, expected 24"):
        decode(StereoFrame, packed(fields))


def test_edge_counts_invariants():
    counts = body(SAMPLES[7])
    with pytest.raises(MessageError, match="counts must be >= 0"):
        decode(EdgeCounts, packed({**counts, "counts": {"car": -1}}))
    with pytest.raises(MessageError, match="at most 16 classes"):
        decode(EdgeCounts, packed({**counts, "counts": {f"c{i}": 1 for i in range(17)}}))


def test_snapshots_list_their_items_by_kind():
    graph = SAMPLES[8]
    assert [kind for kind, _ in graph.items()] == ["keyframe", "poses"]
    assert [kind for kind, _ in SAMPLES[9].items()] == ["counts"]


def test_poses_convert_both_ways():
    matrix = pose_from_list(POSE)
    assert matrix.shape == (4, 4) and matrix[0, 3] == 1.5 and matrix[3, 3] == 1.0
    assert pose_to_list(matrix) == POSE


def test_the_camera_model_and_its_wire_form_agree():
    camera = StereoCamera(718.9, 718.9, 607.2, 185.2, 0.537, 1241, 376)
    message = camera.to_message("00")
    assert message == SAMPLES[1]
    assert StereoCamera.from_message(decode(Calibration, message.encode())) == camera


@pytest.mark.parametrize("message", [
    GnssFix("r", 0.0, 91.0, 8.0, 0.0),
    GnssFix("r", 0.0, 49.0, float("nan"), 0.0),
    GnssFix("r", float("inf"), 49.0, 8.0, 0.0),
    GnssFix("r", 0.0, 49.0, 8.0, 1e200),
    ImuSamples("v", [], [], []),
    ImuSamples("v", [0.0], [[0.0, 0.0]], [[0.0, 0.0, 0.0]]),
    ImuSamples("v", [0.0], [[0.0, 0.0, 1e200]], [[0.0, 0.0, 0.0]]),
], ids=lambda m: m.SCHEMA)
def test_sensor_messages_out_of_physical_range_are_refused(message):
    with pytest.raises(MessageError):
        decode(type(message), message.encode())
