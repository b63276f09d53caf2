"""Stereo features: grid-bucketed ORB on the left image, left->right matching, triangulation.

Method: FAST corners (default) or OpenCV's multi-scale ORB keypoints are detected on the left image and
thinned with a regular grid so that every image region keeps some points (good geometry for PnP, as in
ORB-SLAM's quadtree distribution). Each keypoint is matched into the right image with pyramidal Lucas-Kanade
(Bouguet's KLT), which gives sub-pixel disparities; rectification means a true match lies on the same row, so
matches off the row, with disparities outside the limits, beyond the near-point depth limit or (optionally)
failing a right->left consistency check are rejected. Depth is ``z = fx * baseline / disparity``. ORB
descriptors (Rublee et al., ICCV 2011) are computed for the kept points only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from shared.camera import StereoCamera

__all__ = [
    "FeatureConfig",
    "StereoConfig",
    "StereoFeatures",
    "OrbExtractor",
    "bucket_by_grid",
    "disparity_ceiling",
    "match_stereo_klt",
    "extract_stereo_features",
]


@dataclass(frozen=True)
class FeatureConfig:
    """Feature extraction settings.

    ``detector``: "fast" (default) detects FAST corners at full resolution and computes upright ORB
    descriptors there (~7 ms on KITTI frames here); "orb" runs OpenCV's multi-scale oriented ORB (~23 ms).
    Upright single-scale descriptors suit a car camera: it stays upright and revisits places in the same
    lane, so rotation invariance buys nothing and costs distinctiveness.
    ``max_features`` points are kept after grid bucketing out of ``max_features * oversample`` candidates;
    the grid has ``grid_rows`` x ``grid_cols`` cells (KITTI images are ~3.3:1, hence more columns) and a cell
    keeps at most ``cell_cap`` times its even share, so textured cells can make up for empty ones (sky, road).
    """

    detector: str = "fast"
    max_features: int = 1500
    oversample: float = 1.5
    cell_cap: float = 2.0
    grid_rows: int = 4
    grid_cols: int = 12
    fast_threshold: int = 15
    scale_factor: float = 1.2
    n_levels: int = 4

    def __post_init__(self) -> None:
        if self.detector not in ("fast", "orb"):
            raise ValueError(f"detector must be 'fast' or 'orb', got {self.detector!r}")
        if self.max_features < 1:
            raise ValueError(f"max_features must be >= 1, got {self.max_features}")


@dataclass(frozen=True)
class StereoConfig:
    """Left->right matching limits. KITTI: disparity 1 px ~ 380 m, 150 px ~ 2.5 m.

    ``min_depth_baselines``: matches nearer than this many baselines are refused (a disparity above
    ``fx / min_depth_baselines`` pixels: 150 px on KITTI, 91 px on EuRoC's 436 px rectified focal length):
    at a few baselines the left and right views differ too much for a KLT match to be trusted. It was a
    fixed 150 px, which on a camera with a shorter focal length admitted matches far too close; in
    baselines it means the same for every camera. ``max_disparity`` (pixels, None: no further cap) keeps
    an absolute ceiling for callers who want one.

    ``max_depth_baselines``: points farther than this many baselines are dropped (ORB-SLAM2's "close point"
    limit of 40 baselines, ~21 m on KITTI). Depth from a noisy disparity is biased long (E[1/d] > 1/E[d]),
    and far points dominate that bias: with them the KITTI 06 clip's steps come out ~3 % long, without
    them within ~1 %. 0 keeps all points.
    ``far_depth_baselines``: points between ``max_depth_baselines`` and this many baselines are returned
    apart, in :attr:`StereoFeatures.far` (0: not at all). The tracker uses them only as a fallback when
    the near points cannot be tracked (fast motion: near points change scale too much between frames for
    KLT and single-scale descriptors; see docs/slam.md, "fast starts").
    ``min_near_points``: when fewer points than this lie within ``max_depth_baselines`` (low texture
    nearby, e.g. a turn past a blank wall), the limit is lifted to ``far_depth_baselines``: a slightly
    biased depth is better than a reference too thin to track (docs/slam.md, "sharp turns").
    """

    min_disparity: float = 1.0
    max_depth_baselines: float = 40.0
    far_depth_baselines: float = 0.0
    min_near_points: int = 0
    min_depth_baselines: float = 4.79  # 150 px at KITTI odometry's 718.9 px, as before
    max_disparity: float | None = None
    max_row_error: float = 1.0
    max_lr_error: float = 1.0
    window: int = 11
    levels: int = 4
    iterations: int = 20
    epsilon: float = 0.03
    bidirectional: bool = False


@dataclass
class StereoFeatures:
    """Left-image features with a valid stereo match: all arrays have the same length N.

    ``keypoints`` (N, 2) float32 left pixels; ``descriptors`` (N, 32) uint8 ORB; ``points_cam`` (N, 3)
    float64 left-camera-frame points; ``disparity`` (N,) pixels. ``far``: the points beyond the depth
    limit, up to :attr:`StereoConfig.far_depth_baselines` (None when not asked for); not in the arrays.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray
    disparity: np.ndarray
    far: StereoFeatures | None = None

    def __len__(self) -> int:
        return len(self.keypoints)


def bucket_by_grid(
    points: np.ndarray, scores: np.ndarray, width: int, height: int, rows: int, cols: int, per_cell: int
) -> np.ndarray:
    """Indices of at most ``per_cell`` highest-score points in each of ``rows`` x ``cols`` image cells.

    ``points`` (N, 2) pixels, ``scores`` (N,). Returns indices sorted by decreasing score.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    col = np.clip((points[:, 0] * cols / width).astype(np.int64), 0, cols - 1)
    row = np.clip((points[:, 1] * rows / height).astype(np.int64), 0, rows - 1)
    cell = row * cols + col
    order = np.lexsort((-scores, cell))  # by cell, then by decreasing score within the cell
    sorted_cells = cell[order]
    first_of_cell = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank_in_cell = np.arange(len(order)) - first_of_cell
    keep = order[rank_in_cell < per_cell]
    return keep[np.argsort(-scores[keep], kind="stable")]


class OrbExtractor:
    """Grid-bucketed keypoints with ORB descriptors on one grey image (reusable OpenCV objects)."""

    # ORB needs this margin for its 31x31 patch (OpenCV: max(edgeThreshold, ceil(15 * sqrt 2)) + 1).
    _BORDER = 24

    def __init__(self, config: FeatureConfig | None = None) -> None:
        self.config = config or FeatureConfig()
        self._mask: np.ndarray | None = None
        c = self.config
        n_candidates = int(c.max_features * c.oversample)
        if c.detector == "orb":
            self._orb = cv2.ORB_create(
                nfeatures=n_candidates,
                scaleFactor=c.scale_factor,
                nlevels=c.n_levels,
                fastThreshold=c.fast_threshold,
            )
        else:
            self._orb = cv2.ORB_create(nfeatures=n_candidates, nlevels=1, edgeThreshold=20)
            self._fast = cv2.FastFeatureDetector_create(threshold=c.fast_threshold, nonmaxSuppression=True)

    def extract(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(keypoints (N, 2) float32, descriptors (N, 32) uint8)``, N <= max_features."""
        keypoints, descriptors = self.detect(image)
        if descriptors is None:
            return self.describe(image, keypoints)
        return self._as_arrays(keypoints, descriptors)

    def detect(self, image: np.ndarray) -> tuple[list, np.ndarray | None]:
        """Grid-bucketed keypoints; descriptors too in "orb" mode (None in "fast" mode: see describe)."""
        if self.config.detector == "orb":
            keypoints, descriptors = self._orb.detectAndCompute(image, None)
            if descriptors is None or not keypoints:
                return [], np.zeros((0, 32), np.uint8)
            keep = self._bucket_indices(image, list(keypoints))
            return [keypoints[i] for i in keep], descriptors[keep]
        candidates = self._fast.detect(image, self._border_mask(image.shape[:2]))
        keep = self._bucket_indices(image, candidates)
        return [candidates[i] for i in keep], None

    def describe(self, image: np.ndarray, keypoints: list) -> tuple[np.ndarray, np.ndarray]:
        """Upright ORB descriptors of FAST keypoints (all inside the border, so none is dropped)."""
        if not keypoints:
            return self._as_arrays([], None)
        for kp in keypoints:
            kp.angle = 0.0  # upright descriptor
        described, descriptors = self._orb.compute(image, keypoints)
        if descriptors is None or len(described) != len(keypoints):
            raise RuntimeError(
                f"ORB described {len(described)} of {len(keypoints)} keypoints inside the border"
            )
        return self._as_arrays(described, descriptors)

    def _border_mask(self, shape: tuple[int, int]) -> np.ndarray:
        if self._mask is None or self._mask.shape != shape:
            mask = np.zeros(shape, np.uint8)
            b = self._BORDER
            mask[b:-b, b:-b] = 255
            self._mask = mask
        return self._mask

    def _bucket_indices(self, image: np.ndarray, keypoints: list) -> np.ndarray:
        if not keypoints:
            return np.zeros(0, dtype=np.int64)
        c = self.config
        points = cv2.KeyPoint_convert(keypoints)
        scores = np.array([kp.response for kp in keypoints], dtype=np.float64)
        per_cell = max(1, int(np.ceil(c.cell_cap * c.max_features / (c.grid_rows * c.grid_cols))))
        keep = bucket_by_grid(
            points, scores, image.shape[1], image.shape[0], c.grid_rows, c.grid_cols, per_cell
        )
        return keep[: c.max_features]

    @staticmethod
    def _as_arrays(keypoints: list, descriptors: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if descriptors is None or not keypoints:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        return cv2.KeyPoint_convert(keypoints).astype(np.float32).reshape(-1, 2), descriptors


def disparity_ceiling(config: StereoConfig, fx: float | None) -> float:
    """The largest disparity (pixels) a match may have: ``fx / min_depth_baselines``, capped by ``max_disparity``.

    >>> round(disparity_ceiling(StereoConfig(), 718.856), 1)  # KITTI odometry's focal length
    150.1
    >>> disparity_ceiling(StereoConfig(max_disparity=100.0), 718.856), disparity_ceiling(StereoConfig(), None)
    (100.0, inf)
    """
    derived = fx / config.min_depth_baselines if fx and config.min_depth_baselines > 0 else math.inf
    return min(derived, config.max_disparity if config.max_disparity is not None else math.inf)


def match_stereo_klt(
    left: np.ndarray, right: np.ndarray, points: np.ndarray, config: StereoConfig | None = None,
    fx: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match left pixels into the rectified right image with KLT.

    Returns ``(disparity (N,), valid (N,) bool)``. A match is valid when KLT converged both ways (if
    ``bidirectional``), lies within ``max_row_error`` of the same row, has a disparity within the limits and
    (if bidirectional) tracks back to within ``max_lr_error`` of the left point. ``fx``: the focal length
    the disparity ceiling derives from (:func:`disparity_ceiling`; None: only ``max_disparity``).
    """
    config = config or StereoConfig()
    n = len(points)
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 2)
    lk = dict(
        winSize=(config.window, config.window),
        maxLevel=config.levels,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, config.iterations, config.epsilon),
    )
    right_pts, status, _ = cv2.calcOpticalFlowPyrLK(left, right, pts, None, **lk)
    valid = status.reshape(-1).astype(bool)
    if config.bidirectional:
        back_pts, back_status, _ = cv2.calcOpticalFlowPyrLK(
            right, left, right_pts, pts.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
        )
        valid &= back_status.reshape(-1).astype(bool)
        valid &= np.linalg.norm((back_pts - pts).reshape(-1, 2), axis=1) <= config.max_lr_error
    pts, right_pts = pts.reshape(-1, 2), right_pts.reshape(-1, 2)
    disparity = (pts[:, 0] - right_pts[:, 0]).astype(np.float64)
    valid &= np.abs(pts[:, 1] - right_pts[:, 1]) <= config.max_row_error
    valid &= (disparity >= config.min_disparity) & (disparity <= disparity_ceiling(config, fx))
    valid &= (right_pts[:, 0] >= 0) & (right_pts[:, 0] <= right.shape[1] - 1)
    return disparity, valid


def extract_stereo_features(
    left: np.ndarray,
    right: np.ndarray,
    camera: StereoCamera,
    extractor: OrbExtractor,
    config: StereoConfig | None = None,
    disparity_offset: float = 0.0,
) -> StereoFeatures:
    """Keypoints on the left image, KLT stereo match, triangulation; keeps features with a valid match.

    Descriptors are computed after matching, only for the points kept (most far points are not).
    ``disparity_offset`` (pixels) is added to every measured disparity before depth and the depth limits
    (a calibration's constant disparity error, services/slam/disparity_offset.py); ``disparity`` in the
    result stays as measured.
    """
    config = config or StereoConfig()
    keypoints, descriptors = extractor.detect(left)
    points = cv2.KeyPoint_convert(keypoints).reshape(-1, 2) if keypoints else np.zeros((0, 2), np.float32)
    disparity, valid = match_stereo_klt(left, right, points, config, camera.fx)
    corrected = disparity + disparity_offset
    valid &= corrected >= config.min_disparity
    near = valid.copy()
    if config.max_depth_baselines > 0:
        # depth <= k * baseline  <=>  disparity >= fx / k
        near &= corrected >= camera.fx / config.max_depth_baselines
        if near.sum() < config.min_near_points and config.far_depth_baselines > config.max_depth_baselines:
            near = valid & (corrected >= camera.fx / config.far_depth_baselines)
    features = _features(left, camera, extractor, keypoints, descriptors, points, disparity, near,
                         disparity_offset)
    if config.far_depth_baselines > config.max_depth_baselines > 0:
        far = valid & ~near & (corrected >= camera.fx / config.far_depth_baselines)
        kept = np.flatnonzero(far)  # no descriptors: the tracker only follows far points with KLT
        pixels = points[kept].astype(np.float32)
        features.far = StereoFeatures(
            keypoints=pixels,
            descriptors=np.zeros((len(kept), 32), np.uint8),
            points_cam=camera.backproject(pixels, camera.depth_from_disparity(corrected[kept])),
            disparity=disparity[kept],
        )
    return features


def _features(
    left: np.ndarray,
    camera: StereoCamera,
    extractor: OrbExtractor,
    keypoints: list,
    descriptors: np.ndarray | None,
    points: np.ndarray,
    disparity: np.ndarray,
    keep: np.ndarray,
    disparity_offset: float = 0.0,
) -> StereoFeatures:
    kept = np.flatnonzero(keep)
    if descriptors is None:
        pixels, descriptors = extractor.describe(left, [keypoints[i] for i in kept])
    else:
        pixels, descriptors = points[kept].astype(np.float32), descriptors[kept]
    disparity = disparity[kept]
    points_cam = camera.backproject(pixels, camera.depth_from_disparity(disparity + disparity_offset))
    return StereoFeatures(
        keypoints=pixels, descriptors=descriptors, points_cam=points_cam, disparity=disparity
    )
