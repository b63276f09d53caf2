"""Multi-object tracking of detection boxes, ByteTrack-style (pure numpy + scipy).

Method: Zhang et al., "ByteTrack: Multi-Object Tracking by Associating Every Detection Box" (ECCV 2022), on
top of SORT's recipe (Bewley et al., ICIP 2016): a constant-velocity Kalman filter per track and Hungarian
assignment on IoU between predicted track boxes and detections.

Per processed frame:

1. Every track's Kalman state ``[cx, cy, w, h, vcx, vcy, vw, vh]`` is predicted forward by the number of
   frames since its last prediction (skipped frames are stepped over, so motion is extrapolated).
2. Stage 1: all live tracks vs *high* score detections (``score >= high_threshold``), IoU >= ``match_iou``.
3. Stage 2: tracks left over that were matched on the previous processed frame vs *low* score detections
   (``low_threshold <= score < high_threshold``), IoU >= ``low_match_iou``: a vehicle whose score dips
   (partial occlusion, blur) keeps its identity instead of breaking the track.
4. Unmatched high detections start tentative tracks; low ones never start a track.
5. A tentative track becomes *confirmed* after ``min_hits`` consecutive processed-frame hits; a tentative
   track that misses once is dropped. A confirmed track survives up to ``max_age`` consecutive missed
   processed frames (an occlusion shorter than that keeps the identity) and is then dropped.
6. A track's class is the most likely true class given its detections' labels and how the detector confuses
   classes (:func:`track_class`); without a confusion table, the majority vote (ties: larger summed score).

Skipped frames (the detector did not run) are neither hits nor misses: they only advance the prediction.
Detections are any objects with ``cls: str``, ``score: float`` and ``box: (x1, y1, x2, y2)`` (for example
``services.detector.detect.Detection``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

# Noise scales relative to the box height, as in ByteTrack's Kalman filter (pixels scale with distance).
STD_POSITION = 1.0 / 20.0
STD_VELOCITY = 1.0 / 160.0


class BoxDetection(Protocol):
    """What the tracker needs from a detection."""

    cls: str
    score: float
    box: tuple[float, float, float, float]


def xyxy_to_cxcywh(box: Sequence[float]) -> np.ndarray:
    x1, y1, x2, y2 = box
    return np.array([(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1], dtype=np.float64)


def cxcywh_to_xyxy(state: np.ndarray) -> np.ndarray:
    cx, cy, w, h = state[:4]
    return np.array([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0], dtype=np.float64)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of ``(M, 4)`` and ``(N, 4)`` xyxy boxes -> ``(M, N)``."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def match_by_iou(ious: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """Hungarian assignment maximising total IoU; pairs below ``min_iou`` are rejected."""
    if ious.size == 0:
        return []
    rows, cols = linear_sum_assignment(-ious)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if ious[r, c] >= min_iou]


class BoxKalman:
    """Constant-velocity Kalman filter on ``[cx, cy, w, h]`` with noise proportional to the box height."""

    def __init__(self, box: Sequence[float]):
        z = xyxy_to_cxcywh(box)
        self.mean = np.concatenate([z, np.zeros(4)])
        h = max(z[3], 1.0)
        std = np.array([2 * STD_POSITION * h] * 4 + [10 * STD_VELOCITY * h] * 4)
        self.cov = np.diag(std**2)

    def predict(self, steps: int) -> None:
        """Advance the state by ``steps`` frames (0 leaves it unchanged)."""
        if steps <= 0:
            return
        transition = np.eye(8)
        transition[:4, 4:] = steps * np.eye(4)
        h = max(self.mean[3], 1.0)
        noise = np.diag([(STD_POSITION * h) ** 2] * 4 + [(STD_VELOCITY * h) ** 2] * 4) * steps
        self.mean = transition @ self.mean
        self.mean[2:4] = np.maximum(self.mean[2:4], 1.0)  # a box never shrinks to nothing
        self.cov = transition @ self.cov @ transition.T + noise

    def update(self, box: Sequence[float]) -> None:
        """Correct the state with a measured xyxy box."""
        z = xyxy_to_cxcywh(box)
        h = max(self.mean[3], 1.0)
        measurement_noise = np.diag([(STD_POSITION * h) ** 2] * 4)
        innovation_cov = self.cov[:4, :4] + measurement_noise
        gain = np.linalg.solve(innovation_cov, self.cov[:4, :]).T  # (8, 4) = P H^T S^-1
        self.mean = self.mean + gain @ (z - self.mean[:4])
        self.cov = self.cov - gain @ self.cov[:4, :]

    def box(self) -> np.ndarray:
        return cxcywh_to_xyxy(self.mean)


ClassConfusion = Mapping[str, Mapping[str, float]]  # true class -> detected label -> probability

# P(detected label | true class) for the pairs the detector mixes up, measured on the default synthetic route
# (bench/bench_synth.py, docs/detector.md): close cars are often labelled "truck", trucks hardly ever "car".
VEHICLE_CONFUSION: dict[str, dict[str, float]] = {
    "car": {"car": 0.75, "truck": 0.25},
    "truck": {"truck": 0.97, "car": 0.03},
}
SAME_LABEL = 0.9  # P(label = true class) for classes the table does not name
OTHER_LABEL = 0.02  # P(a given other label | true class) for classes the table does not name


def label_probability(confusion: ClassConfusion | None, true_cls: str, label: str) -> float:
    row = (confusion or {}).get(true_cls)
    if row is not None and label in row:
        return max(float(row[label]), 1e-3)
    return SAME_LABEL if label == true_cls else OTHER_LABEL


def track_class(votes: Mapping[str, Sequence[float]], confusion: ClassConfusion | None = None) -> str:
    """Maximum-likelihood class of a track from its detections' labels (naive Bayes, uniform prior).

    ``votes``: label -> (count, summed score). The likelihood of true class ``c`` is the product over the
    track's detections of P(label | c) from ``confusion`` (classes it does not name: :data:`SAME_LABEL` /
    :data:`OTHER_LABEL`, which makes the rule a plain majority vote). With :data:`VEHICLE_CONFUSION` a car
    track becomes a truck only when about 80 % of its labels say truck. Ties: larger summed score.
    """
    def log_likelihood(true_cls: str) -> float:
        return sum(n * math.log(label_probability(confusion, true_cls, label)) for label, (n, _) in votes.items())

    return max(votes, key=lambda c: (round(log_likelihood(c), 9), votes[c][1]))


@dataclass
class Track:
    """One tracked object. ``confirmed_frame`` is the frame index on which it reached ``min_hits``."""

    track_id: int
    filter: BoxKalman
    last_frame: int
    hits: int = 1
    streak: int = 1
    misses: int = 0
    confirmed_frame: int | None = None
    votes: dict[str, list[float]] = field(default_factory=dict)  # class -> [count, summed score]
    last_detection: BoxDetection | None = None  # the detection of its latest hit (for evaluation, drawing)

    @property
    def confirmed(self) -> bool:
        return self.confirmed_frame is not None

    confusion: ClassConfusion | None = None  # how the detector mislabels classes; None: plain majority

    @property
    def cls(self) -> str:
        """The most likely true class given the labels of its matched detections (see :func:`track_class`)."""
        return track_class(self.votes, self.confusion)

    def box(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.filter.box())

    def vote(self, detection: BoxDetection) -> None:
        self.last_detection = detection
        count_score = self.votes.setdefault(detection.cls, [0, 0.0])
        count_score[0] += 1
        count_score[1] += float(detection.score)


@dataclass(frozen=True)
class TrackingStep:
    """What one :meth:`ByteTracker.update` did.

    ``matched``: tracks with a detection in this frame (new ones included); ``newly_confirmed``: tracks that
    reached ``min_hits`` on this frame; ``removed``: tracks dropped on this frame.
    """

    matched: list[Track]
    newly_confirmed: list[Track]
    removed: list[Track]


class ByteTracker:
    """Two-stage IoU tracker (see the module docstring for the rules and their parameters).

    Parameters
    ----------
    high_threshold, low_threshold : float
        Detections scoring at least ``high_threshold`` are matched first and may start a track; those
        between the two only extend an existing track (ByteTrack's second stage).
    match_iou, low_match_iou : float
        The IoU a confident (weak) detection needs with a track's predicted box to be matched to it.
    min_hits : int
        Hits before a track is confirmed (counted); ``max_age``: frames a track survives unmatched.
    class_confusion : ClassConfusion or None
        How the detector mislabels classes, for a track's class vote; None: plain majority.

    Examples
    --------
    A car seen on three frames, moving right, becomes one confirmed track on the third (``min_hits``):

    >>> from services.detector.detect import Detection
    >>> tracker = ByteTracker(min_hits=3)
    >>> steps = [tracker.update(i, [Detection("car", 0.9, (10.0 + 5 * i, 20, 60 + 5 * i, 50))]) for i in range(3)]
    >>> [len(step.newly_confirmed) for step in steps]
    [0, 0, 1]
    >>> track = tracker.tracks[0]
    >>> track.track_id, track.cls, track.confirmed_frame
    (1, 'car', 2)
    >>> len(tracker.update(3, []).matched)  # a frame without it: the track waits (max_age), unmatched
    0
    """

    def __init__(
        self,
        high_threshold: float = 0.3,
        low_threshold: float = 0.1,
        match_iou: float = 0.2,
        low_match_iou: float = 0.5,
        min_hits: int = 3,
        max_age: int = 10,
        class_confusion: ClassConfusion | None = None,
    ):
        if not 0.0 <= low_threshold <= high_threshold <= 1.0:
            raise ValueError(
                f"need 0 <= low_threshold <= high_threshold <= 1, got {low_threshold} and {high_threshold}"
            )
        if min_hits < 1:
            raise ValueError(f"min_hits must be >= 1, got {min_hits}")
        if max_age < 0:
            raise ValueError(f"max_age must be >= 0, got {max_age}")
        self.high_threshold = high_threshold
        self.low_threshold = low_threshold
        self.match_iou = match_iou
        self.low_match_iou = low_match_iou
        self.min_hits = min_hits
        self.max_age = max_age
        self.class_confusion = class_confusion
        self.tracks: list[Track] = []
        self._next_id = 1
        self._frame: int | None = None

    def update(self, frame_index: int, detections: Sequence[BoxDetection]) -> TrackingStep:
        """Process the detections of frame ``frame_index`` (strictly increasing; gaps = skipped frames)."""
        if self._frame is not None and frame_index <= self._frame:
            raise ValueError(f"frame_index must increase: got {frame_index} after {self._frame}")
        steps = 1 if self._frame is None else frame_index - self._frame
        self._frame = frame_index
        for track in self.tracks:
            track.filter.predict(steps)

        high = [d for d in detections if d.score >= self.high_threshold]
        low = [d for d in detections if self.low_threshold <= d.score < self.high_threshold]
        matched: dict[int, BoxDetection] = {}  # index into self.tracks -> detection

        all_boxes = self._track_boxes(range(len(self.tracks)))
        pairs = match_by_iou(iou_matrix(all_boxes, _boxes(high)), self.match_iou)
        matched.update({t: high[d] for t, d in pairs})
        used_high = {d for _, d in pairs}
        unmatched_high = [det for i, det in enumerate(high) if i not in used_high]

        # Stage 2 only for tracks seen on the previous processed frame: an old prediction is too vague
        # to be trusted with a weak detection.
        candidates = [i for i, t in enumerate(self.tracks) if i not in matched and t.misses == 0]
        pairs = match_by_iou(iou_matrix(self._track_boxes(candidates), _boxes(low)), self.low_match_iou)
        matched.update({candidates[t]: low[d] for t, d in pairs})

        newly_confirmed, removed, survivors = [], [], []
        for i, track in enumerate(self.tracks):
            if i in matched:
                if self._hit(track, matched[i], frame_index):
                    newly_confirmed.append(track)
                survivors.append(track)
            elif self._miss(track):
                survivors.append(track)
            else:
                removed.append(track)
        for det in unmatched_high:
            track = Track(self._next_id, BoxKalman(det.box), frame_index, confusion=self.class_confusion)
            track.vote(det)
            self._next_id += 1
            if self.min_hits <= 1:
                track.confirmed_frame = frame_index
                newly_confirmed.append(track)
            survivors.append(track)
        self.tracks = survivors
        seen_now = [t for t in survivors if t.last_frame == frame_index]
        return TrackingStep(seen_now, newly_confirmed, removed)

    def _track_boxes(self, indices) -> np.ndarray:
        return np.array([self.tracks[i].filter.box() for i in indices]).reshape(-1, 4)

    def _hit(self, track: Track, det: BoxDetection, frame_index: int) -> bool:
        """Apply a match; return True when this hit confirms the track."""
        track.filter.update(det.box)
        track.vote(det)
        track.hits += 1
        track.streak += 1
        track.misses = 0
        track.last_frame = frame_index
        if not track.confirmed and track.streak >= self.min_hits:
            track.confirmed_frame = frame_index
            return True
        return False

    def _miss(self, track: Track) -> bool:
        """Apply a miss; return True when the track survives it."""
        track.misses += 1
        track.streak = 0
        return track.confirmed and track.misses <= self.max_age


def _boxes(detections: Sequence[BoxDetection]) -> np.ndarray:
    return np.array([d.box for d in detections], dtype=np.float64).reshape(-1, 4)
