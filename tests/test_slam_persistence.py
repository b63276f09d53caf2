"""SLAM state on disk and resuming a map after a restart (services/slam/persistence.py, SlamSystem.restore).

Synthetic: the textured street of tests/test_slam_tracking.py (known poses). Real: the KITTI 06 clip, split
in two with frames lost in between (SLAM down), resumed from the store and compared with the uninterrupted
run; skipped when the shared data is absent ($MOPP_SHARED or <repo root>/../shared).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from services.slam.keyframes import Keyframe
from services.slam.persistence import SlamStore, encode_features, optimised_events
from services.slam.resume import ResumeConfig, ResumeError
from services.slam.system import SlamConfig, SlamSystem
from services.slam.tracking import TrackingState
from shared.camera import StereoCamera
from shared.messages import Calibration, KeyframeEvent, LoopEvent, PosesEvent, pose_to_list
from shared.store import MessageStore
from tests.conftest import require_shared
from tests.test_slam_tracking import CAMERA, pose_at, render, stereo_pair

CALIBRATION = Calibration("synthetic", CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, CAMERA.baseline,
                          CAMERA.width, CAMERA.height)


def kitti_mini() -> Path:
    return require_shared("data", "kitti-mini", "sequences", "06").parents[1]


def event_of(kf: Keyframe, keyframes: list[Keyframe]) -> KeyframeEvent:
    """The KeyframeEvent the slam service publishes for ``kf``."""
    prev = next((k for k in keyframes if k.id == kf.prev_id), None)
    return KeyframeEvent(kf.id, kf.frame_index, kf.timestamp, pose_to_list(kf.pose), kf.prev_id,
                         None if prev is None else prev.frame_index, float(kf.distance), "synthetic")


def run_frames(system: SlamSystem, frames: dict[int, tuple[np.ndarray, np.ndarray]], store=None) -> list:
    """Process ``frames`` (index -> stereo pair) in order; persist each keyframe to ``store`` like the service."""
    results = []
    for index in sorted(frames):
        left, right = frames[index]
        result = system.process(index, 0.1 * index, left, right)
        if store is not None and result.keyframe is not None:
            store.save_keyframe(event_of(result.keyframe, system.keyframes), result.keyframe, left, right)
        results.append(result)
    return results


@pytest.fixture(scope="module")
def street() -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {i: stereo_pair(i) for i in list(range(10)) + [13, 14, 15, 16]}


@pytest.fixture(scope="module")
def first_life(street, tmp_path_factory) -> tuple[Path, list[Keyframe]]:
    """Frames 0-9 of the street through a SLAM that persists what it makes (then it is killed)."""
    path = tmp_path_factory.mktemp("slam") / "slam.sqlite"
    store = SlamStore.open(path)
    store.save_calibration(CALIBRATION)
    system = SlamSystem(CAMERA)
    run_frames(system, {i: street[i] for i in range(10)}, store)
    store.close()
    return path, list(system.keyframes)


# ------------------------------------------------------------------------------------------------ store
def test_blobs_are_kept_per_slot_and_survive_reopening(tmp_path):
    store = MessageStore(tmp_path / "s.sqlite")
    assert store.get_blob("features/0") is None
    store.put_blob("features/0", b"one")
    store.put_blob("features/0", b"two")  # replaced
    store.close()
    reopened = MessageStore(tmp_path / "s.sqlite")
    assert reopened.get_blob("features/0") == b"two"
    assert len(reopened) == 0  # blobs are not messages: items() is unchanged


def test_state_round_trip(first_life):
    path, keyframes = first_life
    state = SlamStore.open(path).load()
    assert state.unreadable == 0 and state.calibration == CALIBRATION
    assert [e.id for e in state.events] == [kf.id for kf in keyframes] == list(range(len(keyframes)))
    assert len(keyframes) >= 2
    for want, got, event in zip(keyframes, state.keyframes, state.events):
        assert (got.id, got.frame_index, got.prev_id, got.distance) == (want.id, want.frame_index, want.prev_id,
                                                                       want.distance)
        for name in ("pose", "keypoints", "descriptors", "points_cam", "thumbnail"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        assert event == event_of(want, keyframes)
    last = keyframes[-1].frame_index
    np.testing.assert_array_equal(state.last_left, stereo_pair(last)[0])
    np.testing.assert_array_equal(state.last_right, stereo_pair(last)[1])


def test_loops_and_optimised_poses_are_restored(tmp_path, first_life):
    path, keyframes = first_life
    store = SlamStore(MessageStore(tmp_path / "copy.sqlite"))
    for kf in keyframes:
        store.save_keyframe(event_of(kf, keyframes), kf)
    store.save_loop(LoopEvent(0, 2, pose_to_list(np.eye(4)), 80, 3.0))
    moved = np.eye(4)
    moved[:3, 3] = (1.0, 2.0, 3.0)
    store.save_poses(PosesEvent(1, [1], [pose_to_list(np.eye(4))]))
    store.save_poses(PosesEvent(2, [1], [pose_to_list(moved)]))  # the latest replaces the first
    state = store.load()
    assert [(lp.a, lp.b) for lp in state.loops] == [(0, 2)] and state.poses.version == 2
    events = optimised_events(state)
    assert events[1].pose == pose_to_list(moved)  # receivers get the optimised pose ...
    np.testing.assert_array_equal(state.keyframes[1].pose, keyframes[1].pose)  # ... the SLAM its tracked one
    assert state.last_left is None  # no stereo pair was stored


def test_torn_and_corrupt_keyframes_are_skipped(tmp_path, first_life):
    path, keyframes = first_life
    copy = tmp_path / "torn.sqlite"
    with sqlite3.connect(path) as src, sqlite3.connect(copy) as dst:
        src.backup(dst)
    store = SlamStore.open(copy)
    # killed between writing the next keyframe's features + images and its event:
    ghost = keyframes[-1]
    ghost_next = Keyframe(ghost.id + 1, ghost.frame_index + 1, 0.0, ghost.pose, ghost.keypoints, ghost.descriptors,
                          ghost.points_cam, ghost.thumbnail, 1.0, ghost.id)
    store.store.put_blob(f"features/{ghost_next.id}", encode_features(ghost_next))
    store.store.put_blob("last_images", b"not an archive")
    store.store.put_blob("features/1", b"\x00garbage")
    state = store.load()
    assert [e.id for e in state.events] == [kf.id for kf in keyframes if kf.id != 1]
    assert state.unreadable == 1  # keyframe 1's features; the ghost has no event, so it never existed
    assert state.last_left is None and state.last_right is None  # a pair that is not the last keyframe's


# ------------------------------------------------------------------------------------------------ resume
def resumed_system(path: Path, config: SlamConfig | None = None, camera: StereoCamera = CAMERA) -> SlamSystem:
    """A new SlamSystem continuing the map stored at ``path`` (what a restarted slam service does)."""
    state = SlamStore.open(path).load()
    assert state.unreadable == 0 and state.last_left is not None
    system = SlamSystem(camera, config)
    system.restore(state.keyframes, state.last_left, state.last_right)
    return system


def test_resume_relocalises_and_bridges_the_gap_with_a_straight_line(street, first_life):
    path, before = first_life
    system = resumed_system(path)
    assert system.resuming
    # SLAM was down for frames 10-12 (3 m): the first frame it sees again is 13
    results = run_frames(system, {i: street[i] for i in (13, 14, 15, 16)})
    first = results[0]
    assert first.state is TrackingState.RECOVERED and not system.resuming
    kf = first.keyframe
    last = before[-1]
    assert kf is not None and kf.extra["reason"] == "resumed"
    assert (kf.id, kf.prev_id) == (last.id + 1, last.id)  # ids continue after the stored ones
    assert kf.distance == pytest.approx(np.linalg.norm(kf.pose[:3, 3] - last.pose[:3, 3]))
    assert any("straight line" in w for w in first.warnings), first.warnings
    assert np.linalg.norm(kf.pose[:3, 3] - pose_at(13)[:3, 3]) < 0.15
    assert [r.state for r in results[1:]] == [TrackingState.OK] * 3  # and tracking goes on from there
    assert np.linalg.norm(results[-1].pose[:3, 3] - pose_at(16)[:3, 3]) < 0.3
    assert [k.id for k in system.keyframes] == list(range(len(system.keyframes)))
    odometry = [e for e in system.edges() if e.kind == "odometry"]
    assert (last.id, kf.id, kf.distance) in [(e.a, e.b, e.distance) for e in odometry]


def test_a_place_never_seen_splits_the_map_after_n_failed_frames(first_life):
    path, before = first_life
    system = resumed_system(path, SlamConfig(resume=ResumeConfig(max_failed_frames=3)))
    black = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    # blank frames cannot start a chain, however many fail
    results = run_frames(system, {20 + i: (black, black) for i in range(5)})
    assert all(r.state is TrackingState.LOST and r.keyframe is None for r in results) and system.resuming
    # looking back down the street: textures mirrored, nothing of the last keyframe is seen
    backwards = pose_at(30) @ np.diag([-1.0, 1.0, -1.0, 1.0])
    views = {30 + i: (render(backwards)[0], render(backwards, right=True)[0]) for i in range(3)}
    results = run_frames(system, views)
    assert [r.keyframe is None for r in results] == [True, True, False]
    assert all("relocalisation after a restart failed" in r.warnings[0] for r in results)
    split = results[-1].keyframe
    assert split.extra["reason"] == "new_chain" and split.extra["map_split"]
    assert split.prev_id is None and split.id == before[-1].id + 1
    assert any("map split" in w for w in results[-1].warnings)
    assert not system.resuming


def test_restore_refuses_what_it_cannot_resume_from(street, first_life):
    path, keyframes = first_life
    with pytest.raises(ResumeError, match="at least one keyframe"):
        SlamSystem(CAMERA).restore([])
    shuffled = [keyframes[1], keyframes[0]]
    with pytest.raises(ResumeError, match="ids must increase"):
        SlamSystem(CAMERA).restore(shuffled)
    broken = Keyframe(0, 0, 0.0, np.eye(4), np.zeros((3, 2)), np.zeros((2, 32), np.uint8), np.zeros((3, 3)),
                      np.zeros((20, 64)))
    with pytest.raises(ResumeError, match="descriptors must be uint8"):
        SlamSystem(CAMERA).restore([broken])
    with pytest.raises(ResumeError, match="left image cannot be used"):
        SlamSystem(CAMERA).restore(keyframes, np.zeros((10, 10), np.uint8))
    used = SlamSystem(CAMERA)
    used.process(0, 0.0, *street[0])
    with pytest.raises(ResumeError, match="before the first frame"):
        used.restore(keyframes)


# ------------------------------------------------------------------------------------------------ KITTI
@pytest.fixture(scope="module")
def kitti():
    from shared.kitti import KittiSequence

    seq = KittiSequence.open(kitti_mini(), "06")
    return seq, seq.calibration, {i: seq.read(i) for i in range(len(seq))}


def test_kitti_clip_split_resumed_and_compared_with_the_uninterrupted_run(kitti, tmp_path):
    """Frames 0-24, a kill, frames 25-29 lost (5.5 m driven), frames 30-50 by a SLAM resumed from disk."""
    from services.slam.evaluation import absolute_trajectory_error

    seq, camera, frames = kitti
    whole = SlamSystem(camera)
    uninterrupted = run_frames(whole, frames)
    store = SlamStore.open(tmp_path / "slam.sqlite")
    first = SlamSystem(camera)
    run_frames(first, {i: frames[i] for i in range(25)}, store)
    store.close()
    second = resumed_system(tmp_path / "slam.sqlite", camera=camera)
    results = run_frames(second, {i: frames[i] for i in range(30, len(frames))})

    stored = first.keyframes
    # everything made before the kill is there, identical to the uninterrupted run
    assert [(k.id, k.frame_index) for k in second.keyframes[: len(stored)]] == \
        [(k.id, k.frame_index) for k in whole.keyframes[: len(stored)]]
    for a, b in zip(second.keyframes, whole.keyframes[: len(stored)]):
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)
    resumed = second.keyframes[len(stored)]
    assert resumed.extra["reason"] == "resumed" and resumed.frame_index == 30
    assert resumed.prev_id == stored[-1].id and resumed.id == stored[-1].id + 1
    assert np.linalg.norm(resumed.pose[:3, 3] - uninterrupted[30].pose[:3, 3]) < 0.3
    assert all(r.state is not TrackingState.LOST for r in results)
    ids = [k.id for k in second.keyframes]
    assert ids == list(range(len(ids)))
    # the straight line across the gap is shorter than the path, but this street is straight
    driven = sum(e.distance for e in second.edges())
    assert driven == pytest.approx(sum(e.distance for e in whole.edges()), rel=0.03)
    poses = np.array([r.pose for r in uninterrupted[:25]] + [r.pose for r in results])
    truth = np.array([seq.ground_truth[i] for i in list(range(25)) + list(range(30, len(frames)))])
    assert absolute_trajectory_error(poses, truth).rmse < 0.3

