"""Self-calibration of a constant stereo disparity offset from the tracked motion.

A rectified pair whose calibration is slightly off (the principal points of the two rectified cameras, or
the rectification itself) measures every disparity short or long by about the same number of pixels,
``d_measured = d_true - offset``. Depth ``fx * baseline / d`` then errs by ``offset / d``: a few percent for
near points, tens of percent for far ones. That cannot be seen in one stereo pair, but it can over a
motion: with the wrong offset, near and far points disagree on how far the camera moved (the depths no
longer belong to one rigid scene). So the offset is estimated jointly with the relative pose of a tracked
frame against its reference keyframe, by least squares on the reprojection errors of the keyframe's points
(their depth from ``fx * baseline / (d + offset)``) in the tracked frame; the scale stays fixed by the
baseline. Measured on KITTI (docs/slam.md, "real highway"): ~1 px on the 01 clip (00-02's calibration),
~0.25 px on the 06 clip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["DisparityOffsetConfig", "DisparityOffset", "estimate_disparity_offset"]


@dataclass(frozen=True)
class DisparityOffsetConfig:
    """``enabled``: estimate and apply the offset. A frame pair is used when the camera moved at least
    ``min_translation_m`` from the keyframe (the offset is seen through parallax) and at least
    ``min_points`` points were tracked whose disparities spread by ``min_spread`` (90th over 10th
    percentile: with one disparity the offset is the same as a change of scale, which the baseline fixes).
    The offset applied is the inverse-variance weighted mean of the pair estimates once there are
    ``min_estimates`` of them, and only when it differs from zero by ``significance`` standard errors
    (from the scatter of the pair estimates, which model errors dominate): an offset that cannot be told
    from zero (a well rectified rig, e.g. the synthetic drives: 0.03 +- 0.04 px) is not applied, since
    even a 0.03 px change moves keyframe decisions on a short clip. Estimation stops after
    ``max_estimates``. Estimates beyond ``max_offset_px`` are refused (not a
    calibration error but a failed fit). ``outlier_px``: tracks this far off after a first fit are dropped
    before the second (moving cars, slid KLT tracks). ``max_sigma_px``: a pair estimate with a larger
    standard error is refused (none by default; the ``accurate`` tracker preset, whose tracks do not slide,
    takes pairs from a 2x spread and refuses those over 0.5 px: services/slam/tracking.py)."""

    enabled: bool = True
    min_translation_m: float = 0.5
    min_points: int = 60
    min_spread: float = 3.0
    min_estimates: int = 3
    max_estimates: int = 30
    max_offset_px: float = 3.0
    max_sigma_px: float = float("inf")
    outlier_px: float = 2.0
    significance: float = 3.0


def _project(params: np.ndarray, uv_ref: np.ndarray, disparity: np.ndarray, K: np.ndarray,
             fb: float) -> np.ndarray:
    """Pixels in the current frame of the keyframe points for ``params`` = (rvec 3, tvec 3, offset)."""
    return _project_with_jacobian(params, uv_ref, disparity, K, fb)[0]


def _project_with_jacobian(
    params: np.ndarray, uv_ref: np.ndarray, disparity: np.ndarray, K: np.ndarray, fb: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(pixels (N, 2), d pixels / d (rotation increment, tvec, offset) (N, 2, 7))``; the rotation
    increment is applied on the left, ``R <- exp(w) R``."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    corrected = np.maximum(disparity + params[6], 1e-3)
    z = fb / corrected
    ray = np.stack([(uv_ref[:, 0] - cx) / fx, (uv_ref[:, 1] - cy) / fy, np.ones(len(uv_ref))], axis=1)
    rotated = (ray * z[:, None]) @ cv2.Rodrigues(params[:3])[0].T
    cam = rotated + params[3:6]
    depth = np.maximum(cam[:, 2], 1e-3)
    pixels = np.stack([fx * cam[:, 0] / depth + cx, fy * cam[:, 1] / depth + cy], axis=1)
    d_pix_d_cam = np.zeros((len(cam), 2, 3))
    d_pix_d_cam[:, 0, 0] = fx / depth
    d_pix_d_cam[:, 0, 2] = -fx * cam[:, 0] / depth**2
    d_pix_d_cam[:, 1, 1] = fy / depth
    d_pix_d_cam[:, 1, 2] = -fy * cam[:, 1] / depth**2
    skew = np.zeros((len(cam), 3, 3))  # d cam / d w = -[rotated]_x
    skew[:, 0, 1], skew[:, 0, 2] = rotated[:, 2], -rotated[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -rotated[:, 2], rotated[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = rotated[:, 1], -rotated[:, 0]
    d_cam_d_offset = -rotated / corrected[:, None]  # z = fb / (d + offset)
    jacobian = np.concatenate([
        d_pix_d_cam @ skew, d_pix_d_cam, (d_pix_d_cam @ d_cam_d_offset[:, :, None]),
    ], axis=2)
    return pixels, jacobian


def _gauss_newton(
    params: np.ndarray, uv_ref: np.ndarray, disparity: np.ndarray, uv_cur: np.ndarray, K: np.ndarray,
    fb: float, iterations: int = 10, huber_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Huber-weighted Gauss-Newton (IRLS) on the reprojection errors; returns (params, information 7x7)."""
    params = params.astype(np.float64).copy()
    information = np.eye(7)
    for _ in range(iterations):
        pixels, jacobian = _project_with_jacobian(params, uv_ref, disparity, K, fb)
        residual = pixels - uv_cur
        norm = np.linalg.norm(residual, axis=1)
        weight = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12))
        J = jacobian.reshape(-1, 7)
        w = np.repeat(weight, 2)
        information = J.T @ (J * w[:, None])
        step = np.linalg.solve(information + 1e-9 * np.eye(7), -(J.T @ (w * residual.ravel())))
        params[:3] = cv2.Rodrigues(cv2.Rodrigues(step[:3])[0] @ cv2.Rodrigues(params[:3])[0])[0].ravel()
        params[3:] += step[3:]
        if np.abs(step).max() < 1e-6:
            break
    return params, information


def estimate_disparity_offset(
    uv_ref: np.ndarray, disparity: np.ndarray, uv_cur: np.ndarray, cam_from_ref: np.ndarray,
    K: np.ndarray, fb: float, offset: float = 0.0, outlier_px: float = 2.0,
) -> tuple[float, float, int] | None:
    """The disparity offset (pixels, added to the measured disparities) that, with the relative pose,
    best explains where the keyframe points ``uv_ref`` (N, 2) with measured ``disparity`` (N,) were
    tracked in the current frame (``uv_cur`` (N, 2)); ``cam_from_ref`` (4x4) and ``offset`` start the fit.
    Huber-weighted Gauss-Newton, then again without the tracks more than ``outlier_px`` off. Returns
    ``(offset, its standard error in pixels, points used)`` or None when the fit fails; the standard
    error (1 px reprojection noise, the pose marginalised) says how much a frame pair shows the offset.

    >>> K = np.array([[700.0, 0, 600], [0, 700.0, 180], [0, 0, 1]])
    >>> rng = np.random.default_rng(0)
    >>> uv = np.column_stack([rng.uniform(50, 1150, 300), rng.uniform(150, 350, 300)])
    >>> true_d = 350.0 / rng.uniform(5, 60, 300)  # fx * baseline = 350, depths 5-60 m
    >>> motion = np.eye(4); motion[2, 3] = -1.0  # 1 m forward
    >>> seen = _project(np.r_[np.zeros(5), -1.0, 0.0], uv, true_d, K, 350.0)
    >>> offset, sigma, used = estimate_disparity_offset(uv, true_d - 1.0, seen, motion, K, 350.0)
    >>> round(offset, 3), used, bool(0 < sigma < 0.1)
    (1.0, 300, True)
    """
    rvec = cv2.Rodrigues(cam_from_ref[:3, :3])[0].reshape(3)
    params = np.concatenate([rvec, cam_from_ref[:3, 3], [offset]])
    keep = np.ones(len(uv_ref), dtype=bool)
    information = np.eye(7)
    for _ in range(2):
        if keep.sum() < 10:
            return None
        try:
            params, information = _gauss_newton(params, uv_ref[keep], disparity[keep], uv_cur[keep], K, fb)
            covariance = np.linalg.inv(information)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(params)):
            return None
        errors = np.linalg.norm(_project(params, uv_ref, disparity, K, fb) - uv_cur, axis=1)
        keep = errors <= outlier_px
    sigma = float(np.sqrt(max(covariance[6, 6], 0.0)))
    return float(params[6]), sigma, int(keep.sum())


@dataclass
class DisparityOffset:
    """The running estimate: the inverse-variance weighted mean of the accepted pair estimates (0 until
    there are enough). A pair's standard error is floored at ``0.05`` px so no single pair dominates."""

    config: DisparityOffsetConfig = field(default_factory=DisparityOffsetConfig)
    estimates: list[float] = field(default_factory=list)
    sigmas: list[float] = field(default_factory=list)

    @property
    def value(self) -> float:
        if not self.config.enabled or len(self.estimates) < self.config.min_estimates:
            return 0.0
        estimates = np.asarray(self.estimates)
        weights = 1.0 / np.maximum(np.asarray(self.sigmas), 0.05) ** 2
        mean = float(np.sum(weights * estimates) / np.sum(weights))
        standard_error = float(np.std(estimates, ddof=1)) / np.sqrt(len(estimates))
        return mean if abs(mean) > self.config.significance * standard_error else 0.0

    @property
    def wants_more(self) -> bool:
        return self.config.enabled and len(self.estimates) < self.config.max_estimates

    def usable(self, disparity: np.ndarray, translation_m: float) -> bool:
        """Whether a frame pair with these tracked disparities and this motion can show the offset."""
        cfg = self.config
        if len(disparity) < cfg.min_points or translation_m < cfg.min_translation_m:
            return False
        low, high = np.percentile(disparity, [10, 90])
        return low > 0 and high / low >= cfg.min_spread

    def add(self, estimate: float | None, sigma: float = 1.0) -> bool:
        """Keep a pair estimate (standard error ``sigma`` px) unless it failed or lies beyond
        ``max_offset_px``; True when kept."""
        if estimate is None or abs(estimate) > self.config.max_offset_px or not np.isfinite(sigma):
            return False
        if sigma > self.config.max_sigma_px:
            return False
        self.estimates.append(float(estimate))
        self.sigmas.append(float(sigma))
        return True
