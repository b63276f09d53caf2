"""Trajectory accuracy: ATE after SE(3) Umeyama alignment, end-point drift, relative pose errors.

All functions take (N, 4, 4) camera-to-world pose arrays of the same frames (estimate, ground truth) and
never read files. Definitions:

- ATE (absolute trajectory error, Sturm et al., IROS 2012): RMSE of the position differences after the
  least-squares rigid alignment of the estimate onto the ground truth (Umeyama, "Least-squares estimation
  of transformation parameters between two point patterns", TPAMI 1991), optionally with scale (Sim(3)).
- End-point drift: both trajectories re-based to start at their first pose (no alignment), the distance
  between their last positions as % of the ground-truth path length.
- RPE (relative pose error): for frame pairs ``(i, i + delta)`` the error of the estimated relative motion.
- Segment errors (KITTI devkit style, Geiger et al. CVPR 2012): for segments of given path lengths, the
  translation error in % of the length and rotation error in deg/m, averaged.

:func:`resample_by_distance` makes test drives at a chosen constant speed out of a recorded one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "AteResult",
    "umeyama_alignment",
    "absolute_trajectory_error",
    "endpoint_drift_percent",
    "path_length",
    "relative_pose_errors",
    "segment_errors",
    "resample_by_distance",
]


def _check_pair(estimate: np.ndarray, ground_truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est, gt = np.asarray(estimate, dtype=np.float64), np.asarray(ground_truth, dtype=np.float64)
    for name, poses in (("estimate", est), ("ground truth", gt)):
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"{name} must be (N, 4, 4) poses, got shape {poses.shape}")
    if len(est) != len(gt):
        raise ValueError(f"estimate has {len(est)} poses but ground truth has {len(gt)}")
    if len(est) < 2:
        raise ValueError("need at least 2 poses")
    return est, gt


def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` minimising ``sum ||target_i - (s R source_i + t)||^2`` (Umeyama 1991).

    ``source``, ``target``: (N, 3) corresponding points, N >= 3 and not all collinear for a unique R.
    Returns the 3x3 rotation, the 3-vector translation and the scale (1.0 when ``with_scale`` is False).
    """
    src, dst = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"need two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"need at least 3 points to align, got {len(src)}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    covariance = dst_c.T @ src_c / len(src)
    u, d, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:  # reflection: flip the least significant axis
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = 1.0
    if with_scale:
        variance = (src_c**2).sum() / len(src)
        scale = float(np.trace(np.diag(d) @ sign) / variance)
    translation = mu_dst - scale * rotation @ mu_src
    return rotation, translation, scale


@dataclass(frozen=True)
class AteResult:
    """ATE statistics (metres) and the alignment used (``aligned`` False: raw positions)."""

    rmse: float
    mean: float
    median: float
    max: float
    aligned: bool
    with_scale: bool
    rotation: np.ndarray
    translation: np.ndarray
    scale: float


def absolute_trajectory_error(
    estimate: np.ndarray, ground_truth: np.ndarray, align: bool = True, with_scale: bool = False
) -> AteResult:
    """ATE of the positions after SE(3) (Sim(3) with ``with_scale``) alignment of estimate onto truth.

    Parameters
    ----------
    estimate, ground_truth : numpy.ndarray
        (N, 4, 4) camera-to-world poses of the same N >= 2 frames.
    align : bool
        Align the estimate onto the truth first (Umeyama); False compares the raw positions.
    with_scale : bool
        Also fit a scale (Sim(3)), for monocular estimates; stereo SLAM has metric scale.

    Returns
    -------
    AteResult
        RMSE, mean, median and max position error in metres, and the alignment used.

    Raises
    ------
    ValueError
        For arrays that are not (N, 4, 4), of different lengths, or shorter than two poses.

    Examples
    --------
    A drive 10 m along x, estimated in a frame turned 90 degrees and moved: after alignment the error is 0.

    >>> truth = np.tile(np.eye(4), (5, 1, 1)); truth[:, 0, 3] = np.linspace(0.0, 10.0, 5)
    >>> turn = np.array([[0.0, -1, 0, 3], [1, 0, 0, -2], [0, 0, 1, 0], [0, 0, 0, 1]])
    >>> estimate = turn @ truth
    >>> round(absolute_trajectory_error(estimate, truth).rmse, 9)
    0.0
    >>> round(absolute_trajectory_error(estimate, truth, align=False).rmse, 2)  # raw positions are far off
    6.16
    """
    est, gt = _check_pair(estimate, ground_truth)
    p_est, p_gt = est[:, :3, 3], gt[:, :3, 3]
    rotation, translation, scale = np.eye(3), np.zeros(3), 1.0
    if align:
        rotation, translation, scale = umeyama_alignment(p_est, p_gt, with_scale)
    errors = np.linalg.norm(scale * p_est @ rotation.T + translation - p_gt, axis=1)
    return AteResult(
        rmse=float(np.sqrt(np.mean(errors**2))),
        mean=float(errors.mean()),
        median=float(np.median(errors)),
        max=float(errors.max()),
        aligned=align,
        with_scale=with_scale,
        rotation=rotation,
        translation=translation,
        scale=scale,
    )


def path_length(poses: np.ndarray) -> float:
    """Sum of the distances between consecutive camera centres of (N, 4, 4) poses."""
    positions = np.asarray(poses)[:, :3, 3]
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def _rebase(poses: np.ndarray) -> np.ndarray:
    return np.linalg.inv(poses[0]) @ poses


def endpoint_drift_percent(estimate: np.ndarray, ground_truth: np.ndarray) -> float:
    """Distance between the re-based last positions, in % of the ground-truth path length (no alignment)."""
    est, gt = _check_pair(estimate, ground_truth)
    length = path_length(gt)
    if length <= 0:
        raise ValueError("ground truth path has zero length")
    est, gt = _rebase(est), _rebase(gt)
    return float(100.0 * np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) / length)


def _angle_deg(rotations: np.ndarray) -> np.ndarray:
    cos = (np.trace(rotations, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def relative_pose_errors(
    estimate: np.ndarray, ground_truth: np.ndarray, delta: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """RPE over frame pairs ``(i, i + delta)``: (translation errors m, rotation errors deg), each (M,)."""
    est, gt = _check_pair(estimate, ground_truth)
    if not 1 <= delta < len(est):
        raise ValueError(f"delta must be in [1, {len(est) - 1}], got {delta}")
    rel_est = np.linalg.inv(est[:-delta]) @ est[delta:]
    rel_gt = np.linalg.inv(gt[:-delta]) @ gt[delta:]
    error = np.linalg.inv(rel_gt) @ rel_est
    return np.linalg.norm(error[:, :3, 3], axis=1), _angle_deg(error[:, :3, :3])


def segment_errors(
    estimate: np.ndarray,
    ground_truth: np.ndarray,
    lengths: tuple[float, ...] = (10.0, 20.0, 40.0),
    step: int = 1,
) -> dict[float, tuple[float, float]]:
    """KITTI-style relative errors: ``{length: (mean translation error %, mean rotation error deg/m)}``.

    Segments start every ``step`` frames and end at the first frame whose ground-truth path distance from
    the start reaches the length; lengths with no complete segment are left out. (The KITTI benchmark uses
    lengths 100..800 m and step 10; short clips need short lengths.)
    """
    est, gt = _check_pair(estimate, ground_truth)
    distance = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    result: dict[float, tuple[float, float]] = {}
    for length in lengths:
        trans, rot = [], []
        for first in range(0, len(gt), step):
            last = int(np.searchsorted(distance, distance[first] + length))
            if last >= len(gt):
                break
            error = np.linalg.inv(np.linalg.inv(gt[first]) @ gt[last]) @ (
                np.linalg.inv(est[first]) @ est[last]
            )
            trans.append(100.0 * np.linalg.norm(error[:3, 3]) / length)
            rot.append(float(_angle_deg(error[None, :3, :3])[0]) / length)
        if trans:
            result[length] = (float(np.mean(trans)), float(np.mean(rot)))
    return result


def resample_by_distance(poses: np.ndarray, step: float, count: int) -> np.ndarray:
    """``count`` poses ``step`` metres apart along the path of (N, 3, 4) or (N, 4, 4) ``poses``: positions
    interpolated linearly in the distance travelled, rotations by slerp. Returns (count, 3, 4).

    Raises ValueError when the path is shorter than ``step * (count - 1)``.
    """
    from scipy.spatial.transform import Rotation, Slerp

    poses = np.asarray(poses, dtype=np.float64)[:, :3, :]
    positions = poses[:, :, 3]
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    wanted = step * np.arange(count)
    if wanted[-1] > travelled[-1]:
        raise ValueError(f"the path is {travelled[-1]:.0f} m long, {wanted[-1]:.0f} m are needed")
    rotations = Slerp(travelled, Rotation.from_matrix(poses[:, :, :3]))(wanted).as_matrix()
    centres = np.stack([np.interp(wanted, travelled, positions[:, j]) for j in range(3)], axis=1)
    return np.concatenate([rotations, centres[:, :, None]], axis=2)
