"""Where each counted object is: stereo depth inside its box, and one *sighting* per track.

The planner turns objects into landmarks that are counted once however often the camera passes them
(docs/places.md). For that it needs, per counted track, where the object was relative to the camera on a few
frames; the detector is the only process that has both the boxes and the stereo pair, so it measures that
here and the planner places it in the world with the keyframe poses (which it re-reads whenever SLAM
optimises them).

Stereo depth of a box (:func:`box_point`): the central patch of the box in the left image (the middle
``PATCH_FRACTION`` of its width and height, where the object is and the background is not) is searched along
the same rows of the right image with normalised cross-correlation; the best disparity ``d`` (refined to
sub-pixel by a parabola through the peak) gives ``Z = fx * baseline / d``, then ``X`` and ``Y`` from the
patch centre. A patch without texture, a weak or ambiguous correlation peak, or a disparity at the search
limit gives no point, and so does a range that disagrees with the box's height for the class
(:func:`plausible_range`: the patch hit the background or another object): an object without a position is
still counted, only not fused across passes.

A :class:`SightingCollector` follows the tracker: for each track matched on a frame it keeps the camera-frame
point of the detection matched to it, and when the track ends it
yields a :class:`Sighting` with the edge the track was counted on and at most ``MAX_OBSERVATIONS`` points,
the nearest ones (depth error grows with the square of the distance).

The sighting's class is the track's class over its whole life (:func:`sighting_class`), not the class it had
when it was counted: a track counts early, as soon as two of its boxes are 40 px wide, and a truck far away is
labelled "car" by the detector on most frames (its box then covers only the lower part of the truck: 0.9-1.8 m
tall on the flat road); close up the same track says truck on every frame. Only labels of boxes at least
``min_width`` px wide (the counter's ``min_count_width``) are evidence; a track without any keeps the class it
was counted as. The edge's count keeps the class counted; the planner's landmark takes the sighting's
(docs/detector.md, "The class of a landmark").
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.detector.box_tracking import BoxDetection, ClassConfusion, Track, TrackingStep, track_class
from shared.camera import StereoCamera
from shared.messages import Sighting as WireSighting

PATCH_FRACTION = 0.5  # of the box width and height, centred
MIN_PATCH = 6  # pixels; smaller boxes are too far for a useful depth
MAX_PATCH = (48, 32)  # pixels (width, height)
MIN_TEXTURE = 4.0  # grey-level standard deviation of the patch
MIN_PEAK = 0.6  # normalised cross-correlation of the best match
MAX_DISPARITY = 192
MAX_RANGE = 80.0  # metres; farther points are dropped (disparity under 5 px on KITTI: the error nears 20 %)
MAX_OBSERVATIONS = 8
# Typical heights (m) of objects that stand on the road: a stereo range far from what the box's height in
# pixels says (``fy * height / pixels``) is a mismatch (the patch hit the background or another object).
# A COCO "stop sign" box is the plate, not the pole: 0.75 m across the flats (the US/EU standard 750 mm).
TYPICAL_HEIGHT = {"car": 1.5, "truck": 3.2, "bus": 3.2, "person": 1.7, "bicycle": 1.6, "motorcycle": 1.5,
                  "stop sign": 0.75}
SIZE_RANGE_RATIO = (0.4, 2.5)  # allowed stereo range / size range (the box may be cut by the image border)


@dataclass(frozen=True)
class LocatedDetection:
    """A detection plus its camera-frame point ``(x, y, z)`` in metres (x right, y down, z forward), or None."""

    cls: str
    score: float
    box: tuple[float, float, float, float]
    point: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Sighting:
    """One counted track: its class, the edge ``a -> b`` it was counted on, and camera-frame points per frame.

    ``cls``: the track's class from the labels of all its wide boxes (:func:`sighting_class`), which may
    differ from the class its edge counted it as.

    ``points``: ``(frame_index, x, y, z)`` tuples, nearest first. Empty when no frame gave a depth.
    """

    track: int
    cls: str
    a: int
    b: int
    points: tuple[tuple[int, float, float, float], ...]

    def as_wire(self) -> WireSighting:
        """The typed sub-message of ``EdgeCounts.sightings`` (shared/messages.py), points rounded to mm."""
        return WireSighting(self.track, self.cls, self.a, self.b,
                            [[int(f), round(x, 3), round(y, 3), round(z, 3)] for f, x, y, z in self.points])


def box_point(left: np.ndarray, right: np.ndarray, box: Sequence[float],
              camera: StereoCamera) -> tuple[float, float, float] | None:
    """Camera-frame point of the object in ``box`` from the rectified grey stereo pair, or None.

    >>> rng = np.random.default_rng(0)
    >>> right = rng.integers(0, 255, (120, 300)).astype(np.uint8)
    >>> left = np.roll(right, 20, axis=1)              # everything at disparity 20
    >>> cam = StereoCamera(fx=500.0, fy=500.0, cx=150.0, cy=60.0, baseline=0.5, width=300, height=120)
    >>> x, y, z = box_point(left, right, (120, 40, 180, 80), cam)
    >>> round(z, 2)                                    # 500 * 0.5 / 20
    12.5
    """
    height, width = left.shape[:2]
    x1, y1, x2, y2 = (float(v) for v in box)
    # A larger patch adds cost (area x search width), not precision: the middle MAX_PATCH pixels suffice.
    pw = min(MAX_PATCH[0], max(MIN_PATCH, int((x2 - x1) * PATCH_FRACTION)))
    ph = min(MAX_PATCH[1], max(MIN_PATCH, int((y2 - y1) * PATCH_FRACTION)))
    u0 = int(round((x1 + x2) / 2 - pw / 2))
    v0 = int(round((y1 + y2) / 2 - ph / 2))
    if x2 - x1 < MIN_PATCH or y2 - y1 < MIN_PATCH or u0 < 1 or v0 < 0 or u0 + pw > width or v0 + ph > height:
        return None
    patch = left[v0:v0 + ph, u0:u0 + pw]
    if float(patch.std()) < MIN_TEXTURE:
        return None
    max_d = min(MAX_DISPARITY, u0)
    strip = right[v0:v0 + ph, u0 - max_d:u0 + pw]  # the patch's rows, shifted left by 0..max_d
    scores = cv2.matchTemplate(strip, patch, cv2.TM_CCOEFF_NORMED)[0][::-1]  # index = disparity
    d = int(np.argmax(scores))
    peak = float(scores[d])
    if peak < MIN_PEAK or d <= 0 or d >= len(scores) - 1:
        return None
    d_sub = d + _parabola_offset(scores[d - 1], peak, scores[d + 1])
    if d_sub <= 0.5:
        return None
    z = camera.fx * camera.baseline / d_sub
    if z > MAX_RANGE:
        return None
    u, v = u0 + pw / 2.0, v0 + ph / 2.0
    return (float((u - camera.cx) * z / camera.fx), float((v - camera.cy) * z / camera.fy), float(z))


def plausible_range(cls: str, box: Sequence[float], z: float, fy: float) -> bool:
    """Whether stereo range ``z`` agrees with the box height for an object of class ``cls``.

    >>> plausible_range("car", (0, 100, 50, 130), 36.0, 700.0)   # 30 px tall: about 35 m
    True
    >>> plausible_range("car", (0, 100, 50, 130), 4.0, 700.0)
    False
    """
    height = TYPICAL_HEIGHT.get(cls)
    pixels = float(box[3]) - float(box[1])
    if height is None or pixels <= 0:
        return True
    expected = fy * height / pixels
    return SIZE_RANGE_RATIO[0] * expected <= z <= SIZE_RANGE_RATIO[1] * expected


def _parabola_offset(before: float, peak: float, after: float) -> float:
    denominator = before - 2.0 * peak + after
    return 0.0 if abs(denominator) < 1e-9 else 0.5 * (before - after) / denominator


def locate(detections: Iterable[BoxDetection], left: np.ndarray, right: np.ndarray,
           camera: StereoCamera | None) -> list[LocatedDetection]:
    """Each detection with its stereo point (None for every one when the calibration is not known yet)."""
    located = []
    for d in detections:
        point = None if camera is None else box_point(left, right, d.box, camera)
        if point is not None and not plausible_range(d.cls, d.box, point[2], camera.fy):
            point = None
        located.append(LocatedDetection(d.cls, float(d.score), tuple(d.box), point))
    return located


def sighting_class(votes: dict[str, list[float]], counted_as: str, classes: Sequence[str] | None,
                   confusion: ClassConfusion | None) -> str:
    """The class of a counted track from its wide boxes' labels (module docstring).

    ``votes``: label -> [count, summed score] of the track's boxes at least the counter's width; the most likely
    class given how the detector confuses labels (:func:`~services.detector.box_tracking.track_class`). No such
    label, or a most likely class outside ``classes`` (the counted ones; None: any): ``counted_as``.

    >>> from services.detector.box_tracking import VEHICLE_CONFUSION
    >>> sighting_class({"car": [3, 1.0], "truck": [12, 8.4]}, "car", ("car", "truck"), VEHICLE_CONFUSION)
    'truck'
    >>> sighting_class({}, "car", ("car", "truck"), VEHICLE_CONFUSION)
    'car'
    """
    if not votes:
        return counted_as
    cls = track_class(votes, confusion)
    return cls if classes is None or cls in classes else counted_as


@dataclass
class _TrackPoints:
    track: Track
    points: list[tuple[int, float, float, float]] = field(default_factory=list)
    counted_on: tuple[int, int] | None = None
    counted_as: str = ""
    wide_votes: dict[str, list[float]] = field(default_factory=dict)  # label -> [count, summed score]


class SightingCollector:
    """Collects per-track points from tracking steps and yields a :class:`Sighting` when a counted track ends.

    ``min_width`` (px), ``confusion`` and ``classes``: how the sighting's class is decided over the whole
    track (:func:`sighting_class`); the defaults (0 px, no table, any class) make it the plain majority of
    all its labels.
    """

    def __init__(self, min_width: float = 0.0, confusion: ClassConfusion | None = None,
                 classes: Sequence[str] | None = None) -> None:
        self._tracks: dict[int, _TrackPoints] = {}
        self._ready: list[Sighting] = []
        self.min_width = float(min_width)
        self.confusion = confusion
        self.classes = None if classes is None else tuple(classes)

    def observe(self, frame_index: int, step: TrackingStep) -> None:
        """Record the points of the tracks matched on ``frame_index`` (their detection's) and the labels of
        their wide boxes; retire the removed."""
        for track in step.matched:
            entry = self._tracks.setdefault(track.track_id, _TrackPoints(track))
            detection = track.last_detection
            point = getattr(detection, "point", None)
            if point is not None:
                entry.points.append((frame_index, *point))
            if detection is not None and detection.box[2] - detection.box[0] >= self.min_width:
                tally = entry.wide_votes.setdefault(detection.cls, [0, 0.0])
                tally[0] += 1
                tally[1] += float(detection.score)
        for track in step.removed:
            self._retire(track.track_id)

    def counted(self, track: Track, a: int, b: int) -> None:
        """``track`` was counted on the edge ``a -> b``: it will yield a sighting when it ends."""
        entry = self._tracks.setdefault(track.track_id, _TrackPoints(track))
        # The class it was counted as: the sighting's class when no wide box gave a label (sighting_class).
        entry.counted_on, entry.counted_as = (a, b), track.cls

    def take(self) -> tuple[Sighting, ...]:
        """The sightings of the counted tracks that ended since the last call."""
        ready, self._ready = tuple(self._ready), []
        return ready

    def finish_all(self) -> tuple[Sighting, ...]:
        """End every track now (the sequence ended) and return everything not yet taken."""
        for track_id in list(self._tracks):
            self._retire(track_id)
        return self.take()

    def _retire(self, track_id: int) -> None:
        entry = self._tracks.pop(track_id, None)
        if entry is None or entry.counted_on is None:
            return  # never counted (too short, or a class not counted): no landmark either
        nearest = sorted(entry.points, key=lambda p: p[3])[:MAX_OBSERVATIONS]
        a, b = entry.counted_on
        cls = sighting_class(entry.wide_votes, entry.counted_as, self.classes, self.confusion)
        self._ready.append(Sighting(track_id, cls, a, b, tuple(nearest)))
