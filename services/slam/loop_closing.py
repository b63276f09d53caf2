"""Vocabulary-free loop closing: proximity candidates, thumbnail ranking, geometric verification.

No bag-of-words vocabulary can be downloaded here, so loops are found the way measured and written down in
docs/slam.md ("Loop closure without downloaded weights"):

1. **Proximity gate.** A stored keyframe c is a candidate for the query q when the path driven since c
   is at least ``skip_recent_path_m`` (the recent track is not a loop) and the two camera centres are
   closer than ``radius_m + radius_path_fraction * path(q, c)``: the search radius grows with the
   drift that can have accumulated since c (~1-2 % of distance for stereo VO). Optical axes farther
   apart than ``max_view_angle_deg`` cannot see the same scene and are dropped.
2. **Ranking** by normalised cross-correlation of the small grey thumbnails (~1 ms); the best
   ``max_candidates`` are verified.
3. **Geometric verification** (the only thing that can accept a loop): ORB descriptors of q are matched
   to c's (brute-force Hamming, Lowe ratio test, one-to-one), then PnP-RANSAC fits c's stereo 3-D points
   (c's camera frame) to q's 2-D keypoints, then Levenberg-Marquardt refinement on the inliers. Accept
   when at least ``min_inliers`` inliers (true revisits gave ~125, wrong places 9-22, docs/slam.md) and
   at least ``min_inlier_ratio`` of the matches agree.
4. **Temporal consistency.** Repeated texture can fool one verification, so a loop is accepted only when
   ``required_consecutive`` consecutive query keyframes verify against neighbouring candidates (within
   ``neighbour_window`` keyframes of each other) *and* the verified relative poses agree with each other
   through the odometry of both tracks (within ``consistency_trans_m`` / ``consistency_rot_deg``).

Checked on real KITTI 06 frames (``tests/test_loop_closing.py``, front-end stereo ORB, ~450-700 features):
the same street 2.4 m apart gives 109 matches / 89 inliers and the true relative pose within 3 cm and
0.2 deg; places 36-60 m apart give 11-27 ratio-test matches, below ``min_matches``. Cost per candidate:
2-21 ms for those frames, 78 ms for 2000 x 2000 features (brute-force kNN dominates; bench file).

The output :class:`LoopAccepted` carries ``T_a_b`` (b's pose in a's frame; a = older keyframe,
b = the query), the inlier count and the straight-line distance between the two camera centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from services.slam.keyframes import Keyframe
from shared.camera import StereoCamera

DESCRIPTOR_BYTES = 32


class KeyframeFormatError(ValueError):
    """A keyframe's arrays have the wrong shape, dtype or values."""


def camera_matrix(camera: StereoCamera) -> np.ndarray:
    """3x3 K from an object with ``fx, fy, cx, cy``; raises ValueError on non-positive focal lengths."""
    try:
        fx, fy, cx, cy = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    except AttributeError as exc:
        raise TypeError(f"camera must have fx, fy, cx, cy attributes: {exc}") from None
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise ValueError(f"camera intrinsics must be finite with fx, fy > 0, got {(fx, fy, cx, cy)}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class LoopConfig:
    """Thresholds of :class:`LoopDetector`; the module docstring says where each number comes from."""

    radius_m: float = 5.0
    radius_path_fraction: float = 0.02
    skip_recent_path_m: float = 100.0
    max_view_angle_deg: float = 60.0
    max_candidates: int = 3
    min_thumbnail_ncc: float | None = None  # None: thumbnails only rank, they never reject
    ratio: float = 0.8  # Lowe ratio test
    max_hamming: int = 64  # of 256 bits; ORB-SLAM uses 50-100 for its matchers
    min_matches: int = 30  # fewer matches than this are not worth a RANSAC
    pnp_reprojection_px: float = 3.0
    pnp_iterations: int = 300
    pnp_confidence: float = 0.999
    min_inliers: int = 50
    min_inlier_ratio: float = 0.25
    required_consecutive: int = 3
    neighbour_window: int = 3
    consistency_trans_m: float = 1.0
    consistency_rot_deg: float = 3.0

    def __post_init__(self) -> None:
        if self.required_consecutive < 1 or self.max_candidates < 1 or self.neighbour_window < 0:
            raise ValueError("required_consecutive and max_candidates must be >= 1, neighbour_window >= 0")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.min_inliers < 4 or self.min_matches < 4:
            raise ValueError("PnP needs min_inliers and min_matches >= 4")


@dataclass(frozen=True)
class LoopAccepted:
    """An accepted, verified loop: ``T_a_b`` = keyframe b's pose in keyframe a's frame (a older)."""

    a: int
    b: int
    T_a_b: np.ndarray
    inliers: int
    distance: float


@dataclass(frozen=True)
class Verification:
    """Result of :func:`verify_loop_geometry`; ``T_a_b`` is set only when ``verified``."""

    verified: bool
    reason: str
    matches: int = 0
    inliers: int = 0
    T_a_b: np.ndarray | None = None


@dataclass
class LoopQueryReport:
    """What one :meth:`LoopDetector.process` call looked at (for logs and tests)."""

    query: int
    candidates: list[int] = field(default_factory=list)
    ncc: list[float] = field(default_factory=list)
    verifications: dict[int, Verification] = field(default_factory=dict)
    accepted: LoopAccepted | None = None


def validate_keyframe(kf: Keyframe) -> None:
    """Raise :class:`KeyframeFormatError` unless ``kf``'s arrays have the documented shapes/dtypes."""
    pose = np.asarray(kf.pose)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise KeyframeFormatError(f"keyframe {kf.id}: pose must be a finite 4x4 array, got {pose.shape}")
    kps, desc, pts = np.asarray(kf.keypoints), np.asarray(kf.descriptors), np.asarray(kf.points_cam)
    n = len(kps)
    if kps.ndim != 2 or kps.shape[1] != 2 or not np.isfinite(kps).all():
        raise KeyframeFormatError(f"keyframe {kf.id}: keypoints must be finite (N, 2), got {kps.shape}")
    if desc.shape != (n, DESCRIPTOR_BYTES) or desc.dtype != np.uint8:
        raise KeyframeFormatError(
            f"keyframe {kf.id}: descriptors must be uint8 ({n}, {DESCRIPTOR_BYTES}), "
            f"got {desc.dtype} {desc.shape}")
    if pts.shape != (n, 3):
        raise KeyframeFormatError(f"keyframe {kf.id}: points_cam must be ({n}, 3), got {pts.shape}")
    thumb = np.asarray(kf.thumbnail)
    if thumb.ndim != 2 or thumb.size == 0 or not np.isfinite(thumb).all():
        raise KeyframeFormatError(f"keyframe {kf.id}: thumbnail must be a finite non-empty 2-D array, "
                                  f"got {thumb.shape}")
    if not (np.isfinite(kf.distance) and kf.distance >= 0):
        raise KeyframeFormatError(f"keyframe {kf.id}: distance must be finite and >= 0, got {kf.distance}")


def normalised_thumbnail(thumbnail: np.ndarray) -> np.ndarray:
    """Flattened, zero-mean, unit-norm float32 copy, so that a dot product is the NCC."""
    t = np.asarray(thumbnail, dtype=np.float32).ravel()
    t = t - t.mean()
    norm = float(np.linalg.norm(t))
    return t / norm if norm > 1e-12 else t


def match_descriptors(query: np.ndarray, train: np.ndarray, ratio: float, max_hamming: int,
                      matcher: cv2.BFMatcher | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force Hamming kNN (k=2) + Lowe ratio test + one-to-one; returns (query_idx, train_idx)."""
    if len(query) == 0 or len(train) < 2:
        return np.empty(0, int), np.empty(0, int)
    matcher = matcher or cv2.BFMatcher(cv2.NORM_HAMMING)
    best: dict[int, tuple[float, int]] = {}
    for pair in matcher.knnMatch(query, train, k=2):
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance > max_hamming or m.distance >= ratio * n.distance:
            continue
        # one-to-one: when two query features pick the same train feature keep the closer one
        if m.trainIdx not in best or m.distance < best[m.trainIdx][0]:
            best[m.trainIdx] = (m.distance, m.queryIdx)
    train_idx = np.fromiter(best.keys(), int, len(best))
    query_idx = np.fromiter((v[1] for v in best.values()), int, len(best))
    return query_idx, train_idx


def _inlier_mask(R: np.ndarray, t: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray,
                 threshold_px: float) -> np.ndarray:
    cam = obj @ R.T + t
    z = cam[:, 2]
    in_front = z > 1e-6
    proj = cam[:, :2] / np.where(in_front, z, 1.0)[:, None] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
    err = np.linalg.norm(proj - img, axis=1)
    return in_front & (err < threshold_px)


def verify_loop_geometry(query_keypoints: np.ndarray, query_descriptors: np.ndarray,
                         cand_points: np.ndarray, cand_descriptors: np.ndarray, K: np.ndarray,
                         config: LoopConfig, matcher: cv2.BFMatcher | None = None) -> Verification:
    """Verify that the query camera sees the candidate's 3-D structure; estimate T_cand_query.

    Inputs: the query's keypoints (N, 2) px and ORB descriptors (N, 32) uint8; the candidate's stereo
    points (M, 3) in its own camera frame (rows that are not finite or not in front are ignored) and
    descriptors (M, 32); intrinsics K. Method: Hamming ratio matching, PnP-RANSAC (OpenCV
    ``solvePnPRansac``), LM refinement on the inliers, inliers recounted with the refined pose
    (reprojection < ``pnp_reprojection_px`` and positive depth). Output: a :class:`Verification`
    whose ``T_a_b`` (query's pose in the candidate's frame) is set only when verified.
    """
    valid = np.isfinite(cand_points).all(axis=1) & (cand_points[:, 2] > 0.1) if len(cand_points) else \
        np.zeros(0, bool)
    cand_pts, cand_desc = cand_points[valid], cand_descriptors[valid]
    q_idx, c_idx = match_descriptors(query_descriptors, cand_desc, config.ratio, config.max_hamming, matcher)
    n_matches = len(q_idx)
    if n_matches < config.min_matches:
        return Verification(False, f"{n_matches} matches < {config.min_matches}", n_matches)
    obj = np.ascontiguousarray(cand_pts[c_idx], dtype=np.float64)
    img = np.ascontiguousarray(query_keypoints[q_idx], dtype=np.float64)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K, None, iterationsCount=config.pnp_iterations,
        reprojectionError=config.pnp_reprojection_px, confidence=config.pnp_confidence,
        flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < config.min_inliers:
        found = 0 if inliers is None else len(inliers)
        return Verification(False, f"PnP-RANSAC {found} inliers < {config.min_inliers}", n_matches, found)
    idx = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[idx], img[idx], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.ravel()
    n_inliers = int(_inlier_mask(R, t, obj, img, K, config.pnp_reprojection_px).sum())
    if n_inliers < config.min_inliers:
        return Verification(False, f"{n_inliers} refined inliers < {config.min_inliers}",
                            n_matches, n_inliers)
    if n_inliers < config.min_inlier_ratio * n_matches:
        return Verification(False, f"inlier ratio {n_inliers}/{n_matches} < {config.min_inlier_ratio}",
                            n_matches, n_inliers)
    # PnP gives the candidate -> query transform (X_q = R X_c + t); we want the query in the candidate
    T_q_c = np.eye(4)
    T_q_c[:3, :3], T_q_c[:3, 3] = R, t
    return Verification(True, "verified", n_matches, n_inliers, np.linalg.inv(T_q_c))


def relative_pose_error(T_expected: np.ndarray, T_measured: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of ``inv(T_expected) @ T_measured``."""
    d = np.linalg.inv(T_expected) @ T_measured
    cos = np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(cos)))


@dataclass
class _Stored:
    index: int
    kf_id: int
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray


@dataclass
class _Hypothesis:
    """A chain of consecutive verified (query, candidate) pairs."""

    length: int
    query_index: int
    cand_index: int
    T_a_b: np.ndarray
    inliers: int


class LoopDetector:
    """Finds verified loops between the incoming keyframe and older keyframes.

    ``process(kf, pose=None)`` stores ``kf`` and returns a :class:`LoopAccepted` or None; ``pose`` is the
    caller's best current estimate of kf (default ``kf.pose``). ``update_poses`` replaces stored
    estimates after a pose-graph optimisation so that the proximity gate uses corrected positions.
    """

    def __init__(self, camera: StereoCamera, config: LoopConfig | None = None) -> None:
        self.config = config or LoopConfig()
        self.K = camera_matrix(camera)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._stored: list[_Stored] = []
        self._index_of: dict[int, int] = {}
        self._capacity = 0
        self._paths = np.empty(0)
        self._centres = np.empty((0, 3))
        self._axes = np.empty((0, 3))
        self._poses = np.empty((0, 4, 4))
        self._thumbs: np.ndarray | None = None
        self._hypotheses: list[_Hypothesis] = []
        self.last_report: LoopQueryReport | None = None
        self.stats = {"queries": 0, "candidates": 0, "verified": 0, "accepted": 0}

    def __len__(self) -> int:
        return len(self._stored)

    def update_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Replace stored pose estimates (ids not stored are ignored)."""
        for kf_id, pose in poses.items():
            i = self._index_of.get(int(kf_id))
            if i is not None:
                self._set_pose(i, np.asarray(pose, dtype=float))

    def check(self, kf: Keyframe) -> None:
        """Raise :class:`KeyframeFormatError` if :meth:`process` would refuse ``kf`` (nothing is stored)."""
        validate_keyframe(kf)
        if kf.id in self._index_of:
            raise KeyframeFormatError(f"keyframe {kf.id} was already processed")
        pixels = np.asarray(kf.thumbnail).size
        if self._thumbs is not None and pixels != self._thumbs.shape[1]:
            raise KeyframeFormatError(f"keyframe {kf.id}: thumbnail has {pixels} pixels, earlier "
                                      f"keyframes {self._thumbs.shape[1]}")

    def process(self, kf: Keyframe, pose: np.ndarray | None = None) -> LoopAccepted | None:
        """Store ``kf``, look for a loop against older keyframes, return it when accepted."""
        self.check(kf)
        pose = np.asarray(kf.pose if pose is None else pose, dtype=float)
        index = self._store(kf, pose, normalised_thumbnail(kf.thumbnail))
        report = LoopQueryReport(query=kf.id)
        self.last_report = report
        self.stats["queries"] += 1
        verified: list[tuple[int, Verification]] = []
        for c, ncc in self._ranked_candidates(index):
            report.candidates.append(self._stored[c].kf_id)
            report.ncc.append(ncc)
            cand = self._stored[c]
            v = verify_loop_geometry(kf.keypoints, kf.descriptors, cand.points_cam, cand.descriptors,
                                     self.K, self.config, self._matcher)
            report.verifications[cand.kf_id] = v
            self.stats["candidates"] += 1
            if v.verified:
                verified.append((c, v))
        self.stats["verified"] += len(verified)
        accepted = self._update_hypotheses(index, verified)
        report.accepted = accepted
        if accepted is not None:
            self.stats["accepted"] += 1
        return accepted

    # ---- candidates -----------------------------------------------------------------------------

    def _ranked_candidates(self, q: int) -> list[tuple[int, float]]:
        c = self.config
        n = q  # only older keyframes
        if n == 0:
            return []
        since = self._paths[q] - self._paths[:n]
        dist = np.linalg.norm(self._centres[:n] - self._centres[q], axis=1)
        cos_axes = self._axes[:n] @ self._axes[q]
        mask = ((since >= c.skip_recent_path_m) & (dist <= c.radius_m + c.radius_path_fraction * since)
                & (cos_axes >= np.cos(np.radians(c.max_view_angle_deg))))
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            return []
        ncc = self._thumbs[idx] @ self._thumbs[q]
        if c.min_thumbnail_ncc is not None:
            keep = ncc >= c.min_thumbnail_ncc
            idx, ncc = idx[keep], ncc[keep]
        order = np.argsort(-ncc)[: c.max_candidates]
        return [(int(idx[o]), float(ncc[o])) for o in order]

    # ---- temporal / geometric consistency -------------------------------------------------------

    def _update_hypotheses(self, q: int, verified: list[tuple[int, Verification]]) -> LoopAccepted | None:
        c = self.config
        previous = [h for h in self._hypotheses if h.query_index == q - 1]
        current: list[_Hypothesis] = []
        for cand, v in verified:
            length = 1
            for h in previous:
                if abs(cand - h.cand_index) <= c.neighbour_window and self._consistent(h, q, cand, v.T_a_b):
                    length = max(length, h.length + 1)
            current.append(_Hypothesis(length, q, cand, v.T_a_b, v.inliers))
        self._hypotheses = current
        ready = [h for h in current if h.length >= c.required_consecutive]
        if not ready:
            return None
        best = max(ready, key=lambda h: (h.length, h.inliers))
        self._hypotheses = []  # the next loop needs a fresh run of consistent verifications
        a = self._stored[best.cand_index].kf_id
        return LoopAccepted(a=a, b=self._stored[q].kf_id, T_a_b=best.T_a_b.copy(), inliers=best.inliers,
                            distance=float(np.linalg.norm(best.T_a_b[:3, 3])))

    def _consistent(self, h: _Hypothesis, q: int, cand: int, T_c_q: np.ndarray) -> bool:
        """Does the new measurement agree with ``h`` through both tracks' local odometry?"""
        T_c_hc = np.linalg.inv(self._poses[cand]) @ self._poses[h.cand_index]
        T_hq_q = np.linalg.inv(self._poses[h.query_index]) @ self._poses[q]
        predicted = T_c_hc @ h.T_a_b @ T_hq_q
        dt, dr = relative_pose_error(predicted, T_c_q)
        return dt <= self.config.consistency_trans_m and dr <= self.config.consistency_rot_deg

    # ---- storage --------------------------------------------------------------------------------

    def _store(self, kf: Keyframe, pose: np.ndarray, thumb: np.ndarray) -> int:
        index = len(self._stored)
        if index > 0:
            step = float(kf.distance)
            if step == 0.0:  # the front end did not measure it: use the camera-centre displacement
                step = float(np.linalg.norm(pose[:3, 3] - self._centres[index - 1]))
            path = self._paths[index - 1] + step
        else:
            path = 0.0
        self._grow(index + 1, thumb.shape[0])
        self._thumbs[index] = thumb
        self._paths[index] = path
        self._set_pose(index, pose)
        self._stored.append(_Stored(
            index, kf.id,
            keypoints=np.asarray(kf.keypoints, dtype=np.float32),
            descriptors=np.ascontiguousarray(kf.descriptors, dtype=np.uint8),
            points_cam=np.asarray(kf.points_cam, dtype=np.float32)))
        self._index_of[kf.id] = index
        return index

    def _set_pose(self, i: int, pose: np.ndarray) -> None:
        self._poses[i] = pose
        self._centres[i] = pose[:3, 3]
        self._axes[i] = pose[:3, 2]  # optical axis (camera z) in the world

    def _grow(self, size: int, thumb_len: int) -> None:
        if size <= self._capacity:
            return
        cap = max(64, 2 * self._capacity)
        n = len(self._stored)

        def grown(old: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
            new = np.zeros((cap, *shape), dtype=old.dtype if old is not None else np.float32)
            if old is not None and n:
                new[:n] = old[:n]
            return new

        self._paths = grown(self._paths, ())
        self._centres = grown(self._centres, (3,))
        self._axes = grown(self._axes, (3,))
        self._poses = grown(self._poses, (4, 4))
        self._thumbs = grown(self._thumbs, (thumb_len,))
        self._capacity = cap
