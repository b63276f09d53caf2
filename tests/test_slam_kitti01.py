"""SLAM on the real KITTI 01 clip (a highway, frames 0-50) and the disparity-offset self-calibration.

The clip's 00-02 calibration measures disparities ~1-1.5 px short: without the offset every depth is too
long and the trajectory came out 3.8 % long (Sim(3) scale 0.962, SE(3) ATE 0.62 m, drift 3.0 %, front end
alone). Skipped when the shared data is absent ($MOPP_SHARED or <repo root>/../shared).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.slam.disparity_offset import DisparityOffset, DisparityOffsetConfig, estimate_disparity_offset
from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent
from services.slam.stereo import OrbExtractor, StereoConfig, extract_stereo_features
from services.slam.system import SlamConfig, SlamSystem
from services.slam.tracking import TRACKER_PRESETS, TrackerConfig, TrackingState
from shared.kitti import KittiSequence
from tests.conftest import require_shared

K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
FB = 700.0 * 0.5  # fx * baseline


def _scene(rng: np.random.Generator, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    uv = np.column_stack([rng.uniform(50, 1150, n), rng.uniform(120, 360, n)])
    disparity = FB / rng.uniform(5.0, 60.0, n)
    return uv, disparity


def _seen(uv: np.ndarray, disparity: np.ndarray, cam_from_ref: np.ndarray) -> np.ndarray:
    z = FB / disparity
    points = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z])
    cam = points @ cam_from_ref[:3, :3].T + cam_from_ref[:3, 3]
    return cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def _turning_motion() -> np.ndarray:
    motion = np.eye(4)
    angle = np.radians(2.0)
    motion[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    motion[:3, 3] = [0.05, 0.0, -1.2]
    return motion


def test_offset_recovered_with_noise_and_outliers() -> None:
    rng = np.random.default_rng(3)
    uv, true_disparity = _scene(rng)
    motion = _turning_motion()
    seen = _seen(uv, true_disparity, motion) + rng.normal(0, 0.3, (len(uv), 2))
    seen[:40] += rng.uniform(-30, 30, (40, 2))  # slid tracks / moving cars
    measured = true_disparity - 1.2 + rng.normal(0, 0.1, len(uv))
    result = estimate_disparity_offset(uv, measured, seen, np.eye(4) @ motion, K, FB)
    assert result is not None
    offset, sigma, used = result
    assert offset == pytest.approx(1.2, abs=0.1)
    assert 0 < sigma < 0.1
    assert 330 <= used <= 370  # the 40 outliers dropped, nearly all the rest kept


def test_offset_not_shown_by_one_depth() -> None:
    """With every point at the same disparity the offset is a change of scale: the pair is refused."""
    offset = DisparityOffset(DisparityOffsetConfig(min_points=10))
    assert not offset.usable(np.full(100, 20.0), translation_m=1.0)
    assert not offset.usable(np.linspace(5, 60, 100), translation_m=0.1)  # too little motion
    assert offset.usable(np.linspace(5, 60, 100), translation_m=1.0)


def test_running_offset_weights_and_refuses() -> None:
    offset = DisparityOffset(DisparityOffsetConfig(min_estimates=2, max_estimates=3, max_offset_px=3.0,
                                                   max_sigma_px=0.5))
    assert offset.add(1.0, 0.1)
    assert offset.value == 0.0  # not enough estimates yet
    assert not offset.add(5.0, 0.1)  # beyond max_offset_px: a failed fit
    assert not offset.add(1.0, 0.6)  # beyond max_sigma_px: the pair barely shows the offset
    assert not offset.add(None)
    assert offset.add(1.2, 0.2)
    assert offset.value == pytest.approx((1.0 / 0.01 + 1.2 / 0.04) / (1 / 0.01 + 1 / 0.04))
    assert offset.wants_more
    offset.add(1.0, 0.1)
    assert not offset.wants_more
    assert DisparityOffset(DisparityOffsetConfig(enabled=False), [1.0, 1.1, 0.9], [0.1] * 3).value == 0.0
    # scattered around zero (a well rectified rig): not told from zero, not applied
    assert DisparityOffset(DisparityOffsetConfig(), [0.0, -0.04, 0.12, 0.27, 0.04], [0.08] * 5).value == 0.0


def kitti01() -> KittiSequence:
    root = require_shared("data", "kitti-mini", "sequences", "01").parents[1]
    return KittiSequence.open(root, "01")


def test_stereo_features_apply_the_offset() -> None:
    seq = kitti01()
    left, right = seq.read(0)
    extractor = OrbExtractor()
    config = StereoConfig(max_depth_baselines=0.0)
    plain = extract_stereo_features(left, right, seq.calibration, extractor, config)
    shifted = extract_stereo_features(left, right, seq.calibration, extractor, config, disparity_offset=1.0)
    np.testing.assert_array_equal(plain.disparity, shifted.disparity)  # kept as measured
    expected = seq.calibration.fx * seq.calibration.baseline / (plain.disparity + 1.0)
    np.testing.assert_allclose(shifted.points_cam[:, 2], expected)


def _step_rotation_errors_deg(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N - 1, 3) rotation error of each frame-to-frame step, as a rotation vector in degrees (camera
    axes: pitch, yaw, roll)."""
    errors = []
    for i in range(1, len(poses)):
        error = np.linalg.inv(np.linalg.inv(truth[i - 1]) @ truth[i]) @ (np.linalg.inv(poses[i - 1]) @ poses[i])
        errors.append(np.degrees(cv2.Rodrigues(error[:3, :3])[0].ravel()))
    return np.array(errors)


def test_highway_clip_shape_scale_and_drift() -> None:
    """Front end alone (deterministic), the ``accurate`` tracker preset. Before the affine KLT and the
    near + far refinement (commit 53a5ecd; the ``fast`` preset now): Sim(3) ATE 0.228 m, yaw error per
    step 0.139 deg rms, scale 1.013, drift 2.14 %; accurate: 0.107 m, 0.040 deg, 0.986,
    1.64 % (the scale now rests on the disparity offset alone: docs/slam.md, "the highway clip").
    Before the offset: scale 0.962, SE(3) ATE 0.623 m, drift 3.02 %."""
    seq = kitti01()
    system = SlamSystem(seq.calibration, SlamConfig(tracker=TrackerConfig.preset("accurate")))
    for i in range(len(seq)):
        left, right = seq.read(i)
        system.process(int(seq.frame_indices[i]), float(seq.timestamps[i]), left, right)
    run = system.finish()
    assert all(state is TrackingState.OK for state in run.states), run.warnings
    offset = system.tracker.disparity_offset
    assert 0.8 <= offset.value <= 2.0, offset.estimates
    truth = np.asarray(seq.ground_truth)
    sim3 = absolute_trajectory_error(run.poses, truth, with_scale=True)
    assert sim3.rmse <= 0.15, f"Sim(3) ATE {sim3.rmse:.3f} m"
    yaw_rms = float(np.sqrt(np.mean(_step_rotation_errors_deg(run.poses, truth)[:, 1] ** 2)))
    assert yaw_rms <= 0.09, f"yaw error per step {yaw_rms:.3f} deg rms"
    assert abs(sim3.scale - 1.0) <= 0.04, f"Sim(3) scale {sim3.scale:.3f}"
    assert endpoint_drift_percent(run.poses, truth) <= 3.0


def test_the_command_line_offers_the_tracker_presets() -> None:
    """``--tracker`` (services/slam/options.py, kept free of OpenCV for --help) names exactly the presets."""
    from services.slam import options

    assert options.TRACKER_PRESETS == TRACKER_PRESETS
    assert options.parser().parse_args(["--tracker", "accurate"]).tracker == "accurate"
    assert options.parser().parse_args([]).tracker == "fast"
    for name in TRACKER_PRESETS:
        TrackerConfig.preset(name)
