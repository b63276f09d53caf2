"""SLAM on the real KITTI 06 clip (frames 0-50): accuracy, keyframes, and the CLI's three output files.

Skipped when the shared data is absent ($MOPP_SHARED or <repo root>/../shared).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mopp.slam_offline import main
from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent, path_length
from services.slam.system import SlamRun, run_sequence
from services.slam.tracking import TrackingState
from shared.kitti import KittiSequence, read_poses_file
from tests.conftest import require_shared

ATE_MAX_M = 0.3  # SE(3)-aligned; ORB-SLAM3 stereo got 0.083 m on this clip
DRIFT_MAX_PERCENT = 1.0  # this clip's frame steps look ~1 % long against its ground truth


def kitti_mini() -> Path:
    return require_shared("data", "kitti-mini", "sequences", "06").parents[1]


@pytest.fixture(scope="module")
def sequence() -> KittiSequence:
    return KittiSequence.open(kitti_mini(), "06")


@pytest.fixture(scope="module")
def run(sequence: KittiSequence) -> SlamRun:
    """The whole clip through the front end and the synchronous back end (pose graph + loop closing)."""
    from services.slam.backend import BackendCore

    backend = BackendCore(sequence.calibration)
    return run_sequence(sequence, backend=backend, progress=False)


def test_accuracy_on_the_clip(run: SlamRun, sequence: KittiSequence) -> None:
    assert all(state is TrackingState.OK for state in run.states), run.warnings
    ate = absolute_trajectory_error(run.poses, sequence.ground_truth)
    drift = endpoint_drift_percent(run.poses, sequence.ground_truth)
    assert ate.rmse <= ATE_MAX_M, f"ATE {ate.rmse:.3f} m"
    assert drift <= DRIFT_MAX_PERCENT, f"drift {drift:.2f} %"
    np.testing.assert_allclose(run.poses[0], np.eye(4), atol=1e-9)  # the first keyframe is the origin


def test_keyframes_and_edges(run: SlamRun) -> None:
    keyframes = run.keyframes
    assert 5 <= len(keyframes) <= 40  # ~55 m: one every few metres
    assert [kf.id for kf in keyframes] == list(range(len(keyframes)))
    assert keyframes[0].frame_index == 0 and keyframes[0].distance == 0.0
    assert all(b.frame_index > a.frame_index for a, b in zip(keyframes, keyframes[1:]))
    assert all(len(kf.points_cam) >= 100 for kf in keyframes)
    odometry = [e for e in run.edges if e.kind == "odometry"]
    assert [(e.a, e.b) for e in odometry] == [(k, k + 1) for k in range(len(keyframes) - 1)]
    # edge distances add up to the tracked path length up to the last keyframe
    last = keyframes[-1].frame_index
    assert sum(e.distance for e in odometry) == pytest.approx(path_length(run.tracked_poses[: last + 1]))
    assert not [e for e in run.edges if e.kind == "loop"]  # the clip has no loop


def test_cli_writes_the_three_files(tmp_path: Path, sequence: KittiSequence) -> None:
    out = tmp_path / "out"
    assert main(["--kitti", str(kitti_mini()), "--sequence", "06", "--out", str(out), "--no-progress"]) == 0

    trajectory = read_poses_file(out / "trajectory.txt")
    lines = (out / "trajectory.txt").read_text().splitlines()
    assert len(lines) == 51 and all(len(line.split()) == 12 for line in lines)
    assert absolute_trajectory_error(trajectory, sequence.ground_truth).rmse <= ATE_MAX_M

    rows = [line.split() for line in (out / "keyframes.txt").read_text().splitlines()]
    assert len(rows) >= 5 and all(len(row) == 14 for row in rows)
    assert [int(row[0]) for row in rows] == list(range(len(rows)))
    frame_indices = [int(row[1]) for row in rows]
    assert frame_indices[0] == 0 and frame_indices == sorted(frame_indices)
    for row in rows:  # a keyframe's own frame is re-anchored exactly onto the keyframe's final pose
        pose = np.array([float(v) for v in row[2:]]).reshape(3, 4)
        np.testing.assert_allclose(pose, trajectory[int(row[1])][:3], atol=1e-6)

    csv = (out / "edges.csv").read_text().splitlines()
    assert csv[0] == "kind,a,b,distance"
    edges = [line.split(",") for line in csv[1:]]
    assert all(kind in ("odometry", "loop") for kind, *_ in edges)
    assert sum(kind == "odometry" for kind, *_ in edges) == len(rows) - 1
    assert all(float(distance) > 0 for *_, distance in edges)


def test_cli_range_without_back_end(tmp_path: Path) -> None:
    out = tmp_path / "range"
    args = [
        "--kitti",
        str(kitti_mini()),
        "--sequence",
        "6",
        "--out",
        str(out),
        "--start",
        "10",
        "--end",
        "30",
    ]
    assert main(args + ["--no-loop-closing", "--no-progress"]) == 0
    trajectory = read_poses_file(out / "trajectory.txt")
    assert len(trajectory) == 20
    np.testing.assert_allclose(trajectory[0], np.eye(4), atol=1e-9)
    assert int((out / "keyframes.txt").read_text().split()[1]) == 10  # frame numbers are KITTI's


def test_fast_motion_every_second_frame(sequence: KittiSequence) -> None:
    """Every 2nd frame (~2.4 m per frame, like 85 km/h at 10 Hz): still tracked, a loss at most recovered."""
    from services.slam.system import SlamSystem

    system = SlamSystem(sequence.calibration)
    positions = list(range(0, len(sequence), 2))
    results = [system.process(i, sequence.timestamps[i], *sequence.read(i)) for i in positions]
    assert sum(r.state is not TrackingState.OK for r in results) <= 3
    assert results[-1].state is TrackingState.OK
    run = system.finish()
    assert absolute_trajectory_error(run.poses, sequence.ground_truth[positions]).rmse <= 0.6
