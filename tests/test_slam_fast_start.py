"""Fast starts on the synthetic town: a drive that is at 2-3 m per frame from its first frame.

The poses are KITTI 01's first ~150 m (a highway start, ground truth from ../shared) resampled to a
constant distance per frame, rendered by ``mopp synth``; the SLAM front end must track every frame and
get the first metres right (without a motion prior, the first frames used to come out short).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from mopp.synth import cli as synth_cli
from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent, path_length
from services.slam.system import run_sequence
from shared.kitti import KittiSequence
from tests.conftest import require_shared

FRAMES = 32
JUDGED = 25  # the town ends where the drive ends: the last frames look at its edge, not at the street


def resample_by_distance(poses: np.ndarray, step: float, count: int) -> np.ndarray:
    """``count`` poses ``step`` metres apart along the path of (N, 3, 4) ``poses`` (positions linear,
    rotations by slerp); returns (count, 3, 4)."""
    positions = poses[:, :, 3]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    wanted = step * np.arange(count)
    if wanted[-1] > travelled[-1]:
        raise ValueError(f"path is {travelled[-1]:.0f} m, need {wanted[-1]:.0f} m")
    rotations = Slerp(travelled, Rotation.from_matrix(poses[:, :, :3]))(wanted).as_matrix()
    centres = np.stack([np.interp(wanted, travelled, positions[:, j]) for j in range(3)], axis=1)
    return np.concatenate([rotations, centres[:, :, None]], axis=2)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("step", "max_ate"),
    # 2 m/frame meets the target (Sim3 ATE <= 0.1 m); 3 m/frame reaches ~0.27 m today (see
    # docs/slam.md): the bound guards what is reached, it is not the target.
    [(2.0, 0.1), (3.0, 0.3)],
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
