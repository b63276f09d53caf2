"""Any stereo camera: thresholds that derive from the camera, and the synthetic town drawn with another rig."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mopp.synth.cli import main as synth_main
from mopp.synth.cli import parse_camera
from mopp.synth.writer import SynthError
from services.slam.evaluation import absolute_trajectory_error
from services.slam.stereo import StereoConfig, disparity_ceiling, match_stereo_klt
from services.slam.system import run_sequence
from shared.kitti import KittiSequence


def textured_pair(disparity: int) -> tuple[np.ndarray, np.ndarray]:
    noise = cv2.GaussianBlur(np.random.default_rng(0).uniform(0, 255, (200, 600)).astype(np.float32), (0, 0), 3)
    left = cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return left, np.roll(left, -disparity, axis=1)  # every left pixel u is at u - disparity on the right


def test_the_disparity_ceiling_is_a_depth_in_baselines_whatever_the_focal_length() -> None:
    config = StereoConfig()
    for fx in (436.0, 718.856, 2000.0):  # EuRoC rectified, KITTI, a long lens
        assert fx / disparity_ceiling(config, fx) == pytest.approx(config.min_depth_baselines)
    # the same 12 px match is a point 4 baselines away for a 50 px lens (refused), 60 for KITTI's (kept)
    left, right = textured_pair(12)
    points = np.array([[200.0 + 10 * i, 100.0] for i in range(10)], np.float32)
    for fx, kept in ((50.0, 0), (718.856, 10)):
        disparity, valid = match_stereo_klt(left, right, points, config, fx)
        assert np.allclose(disparity, 12.0, atol=0.2) and int(valid.sum()) == kept


def test_the_synthetic_town_stands_on_the_ground_of_any_camera_height() -> None:
    from mopp.synth.route import named_route
    from mopp.synth.town import TownError, generate_town

    default = generate_town(named_route("short"), seed=3)
    low = generate_town(named_route("short"), seed=3, camera_height=1.2)  # a small robot's camera
    assert low.camera_height == 1.2 and [o.position[1] for o in low.objects] == [1.2] * len(low.objects)
    assert {o.position[1] for o in default.objects} == {default.camera_height}
    assert [o.position[::2] for o in low.objects] == [o.position[::2] for o in default.objects]
    with pytest.raises(TownError, match="camera_height"):
        generate_town(named_route("short"), camera_height=0.0)


def test_a_malformed_synthetic_camera_is_one_clear_line(capsys) -> None:
    assert parse_camera("500, 0.3, 800x400").cx == pytest.approx(399.5)
    for bad in ("500,0.3", "500,0.3,800", "f,0.3,800x400", "500,0,800x400", "500,0.3,8x8", "nan,0.3,800x400"):
        with pytest.raises(SynthError, match="--camera"):
            parse_camera(bad)
    assert synth_main(["--out", "/nonexistent/never", "--camera", "500,0.3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mopp synth: --camera") and err.count("\n") == 1


@pytest.mark.slow
def test_slam_tracks_the_synthetic_town_drawn_with_another_rig(tmp_path: Path) -> None:
    # Not KITTI's camera: another focal length, baseline, image size and principal point. The same code
    # runs with no KITTI default anywhere: the rig reaches SLAM only through the rendered calib.txt.
    result = subprocess.run([sys.executable, "-m", "mopp.cli", "synth", "--out", str(tmp_path), "--route", "short",
                             "--frames", "30", "--camera", "500,0.3,800x400", "--quiet"],
                            capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr
    seq = KittiSequence.open(tmp_path, "00")
    camera = seq.calibration
    assert (camera.fx, camera.baseline, camera.width, camera.height) == pytest.approx((500.0, 0.3, 800, 400))
    assert seq.read(0)[0].shape == (400, 800)
    run = run_sequence(seq, progress=False)
    assert all(state.value == "ok" for state in run.states)
    assert absolute_trajectory_error(run.poses, seq.ground_truth).rmse < 0.2
