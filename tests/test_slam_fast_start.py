"""Fast starts on the synthetic town: a drive that is at 2-3 m per frame from its first frame.

The poses are KITTI 01's first ~150 m (a highway start, ground truth from ../shared) resampled to a
constant distance per frame, rendered by ``mopp synth``; the SLAM front end must track every frame and
get the first metres right (without a motion prior, the first frames used to come out short).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mopp.synth import cli as synth_cli
from services.slam.evaluation import (
    absolute_trajectory_error,
    endpoint_drift_percent,
    path_length,
    resample_by_distance,
)
from services.slam.system import run_sequence
from shared.kitti import KittiSequence
from tests.conftest import require_shared

FRAMES = 32
JUDGED = 25  # the town ends where the drive ends: the last frames look at its edge, not at the street


@pytest.mark.slow
@pytest.mark.parametrize(
    ("step", "max_ate"),
    # the target, Sim(3) ATE <= 0.1 m, at both speeds (docs/slam.md, "fast starts")
    [(2.0, 0.1), (3.0, 0.1)],
)
def test_fast_start_is_tracked_from_the_first_frame(tmp_path: Path, step: float, max_ate: float) -> None:
    kitti = np.loadtxt(require_shared("data", "kitti-gt", "poses", "01.txt")).reshape(-1, 3, 4)[:200]
    poses_file = tmp_path / "start.txt"
    np.savetxt(poses_file, resample_by_distance(kitti, step, FRAMES).reshape(FRAMES, 12))
    out = tmp_path / "synth"
    assert synth_cli.main(["--poses", str(poses_file), "--out", str(out), "--sequence", "01",
                           "--workers", "1", "--quiet"]) == 0
    seq = KittiSequence.open(out, "01")
    run = run_sequence(seq, progress=False)
    truth, estimate = seq.ground_truth[:JUDGED], run.poses[:JUDGED]
    lost = [i for i, state in enumerate(run.states[:JUDGED]) if state.value != "ok"]
    assert not lost, (lost, [w for _, w in run.warnings if "lost" in w][:3])
    first = path_length(estimate[:6]) / path_length(truth[:6])
    assert abs(first - 1.0) < 0.03, f"first 5 frames travel {first:.3f} x the truth"
    assert endpoint_drift_percent(estimate, truth) < 2.0
    assert absolute_trajectory_error(estimate, truth, with_scale=True).rmse < max_ate


def test_resample_by_distance_gives_a_constant_speed() -> None:
    turn = np.array([np.eye(4) for _ in range(50)])
    for i, pose in enumerate(turn):
        angle = np.radians(2.0 * i)
        pose[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        pose[:3, 3] = [0.0, 0.0, 0.5 * i**1.5]  # accelerating
    out = resample_by_distance(turn, 2.0, 20)
    np.testing.assert_allclose(np.linalg.norm(np.diff(out[:, :, 3], axis=0), axis=1), 2.0, atol=1e-9)
    orthogonality = out[:, :3, :3] @ out[:, :3, :3].transpose(0, 2, 1)
    np.testing.assert_allclose(orthogonality, np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-9)
    with pytest.raises(ValueError, match="long"):
        resample_by_distance(turn, 100.0, 20)
