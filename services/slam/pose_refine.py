"""Pose refinement that knows how uncertain each stereo depth is: near and far points in one solve.

PnP (``cv2.solvePnPRefineLM``) treats every 3-D point as exact. A stereo point's depth is not: with a
disparity error of ``sigma_d`` pixels its depth errs by ``z^2 / (fx * baseline) * sigma_d`` (0.2 m at 15 m
on KITTI, 1.2 m at 40 m). So the tracker keeps only near points (< 40 baselines, stereo.py), and on a
highway those lie almost all on the road, low in the image and on one plane: yaw then trades against
sideways motion and pitch against height (KITTI 01 clip: 0.14 deg of yaw error per frame, rms, with 4 cm
sideways). Far points (the trees, signs and hills beyond 40 baselines) pin the rotation down; their depth
matters little for it.

Here each point's image residual gets the covariance its depth error implies: ``sigma_px^2 I + g g^T
sigma_z^2``, with ``g`` the image motion per metre of the point's depth along its reference ray. A far
point then constrains the pose fully across its depth direction in the image and hardly along it, which
is what its measurement supports. Gauss-Newton on the 6-dof pose (left-multiplied increments), Huber
weights on the whitened residual, then the inliers re-selected and solved again.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["PoseRefineConfig", "refine_pose", "whitened_errors"]


@dataclass(frozen=True)
class PoseRefineConfig:
    """``enabled``: refine the chosen pose with the keyframe's near inliers and its far points together;
    ``disparity_sigma_px``: the stereo disparity noise a depth's uncertainty derives from (KLT stereo
    matches scatter by ~0.3 px; the rest allows for an offset not fully calibrated); ``pixel_sigma_px``:
    the tracks' noise; ``huber``: the whitened residual from which a point is down-weighted;
    ``outlier``: the whitened residual beyond which it is dropped before the second solve;
    ``iterations``: Gauss-Newton iterations per solve."""

    enabled: bool = True
    disparity_sigma_px: float = 0.5
    pixel_sigma_px: float = 1.0
    huber: float = 2.0
    outlier: float = 3.0
    iterations: int = 8


def _residuals(
    cam_from_ref: np.ndarray, points: np.ndarray, pixels: np.ndarray, K: np.ndarray, depth_sigma: np.ndarray,
    config: PoseRefineConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(residuals (N, 2), Jacobians (N, 2, 6), information (N, 2, 2))`` at ``cam_from_ref``."""
    fx, fy = K[0, 0], K[1, 1]
    rotation = cam_from_ref[:3, :3]
    cam = points @ rotation.T + cam_from_ref[:3, 3]
    z = np.maximum(cam[:, 2], 1e-3)
    projected = np.stack([fx * cam[:, 0] / z + K[0, 2], fy * cam[:, 1] / z + K[1, 2]], axis=1)
    d_pix_d_cam = np.zeros((len(cam), 2, 3))
    d_pix_d_cam[:, 0, 0] = fx / z
    d_pix_d_cam[:, 0, 2] = -fx * cam[:, 0] / z**2
    d_pix_d_cam[:, 1, 1] = fy / z
    d_pix_d_cam[:, 1, 2] = -fy * cam[:, 1] / z**2
    skew = np.zeros((len(cam), 3, 6))  # d cam / d (w, v) for cam <- exp(w) cam + v
    skew[:, 0, 1], skew[:, 0, 2] = cam[:, 2], -cam[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -cam[:, 2], cam[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = cam[:, 1], -cam[:, 0]
    skew[:, :, 3:] = np.eye(3)
    jacobian = d_pix_d_cam @ skew
    ray = points / np.maximum(points[:, 2:3], 1e-6)  # the reference ray per metre of depth
    along = np.einsum("nij,nj->ni", d_pix_d_cam, ray @ rotation.T)  # image motion per metre of depth
    covariance = config.pixel_sigma_px**2 * np.eye(2) + along[:, :, None] * along[:, None, :] * \
        (depth_sigma**2)[:, None, None]
    return pixels - projected, jacobian, np.linalg.inv(covariance)


def whitened_errors(
    cam_from_ref: np.ndarray, points: np.ndarray, pixels: np.ndarray, K: np.ndarray, depth_sigma: np.ndarray,
    config: PoseRefineConfig,
) -> np.ndarray:
    """Each point's residual in standard deviations (Mahalanobis norm under its covariance)."""
    residual, _, information = _residuals(cam_from_ref, points, pixels, K, depth_sigma, config)
    return np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", residual, information, residual), 0.0))


def _solve(
    cam_from_ref: np.ndarray, points: np.ndarray, pixels: np.ndarray, K: np.ndarray, depth_sigma: np.ndarray,
    config: PoseRefineConfig,
) -> np.ndarray:
    pose = cam_from_ref.copy()
    for _ in range(config.iterations):
        residual, jacobian, information = _residuals(pose, points, pixels, K, depth_sigma, config)
        norm = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", residual, information, residual), 1e-12))
        weight = np.where(norm <= config.huber, 1.0, config.huber / norm)
        weighted = information * weight[:, None, None]
        jt_w = np.einsum("nki,nkj->nij", jacobian, weighted)  # J^T W, (N, 6, 2)
        hessian = np.einsum("nij,njk->ik", jt_w, jacobian)
        gradient = np.einsum("nij,nj->i", jt_w, residual)
        try:
            step = np.linalg.solve(hessian + 1e-9 * np.eye(6), gradient)
        except np.linalg.LinAlgError:
            break
        update = np.eye(4)
        update[:3, :3] = cv2.Rodrigues(step[:3])[0]
        update[:3, 3] = step[3:]
        pose = update @ pose
        if np.abs(step).max() < 1e-7:
            break
    return pose


def refine_pose(
    cam_from_ref: np.ndarray, points: np.ndarray, pixels: np.ndarray, K: np.ndarray, fb: float,
    config: PoseRefineConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``cam_from_ref`` (4x4, reference camera -> this camera) on the stereo ``points`` (N, 3,
    reference frame) seen at ``pixels`` (N, 2); ``fb`` (fx * baseline) gives each depth's uncertainty.
    Returns ``(cam_from_ref, inlier mask (N,))``; the input
    pose is returned unchanged when fewer than 6 points remain.

    >>> K = np.array([[700.0, 0, 600], [0, 700.0, 180], [0, 0, 1]])
    >>> rng = np.random.default_rng(1)
    >>> uv = np.column_stack([rng.uniform(50, 1150, 200), rng.uniform(20, 350, 200)])
    >>> z = rng.uniform(5, 80, 200)
    >>> points = np.column_stack([(uv[:, 0] - 600) / 700 * z, (uv[:, 1] - 180) / 700 * z, z])
    >>> truth = np.eye(4); truth[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))[0]; truth[2, 3] = -1.0
    >>> cam = points @ truth[:3, :3].T + truth[:3, 3]
    >>> seen = cam[:, :2] / cam[:, 2:] * 700 + [600, 180]
    >>> pose, inliers = refine_pose(np.eye(4), points, seen, K, 350.0)
    >>> bool(np.abs(pose - truth).max() < 1e-6), int(inliers.sum())
    (True, 200)
    """
    config = config or PoseRefineConfig()
    keep = np.ones(len(points), dtype=bool)
    if len(points) < 6:
        return cam_from_ref, keep
    depth_sigma = points[:, 2] ** 2 / fb * config.disparity_sigma_px
    pose = cam_from_ref
    for _ in range(2):
        pose = _solve(pose, points[keep], pixels[keep], K, depth_sigma[keep], config)
        keep = whitened_errors(pose, points, pixels, K, depth_sigma, config) <= config.outlier
        if keep.sum() < 6:
            return cam_from_ref, np.ones(len(points), dtype=bool)
    return pose, keep
