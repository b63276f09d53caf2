"""The services' bus-free state objects, driven directly (no Zenoh): what they send, keep and recover.

The sink is a plain list that records ``send(key, message)``, the interface the runtime implements with
real publishers (covered against a real router in tests/test_runtime.py and the integration tests).
"""

from __future__ import annotations

import logging

import pytest

from services.detector.counting import GroundPlane
from services.detector.detect import Detection
from services.detector.state import DetectorSettings, DetectorState
from services.slam.live import LiveSlam
from shared import keys
from shared.messages import Calibration, EndOfSequence, KeyframeEvent, LoopEvent, PosesEvent, StereoFrame
from shared.runtime import Stats
from shared.store import MessageStore

POSE = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0]
LOG = logging.getLogger("test.states")


class Sink:
    """Records what a state object sends; ``listeners`` is what ``has_listeners`` answers."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, object]] = []
        self.listeners = True

    def send(self, key: str, message) -> None:
        self.sent.append((key, message))

    def has_listeners(self, key: str) -> bool:
        return self.listeners


def keyframe(i: int, frame: int) -> KeyframeEvent:
    prev = (i - 1, frame - 10) if i else (None, None)
    return KeyframeEvent(i, frame, frame / 10, POSE, prev[0], prev[1], 1.0 if i else 0.0)


def car(score: float = 0.9) -> Detection:
    return Detection("car", score, (100.0, 100.0, 180.0, 150.0))


def detector(store: MessageStore | None, sink: Sink) -> DetectorState:
    return DetectorState(DetectorSettings(classes=("car",)), sink, Stats(), LOG, store)


def test_detector_state_closes_an_edge_once_its_frames_are_in_and_recovers_after_a_restart(tmp_path):
    sink, store = Sink(), MessageStore(tmp_path / "detector.sqlite")
    state = detector(store, sink)
    state.on_keyframe(keyframe(0, 0))
    state.on_keyframe(keyframe(1, 10))
    for index in range(11):
        state.on_detections(index, [car()])
    [(key, counts)] = sink.sent
    assert key == keys.detector_edge(0, 1) and counts.counts == {"car": 1} and counts.last_frame == 10
    assert state.snapshot().items()[0][0] == "counts"

    # a restarted detector: the count comes back from disk, counting resumes after frame 10
    again_sink = Sink()
    again = detector(MessageStore(tmp_path / "detector.sqlite"), again_sink)
    assert again.recovered.applied == 1 and set(again.published) == {(0, 1)}
    again.on_keyframe(keyframe(1, 10))  # SLAM republishes: the edge is not counted twice
    again.on_keyframe(keyframe(2, 20))
    again.on_end(EndOfSequence("s", 21, 20))
    assert [key for key, _ in again_sink.sent] == [keys.detector_edge(1, 2)]
    assert again_sink.sent[0][1].frames_skipped == 10  # frames 11..20 were never seen by this detector
    # the published end and the one asked for after a restart can both arrive: the last edges close once
    again.on_end(EndOfSequence("s", 21, 20))
    assert len(again_sink.sent) == 1 and again.ended


def test_live_slam_republishes_its_map_when_keyframes_have_listeners_again():
    sink = Sink()
    slam = LiveSlam(sink, Stats(), LOG)
    slam.keyframes = {0: keyframe(0, 0), 1: keyframe(1, 10)}
    slam.loops = [LoopEvent(0, 1, POSE, 80, 1.0)]
    slam.poses = PosesEvent(1, [0, 1], [POSE, POSE])
    slam.check_listeners()
    assert sink.sent == []  # listeners all along: nothing to resend
    sink.listeners = False
    slam.check_listeners()  # the router went away
    sink.listeners = True
    slam.check_listeners()  # ... and is back: the whole map goes out again, keyframes in id order first
    assert [key for key, _ in sink.sent] == [keys.SLAM_KEYFRAME, keys.SLAM_KEYFRAME, keys.SLAM_LOOP,
                                             keys.SLAM_POSES]
    assert [m.id for k, m in sink.sent if k == keys.SLAM_KEYFRAME] == [0, 1]
    assert slam.stats.counters["listeners_returned"] == 1
    assert slam.snapshot().items()[-1][0] == "poses"


def test_the_detectors_height_check_follows_the_calibration_and_the_band_top():
    state = DetectorState(DetectorSettings(classes=("car", "truck"), rows=(0.27, 1.0)), Sink(), Stats(), LOG)
    assert state.pipeline.counter.ground is None  # no horizon, no camera height: no height check, no guess
    state.on_calibration(Calibration("wide", 1000.0, 1000.0, 640.0, 352.5, 0.5, 1280, 720, camera_height=1.4))
    assert state.pipeline.counter.ground == GroundPlane(352.5, 1.4, 720, 194.0)  # round(0.27 * 720)
    assert state.band == (0.27, 1.0)  # --rows overrides the band rule
    frame = StereoFrame("wide", 0, 0.0, 1280, 720, bytes(1280 * 720), bytes(1280 * 720))
    assert state.frame_problem(frame) is None
    assert state.pipeline.counter.ground.image_rows == 720
    whole = DetectorState(DetectorSettings(classes=("car",)), Sink(), Stats(), LOG)
    assert whole.pipeline.counter.ground is None
    whole.on_calibration(Calibration("00", 718.9, 718.9, 607.2, 185.2, 0.537, 1241, 376))
    assert whole.pipeline.counter.ground is None  # a source that does not know its camera's height
    told = DetectorState(DetectorSettings(classes=("car",), camera_height=1.65), Sink(), Stats(), LOG)
    told.on_calibration(Calibration("00", 718.9, 718.9, 607.2, 185.2, 0.537, 1241, 376))
    assert told.pipeline.counter.ground == GroundPlane(185.2, 1.65, 376, 0.0)
    assert told.band is None  # KITTI's 3.3:1 frame fills 256x832 whole: the band rule keeps the whole image


def test_the_detectors_band_follows_the_horizon_of_a_16_9_camera():
    state = DetectorState(DetectorSettings(classes=("car", "truck")), Sink(), Stats(), LOG)
    state.on_calibration(Calibration("wide", 1400.0, 1400.0, 800.0, 450.0, 0.5, 1600, 900, camera_height=1.5))
    assert state.band is None  # the frames' size is not known yet
    frame = StereoFrame("wide", 0, 0.0, 1600, 900, bytes(1600 * 900), bytes(1600 * 900))
    assert state.frame_problem(frame) is None
    rows = 1600 * 256 / 832  # fills 256x832 at its width-limited scale
    top = 450.0 - rows * (2.5 - 1.5) / 2.5
    assert state.band == pytest.approx((top / 900, (top + rows) / 900))
    assert state.pipeline.counter.ground == GroundPlane(450.0, 1.5, 900, float(round(top)))
    assert state.report()["band"] == [round(v, 4) for v in state.band]


def test_live_slam_answers_its_places_in_pages_after_a_keyframe():
    import numpy as np

    from services.slam.places import HeldPlace
    from shared.messages import PlaceDescriptor, decode

    slam = LiveSlam(Sink(), Stats(), LOG)
    kp, desc = np.zeros((40, 2), np.float32), np.zeros((40, 32), np.uint8)
    slam.places = {i: HeldPlace(kp, desc, np.ones((40, 3), np.float32), 10 * i) for i in (4, 0, 2, 7)}

    def page(after: int, limit: int) -> list[int]:
        return [decode(PlaceDescriptor, p).keyframe for p in slam.places_snapshot(after, limit).places]

    assert page(-1, 500) == [0, 2, 4, 7]  # in id order, whatever order they were held in
    assert page(-1, 2) == [0, 2] and page(2, 2) == [4, 7] and page(7, 2) == []  # the asker pages on the last id
