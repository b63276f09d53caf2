"""Per-edge vehicle counting between consecutive keyframes (pure: no bus, no files).

An :class:`EdgeCounter` is fed the detector's output frame by frame (``add_frame``) and, whenever SLAM
announces a new keyframe, asked for the count of the edge just closed (``close_edge(a, b, last_frame)``).
Frames are identified by their index in the camera stream; the edge ``a -> b`` owns the frames
``(previous last_frame, last_frame]`` (the first edge starts at ``first_frame``, default 0), so the keyframe's
own frame belongs to the edge it closes.

Two rules (``rule=``):

``"max_per_frame"`` - the reference method: per class, the largest number of detections in any single
    processed frame of the edge. Cheap and stateless, but a vehicle visible on two edges counts on both, and
    ten vehicles passing one at a time count as one.

``"tracked"`` (default) - detections are tracked across frames (:mod:`services.detector.box_tracking`,
    ByteTrack-style) and each *confirmed* track counts once, for its class, on the edge that owns the frame
    where it became countable (confirmed and wide enough, see below). Edge cases, by design:

    - a vehicle seen across a keyframe boundary counts once: on the edge where it became countable, never
      again on the next one (its track carries on; an identity is counted only once);
    - an occlusion (or missed detections) shorter than ``max_age`` processed frames keeps the identity, so
      the vehicle is not counted again when it reappears; a longer one starts a new track, which counts again;
    - tracks shorter than ``min_hits`` consecutive processed frames are never confirmed, hence never counted
      (filters one-frame false positives; a vehicle seen only once or twice is lost);
    - skipped frames (``add_frame(i, None)``, or indices never given) are neither hits nor misses: they do
      not break a track's streak and do not age it, but the motion model is stepped over them; they are
      reported as ``frames_skipped``. A long run of skipped frames therefore weakens association;
    - the class is the track's class (see *class confusion*) when the edge is closed; tracks whose class is not counted
      (e.g. ``bus`` when counting car and truck) are ignored.

Both rules first merge *split boxes* (``merge_split=True``): the detector sometimes returns a side view of
one car, 60-80 px wide, as two boxes side by side (measured, see docs/detector.md). Two boxes
are merged when they have about the same top, bottom and height, touch or overlap slightly horizontally, are
each narrow (w/h <= 1.6, half a car) and together have a car's side-view shape (2.2 <= w/h <= 3.4). Two real
cars side by side seen from behind normally leave a gap (lanes) and two parked cars seen from the side are
each wider than 1.6 h, so neither is merged. Two partly hidden parked cars in a row on a real KITTI 06 frame
made a pair of merged shape 1.8 (hence the 2.2 bound); no pair merges on 16 real KITTI frames we tried, but
cars overlapping at an oblique view could still be merged, rarely. ``merge_split=False`` turns it off.

Four rules against over-counting (measured on the synthetic KITTI 00 and 07 routes, docs/detector.md):

- *height check* (``ground=GroundPlane(...)``: the camera's horizon row and height; off without one): a box
  labelled truck that stands on a flat road less than 2.1 m tall is a car (the detector calls a quarter of
  close-up cars "truck"; their boxes measure 1.5-1.7 m, real trucks 2.5-3.7 m). ``ground=None`` (the default)
  turns it off (a camera that is not level, hills, or one whose height is unknown);
- *class confusion* (``class_confusion``): a track's class is the most likely true class given how the
  detector confuses labels (:func:`services.detector.box_tracking.track_class`); ``None``: plain majority;
- *wide hits* (``min_count_width``, ``wide_hits``): a confirmed track counts only once it has been matched
  ``wide_hits`` times with a box at least ``min_count_width`` px wide, on the edge where that happens. Far,
  small vehicles in a row of parked cars break into several short tracks whose boxes hop between
  neighbours; the one that grows near is the vehicle that is passed. (The truth counts the same way.)
- *nested trucks* (``nested_fraction``, ``nested_classes``): a truck track that becomes countable on a frame
  where at least 90 % of its box lies inside the box of another countable track, matched on the same frame and
  counted as a truck too, is not counted. The detector often returns two boxes on one truck that NMS keeps
  (IoU 0.3-0.4): one on the whole truck or drawn too long, one on its cab, cargo box or the part left of an
  occluder. Cars are left out: a car box inside a counted car's box is more often a second car behind the
  first (the near car's box grown over both) than a duplicate, so the rule would cost recall there.

Detections below ``score_threshold`` count for nothing directly: with ``"tracked"`` they can still extend
an existing track (ByteTrack's second stage) when at least ``low_score_threshold``; feed the counter
detections down to that lower threshold to benefit.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from services.detector.box_tracking import VEHICLE_CONFUSION, BoxDetection, ByteTracker, ClassConfusion, Track
from services.detector.defaults import CountRule
from services.detector.sightings import Sighting, SightingCollector

# Shape limits for merging the two halves of one split side view (see the module docstring).
MAX_PIECE_ASPECT = 1.6
MERGED_ASPECT_RANGE = (2.2, 3.4)
MAX_EDGE_MISALIGNMENT = 0.15  # top/bottom difference, relative to the taller box
MIN_HEIGHT_RATIO = 0.8
MAX_GAP = 0.1  # horizontal gap, relative to the taller box
MAX_HORIZONTAL_OVERLAP = 0.3  # relative to the narrower box; more overlap is NMS's business


@dataclass(frozen=True)
class GroundPlane:
    """A level camera ``camera_height`` m above a flat road whose horizon is image row ``horizon_row``.

    All from the camera (no defaults: the service builds it from the calibration's ``cy`` and height, the image
    height, and ``--camera-height``). ``image_rows``: boxes reaching the last rows are cut and not measured.
    ``first_row``: the first row the detector saw (0, or the top of its band, ``Detector(rows=...)``): boxes
    reaching it are cut by it and not measured either.
    """

    horizon_row: float
    camera_height: float
    image_rows: int
    first_row: float = 0.0

    def object_height(self, box: Sequence[float]) -> float | None:
        """Height in metres of an upright object standing on the road, from its box; None if unmeasurable.

        By similar triangles the distance is ``Z = f * camera_height / (bottom - horizon)`` and the height
        ``(bottom - top) * Z / f``, so ``f`` cancels. Not measured: boxes cut by the first or last row seen,
        and boxes whose bottom is within ``MIN_ROWS_BELOW_HORIZON`` rows of the horizon (far away, where a few
        rows of pitch or slope change the answer a lot).
        """
        _, top, _, bottom = box
        below = bottom - self.horizon_row
        if top <= self.first_row + 1.0 or bottom >= self.image_rows - 2 or below < MIN_ROWS_BELOW_HORIZON:
            return None
        return self.camera_height * (bottom - top) / below


MIN_ROWS_BELOW_HORIZON = 20.0  # about 60 m away with KITTI's focal length
# A truck track whose box lies this much inside the box of a truck already counted, on the same frame, is that
# truck again (a second box on its cab or cargo box, or inside a box drawn too long; docs/detector.md).
NESTED_FRACTION = 0.9
TRUCK_MIN_HEIGHT = 2.1  # m: box trucks and lorries are 2.5-4 m tall, cars 1.4-1.7 m (docs/detector.md)


def box_area(box: Sequence[float]) -> float:
    return max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0)


def intersection_area(a: Sequence[float], b: Sequence[float]) -> float:
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


def relabel_short_trucks(detections: Sequence[BoxDetection], ground: GroundPlane) -> list[BoxDetection]:
    """Detections labelled truck but less than :data:`TRUCK_MIN_HEIGHT` tall on the road become cars.

    The detector labels a car seen close up "truck" in a quarter of the frames (measured, docs/detector.md),
    but the flat-road height of those boxes is a car's (1.5-1.7 m) while real trucks measure 2.5-3.7 m.
    """
    out = []
    for det in detections:
        if det.cls == "truck":
            height = ground.object_height(det.box)
            if height is not None and height < TRUCK_MIN_HEIGHT:
                det = dataclasses.replace(det, cls="car")
        out.append(det)
    return out


@dataclass(frozen=True)
class EdgeTally:
    """The count of one edge ``a -> b`` over frames ``first_frame..last_frame`` (inclusive).

    ``counts``: class -> number (every counted class present, zeros included). ``frames_processed``: frames
    with a detector result; ``frames_skipped``: the other frames of the range. ``detections``: per processed
    frame ``(frame_index, detections after split merging)`` when the counter keeps them, else None.
    """

    a: int
    b: int
    counts: dict[str, int]
    rule: str
    first_frame: int
    last_frame: int
    frames_processed: int
    frames_skipped: int
    detections: tuple[tuple[int, tuple[BoxDetection, ...]], ...] | None = None
    sightings: tuple[Sighting, ...] = ()  # counted tracks that ended on these frames (landmarks.py)

    def as_dict(self) -> dict:
        """Plain JSON/msgpack-friendly fields; detections as ``[frame, [[cls, score, x1, y1, x2, y2]]]``."""
        out = dataclasses.asdict(self) if self.detections is None else {
            **{f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "detections"},
            "detections": [
                [frame, [[d.cls, float(d.score), *map(float, d.box)] for d in dets]]
                for frame, dets in self.detections
            ],
        }
        out["counts"] = dict(self.counts)
        out["sightings"] = [s.as_wire() for s in self.sightings]
        return out


def _is_split_pair(a: BoxDetection, b: BoxDetection) -> bool:
    left, right = (a, b) if a.box[0] <= b.box[0] else (b, a)
    lx1, ly1, lx2, ly2 = left.box
    rx1, ry1, rx2, ry2 = right.box
    lw, lh, rw, rh = lx2 - lx1, ly2 - ly1, rx2 - rx1, ry2 - ry1
    if min(lw, lh, rw, rh) <= 0:
        return False
    height = max(lh, rh)
    if min(lh, rh) / height < MIN_HEIGHT_RATIO:
        return False
    if abs(ly1 - ry1) > MAX_EDGE_MISALIGNMENT * height or abs(ly2 - ry2) > MAX_EDGE_MISALIGNMENT * height:
        return False
    if lw / lh > MAX_PIECE_ASPECT or rw / rh > MAX_PIECE_ASPECT:
        return False
    gap = rx1 - lx2  # negative when they overlap
    if gap > MAX_GAP * height or -gap > MAX_HORIZONTAL_OVERLAP * min(lw, rw):
        return False
    merged_aspect = (max(lx2, rx2) - lx1) / (max(ly2, ry2) - min(ly1, ry1))
    return MERGED_ASPECT_RANGE[0] <= merged_aspect <= MERGED_ASPECT_RANGE[1]


def _merge_pair(a: BoxDetection, b: BoxDetection) -> BoxDetection:
    best = a if a.score >= b.score else b
    box = (min(a.box[0], b.box[0]), min(a.box[1], b.box[1]), max(a.box[2], b.box[2]), max(a.box[3], b.box[3]))
    return dataclasses.replace(best, box=tuple(float(v) for v in box))


def merge_split_boxes(detections: Sequence[BoxDetection]) -> list[BoxDetection]:
    """Merge pairs of boxes that look like the two halves of one vehicle's side view (module docstring).

    Input: dataclass detections with ``cls``, ``score``, ``box``. Output: a new list where each merged pair
    is replaced by one detection (class and score of the stronger half, the union box). Greedy, closest
    pairs first; a box is merged at most once.
    """
    dets = list(detections)
    candidates = []
    for i in range(len(dets)):
        for j in range(i + 1, len(dets)):
            if _is_split_pair(dets[i], dets[j]):
                left, right = sorted((dets[i], dets[j]), key=lambda d: d.box[0])
                candidates.append((right.box[0] - left.box[2], i, j))
    used: set[int] = set()
    merged = []
    for _, i, j in sorted(candidates):
        if i not in used and j not in used:
            used.update((i, j))
            merged.append(_merge_pair(dets[i], dets[j]))
    return [d for k, d in enumerate(dets) if k not in used] + merged


@dataclass
class _Frame:
    index: int
    detections: tuple[BoxDetection, ...] | None  # None: skipped


class EdgeCounter:
    """Counts vehicles per edge from per-frame detections, with either rule (see the module docstring).

    ``classes``: the classes counted. ``score_threshold``: minimum score for a detection to count (and to
    start a track). ``low_score_threshold``: minimum score to extend a track (``"tracked"`` only).
    ``min_hits`` / ``max_age``: track confirmation and death, in processed frames. ``keep_detections``:
    attach per-frame detections to each :class:`EdgeTally`. ``first_frame``: first frame of the first edge.
    ``min_count_width`` / ``wide_hits``: a track counts once it had ``wide_hits`` boxes at least that wide (px).
    ``class_confusion``: P(label | class) for the track class (None: majority). ``ground``: the flat-road
    height check of truck labels (None: off). ``nested_fraction`` / ``nested_classes``: the nested-truck rule
    (None: off). ``counted_tracks``: track id -> class counted, and ``duplicate_tracks``: track id -> (class,
    id of the counted track it lay inside), both for evaluation.
    """

    def __init__(
        self,
        classes: Sequence[str] = ("car", "truck"),
        rule: str | CountRule = CountRule.TRACKED,
        score_threshold: float = 0.3,
        low_score_threshold: float = 0.1,
        min_hits: int = 3,
        max_age: int = 10,
        merge_split: bool = True,
        keep_detections: bool = False,
        first_frame: int = 0,
        min_count_width: float = 40.0,
        class_confusion: ClassConfusion | None = VEHICLE_CONFUSION,
        ground: GroundPlane | None = None,
        wide_hits: int = 2,
        nested_fraction: float | None = NESTED_FRACTION,
        nested_classes: Sequence[str] = ("truck",),
    ):
        try:
            self.rule = CountRule(rule)
        except ValueError:
            valid = ", ".join(r.value for r in CountRule)
            raise ValueError(f"unknown counting rule {rule!r}; valid rules: {valid}") from None
        self.classes = tuple(classes)
        if not self.classes:
            raise ValueError("classes must name at least one class to count")
        self.score_threshold = score_threshold
        self.merge_split = merge_split
        self.keep_detections = keep_detections
        self.tracker = ByteTracker(
            high_threshold=score_threshold, low_threshold=low_score_threshold,
            min_hits=min_hits, max_age=max_age, class_confusion=class_confusion,
        )
        self._pending: list[_Frame] = []
        self._confirmations: list[tuple[int, Track]] = []  # (frame confirmed, track), not yet counted
        # A sighting's class is decided over the whole track, from the boxes wide enough to count (sightings.py).
        self.sightings = SightingCollector(min_count_width, class_confusion, self.classes)
        self._edge_start = first_frame
        self._last_added: int | None = None
        self.counted_tracks: dict[int, str] = {}  # track id -> the class it was counted as (evaluation)
        self.min_count_width = float(min_count_width)
        self.ground = ground
        self._queued: set[int] = set()  # ids of tracks in _confirmations or counted
        self._wide_hits: dict[int, int] = {}  # track id -> hits with a box at least min_count_width wide
        self.wide_hits = int(wide_hits)
        if nested_fraction is not None and not 0.0 < nested_fraction <= 1.0:
            raise ValueError(f"nested_fraction must be in (0, 1] or None, got {nested_fraction}")
        self.nested_fraction = nested_fraction
        self.nested_classes = tuple(nested_classes)
        self._nested_in: dict[int, list[int]] = {}  # queued track id -> countable tracks its box lay inside
        self.duplicate_tracks: dict[int, tuple[str, int]] = {}  # not counted: id -> (class, id it lay inside)

    def add_frame(self, frame_index: int, detections: Sequence[BoxDetection] | None) -> None:
        """Record frame ``frame_index``'s detections, or ``None`` when the detector skipped that frame.

        Indices must increase strictly and must not fall into an edge that is already closed (ValueError).
        """
        if frame_index < self._edge_start:
            raise ValueError(
                f"frame {frame_index} belongs to an edge already closed "
                f"(the open edge starts at frame {self._edge_start})"
            )
        if self._last_added is not None and frame_index <= self._last_added:
            raise ValueError(f"frame indices must increase: got {frame_index} after {self._last_added}")
        self._last_added = frame_index
        if detections is None:
            self._pending.append(_Frame(frame_index, None))
            return
        dets = tuple(detections)
        if self.merge_split:
            dets = tuple(merge_split_boxes(dets))
        if self.ground is not None:
            dets = tuple(relabel_short_trucks(dets, self.ground))
        self._pending.append(_Frame(frame_index, dets))
        if self.rule is CountRule.TRACKED:
            step = self.tracker.update(frame_index, dets)
            for track in step.matched:
                box = track.last_detection.box
                if box[2] - box[0] >= self.min_count_width:
                    self._wide_hits[track.track_id] = self._wide_hits.get(track.track_id, 0) + 1
                if self._countable(track):
                    self._queue(frame_index, track)
            self.sightings.observe(frame_index, step)
            for track in step.removed:  # gone for good: forget its bookkeeping
                self._wide_hits.pop(track.track_id, None)
                self._queued.discard(track.track_id)

    def _countable(self, track: Track) -> bool:
        return track.confirmed and track.track_id not in self._queued and \
            self._wide_hits.get(track.track_id, 0) >= self.wide_hits

    def _queue(self, frame_index: int, track: Track) -> None:
        if self.nested_fraction is not None:
            self._nested_in[track.track_id] = self._containers(frame_index, track)
        self._queued.add(track.track_id)
        self._confirmations.append((frame_index, track))

    def _containers(self, frame_index: int, track: Track) -> list[int]:
        """Countable tracks matched on this frame whose box holds ``nested_fraction`` of ``track``'s box.

        Both boxes are this frame's detections, never a prediction: a Kalman box of an approaching truck that
        missed a frame overshoots (measured up to twice the truck's width), and would swallow its neighbours.
        """
        box = track.last_detection.box
        area = max(box_area(box), 1e-9)
        return [
            other.track_id for other in self.tracker.tracks
            if other is not track and other.track_id in self._queued and other.last_frame == frame_index
            and intersection_area(box, other.last_detection.box) / area >= self.nested_fraction
        ]

    def close_edge(self, a: int, b: int, last_frame_index: int) -> EdgeTally:
        """Close the edge ``a -> b`` whose last frame is ``last_frame_index`` and return its count.

        Frames added with larger indices stay for the next edge. ValueError if ``last_frame_index`` is before
        the start of this edge.
        """
        if last_frame_index < self._edge_start:
            raise ValueError(
                f"last_frame_index {last_frame_index} is before this edge's first frame {self._edge_start}"
            )
        frames = [f for f in self._pending if f.index <= last_frame_index]
        self._pending = [f for f in self._pending if f.index > last_frame_index]
        processed = [f for f in frames if f.detections is not None]
        if self.rule is CountRule.TRACKED:
            counts = self._count_confirmed(a, b, last_frame_index)
        else:
            counts = self._count_max_per_frame(processed)
        result = EdgeTally(
            a=a,
            b=b,
            counts=counts,
            rule=self.rule.value,
            first_frame=self._edge_start,
            last_frame=last_frame_index,
            frames_processed=len(processed),
            frames_skipped=last_frame_index - self._edge_start + 1 - len(processed),
            detections=tuple((f.index, f.detections) for f in processed) if self.keep_detections else None,
            sightings=self.sightings.take(),
        )
        self._edge_start = last_frame_index + 1
        return result

    def _count_max_per_frame(self, processed: list[_Frame]) -> dict[str, int]:
        counts = dict.fromkeys(self.classes, 0)
        for frame in processed:
            for cls in self.classes:
                n = sum(1 for d in frame.detections if d.cls == cls and d.score >= self.score_threshold)
                counts[cls] = max(counts[cls], n)
        return counts

    def finish_sightings(self) -> tuple[Sighting, ...]:
        """The sequence ended: every counted track still alive ends now; their sightings."""
        return self.sightings.finish_all()

    def _count_confirmed(self, a: int, b: int, last_frame_index: int) -> dict[str, int]:
        counts = dict.fromkeys(self.classes, 0)
        remaining = []
        for frame_index, track in self._confirmations:
            if frame_index > last_frame_index:
                remaining.append((frame_index, track))
                continue
            containers = self._nested_in.pop(track.track_id, [])
            if track.cls in counts:
                holder = self._holder_of_same_class(track.cls, containers)
                if holder is not None:  # a part or a second box of a vehicle already counted
                    self.duplicate_tracks[track.track_id] = (track.cls, holder)
                    continue
                counts[track.cls] += 1
                self.counted_tracks[track.track_id] = track.cls
                self.sightings.counted(track, a, b)
        self._confirmations = remaining
        return counts

    def _holder_of_same_class(self, cls: str, containers: list[int]) -> int | None:
        """The first of ``containers`` counted (or itself a duplicate) as ``cls``; None if none or not nested."""
        if cls not in self.nested_classes:
            return None
        for other in containers:
            other_cls = self.counted_tracks.get(other) or self.duplicate_tracks.get(other, (None,))[0]
            if other_cls == cls:
                return other
        return None
