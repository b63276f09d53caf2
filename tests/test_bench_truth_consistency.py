"""The ground-truth consistency check (bench/slam_truth_consistency.py): it must tell a ground truth that
disagrees with the images from one that agrees, and find by how much."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.slam_truth_consistency import (
    image_consistent_trajectory,
    repeated_truth_runs,
    step_consistency,
    step_tracks,
)
from services.slam.keyframes import Keyframe

K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])


def _motion(yaw_deg: float, forward: float = 3.0, sideways: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec([0.0, np.radians(yaw_deg), 0.0]).as_matrix()
    pose[:3, 3] = [sideways, 0.0, forward]
    return pose


def _tracks(motion: np.ndarray, rng: np.random.Generator, n: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """Pixels in camera a and b (b = a @ motion) of points 6-70 m ahead, with 0.2 px of tracking noise."""
    depth = rng.uniform(6.0, 70.0, n)
    pixels_a = np.column_stack([rng.uniform(50, 1150, n), rng.uniform(60, 340, n)])
    points_a = np.c_[(pixels_a - K[:2, 2]) / K[0, 0], np.ones(n)] * depth[:, None]
    points_b = (points_a - motion[:3, 3]) @ motion[:3, :3]  # x_b = R^T (x_a - t)
    pixels_b = points_b[:, :2] / points_b[:, 2:3] * K[0, 0] + K[:2, 2]
    return pixels_a, pixels_b + rng.normal(0.0, 0.2, pixels_b.shape)


def test_a_truth_turned_against_the_images_is_found_and_measured() -> None:
    rng = np.random.default_rng(3)
    actual = _motion(0.2)
    pixels_a, pixels_b = _tracks(actual, rng)
    wrong = step_consistency(pixels_a, pixels_b, K, _motion(0.6))  # a "ground truth" 0.4 deg off in yaw
    assert wrong.rotation_deg[1] == pytest.approx(-0.4, abs=0.02)
    assert wrong.median_px_truth > 1.0 and wrong.median_px_fit < 0.3
    right = step_consistency(pixels_a, pixels_b, K, actual)
    assert np.abs(right.rotation_deg).max() < 0.02
    assert right.median_px_truth == pytest.approx(right.median_px_fit, abs=0.02)
    # with the direction of travel free as well, a truth off in yaw and in direction is put right in both
    free = step_consistency(pixels_a, pixels_b, K, _motion(0.6, sideways=0.03), free_direction=True)
    assert free.rotation_deg[1] == pytest.approx(-0.4, abs=0.05)
    assert free.median_px_fit < 0.3


def test_the_image_consistent_trajectory_chains_the_fitted_steps() -> None:
    truth = np.array([np.eye(4), _motion(1.0), _motion(1.0) @ _motion(1.0)])
    steps = [np.linalg.inv(a) @ b for a, b in zip(truth[:-1], truth[1:])]
    assert image_consistent_trajectory(truth, steps) == pytest.approx(truth)
    with pytest.raises(ValueError):
        image_consistent_trajectory(truth, steps[:1])


def test_the_tracks_of_a_step_are_the_near_and_far_ones_from_that_reference() -> None:
    near, far = np.arange(20.0).reshape(10, 2), 100.0 + np.arange(8.0).reshape(4, 2)
    reference = Keyframe(4, 10, 1.0, np.eye(4), near.astype(np.float32), np.zeros((10, 32), np.uint8),
                         np.ones((10, 3)), np.zeros((20, 64), np.float32), extra={"far": (far, np.ones((4, 3)))})
    keyframe = Keyframe(5, 12, 1.2, np.eye(4), near.astype(np.float32), np.zeros((10, 32), np.uint8),
                        np.ones((10, 3)), np.zeros((20, 64), np.float32), prev_id=4)
    keyframe.extra["tracked_from"] = (4, np.array([1, 3]), near[[1, 3]] + 1.0)
    keyframe.extra["far_tracked_from"] = (4, np.array([2]), far[[2]] + 2.0)
    old, new = step_tracks(reference, keyframe)
    assert old == pytest.approx(np.r_[near[[1, 3]], far[[2]]]) and new == pytest.approx(old + [[1], [1], [2]])
    keyframe.extra["far_tracked_from"] = (3, np.array([2]), far[[2]])  # from another reference: not this step's
    assert len(step_tracks(reference, keyframe)[0]) == 2


def test_a_truth_that_repeats_one_motion_is_found() -> None:
    rng = np.random.default_rng(5)
    steps = [_motion(0.04)] * 8 + [_motion(0.04 + rng.normal(0.0, 0.05)) for _ in range(10)] + [_motion(-0.1)] * 5
    truth = np.array([np.eye(4)] + [np.eye(4)] * len(steps))
    for i, step in enumerate(steps):
        truth[i + 1] = truth[i] @ step
    assert repeated_truth_runs(truth) == [(0, 8), (18, 23)]
    assert repeated_truth_runs(truth, min_steps=6) == [(0, 8)]
