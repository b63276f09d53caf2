"""Frame bookkeeping between the camera stream, SLAM's keyframes and the edge counter.

Frames reach the detector in index order but not all of them (a bounded queue drops the oldest
when detection falls behind). Keyframe events may arrive before or after the detector has got to
their frame. The pipeline buffers per-frame detections and feeds the counter strictly in frame
order, up to each keyframe boundary, so that:

- an edge (a, b) is closed only once every frame up to b's frame has been processed or is known
  to be skipped (a later frame was processed, or the sequence ended);
- the tracker sees frames in order, whatever the order of arrival of keyframe events;
- frames before the first keyframe belong to the first edge.

Plain data in, plain data out: the service feeds it from the bus and publishes what it returns.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from services.detector.counting import EdgeCounter, EdgeTally
from services.detector.detect import Detection
from services.detector.sightings import Sighting


@dataclass(order=True)
class Boundary:
    """The odometry edge a -> b, ending at b's frame index."""

    b_frame: int
    a: int = field(compare=False)
    b: int = field(compare=False)


@dataclass
class CountingPipeline:
    counter: EdgeCounter
    processed_up_to: int = -1  # highest frame index whose detections are known
    fed_up_to: int = -1  # highest frame index fed to the counter
    ended_at: int | None = None
    frames: dict[int, list[Detection]] = field(default_factory=dict)
    boundaries: list[Boundary] = field(default_factory=list)
    closed: set[tuple[int, int]] = field(default_factory=set)
    out_of_order: int = 0
    late_keyframes: int = 0
    orphan_sightings: tuple[Sighting, ...] = ()

    def add_frame(self, index: int, detections: list[Detection] | None) -> list[EdgeTally]:
        """Detections of frame ``index`` (None: the frame was corrupt and skipped)."""
        if index <= self.processed_up_to:
            self.out_of_order += 1  # a late duplicate or a restarted replay: never count twice
            return []
        if detections is not None:
            self.frames[index] = detections
        self.processed_up_to = index
        return self._close_ready()

    def add_keyframe(self, prev_id: int | None, kf_id: int, frame_index: int,
                     prev_frame_index: int | None = None) -> list[EdgeTally]:
        """A keyframe from SLAM; with ``prev_id`` it ends the edge ``prev_id -> kf_id``."""
        if prev_id is None or (prev_id, kf_id) in self.closed or \
                any((b.a, b.b) == (prev_id, kf_id) for b in self.boundaries):
            return self._close_ready()
        if frame_index <= self.fed_up_to:
            return [self._late_edge(prev_id, kf_id, frame_index, prev_frame_index)]
        self.boundaries.append(Boundary(frame_index, prev_id, kf_id))
        self.boundaries.sort()
        return self._close_ready()

    def _late_edge(self, a: int, b: int, last: int, prev_frame: int | None) -> EdgeTally:
        """An edge announced after its frames went to the counter with a later edge (e.g. a keyframe
        republished by a restarted SLAM): it gets an explicit zero with every frame reported skipped,
        so the planner is not left waiting and nobody is counted twice."""
        self.late_keyframes += 1
        self.closed.add((a, b))
        first = last if prev_frame is None else prev_frame + 1
        counts = {cls: 0 for cls in self.counter.classes}
        return EdgeTally(a, b, counts, self.counter.rule.value, first, last, 0, max(0, last - first + 1))

    def end_of_sequence(self, last_index: int) -> list[EdgeTally]:
        """Every frame up to ``last_index`` was sent: missing ones are skipped for good.

        The tracks still alive end here too; their sightings go with the last edge closed now, or, when no
        edge closes, into :attr:`orphan_sightings` for the caller to append to the last edge it published.
        """
        self.ended_at = last_index
        closed = self._close_ready()
        self._feed_through(last_index)
        leftover = self.counter.finish_sightings()
        if closed:
            last = closed[-1]
            closed[-1] = dataclasses.replace(last, sightings=last.sightings + leftover)
        else:
            self.orphan_sightings = self.orphan_sightings + leftover
        return closed

    def pending(self) -> list[tuple[int, int]]:
        return [(b.a, b.b) for b in self.boundaries]

    def _known_up_to(self) -> int:
        return max(self.processed_up_to, self.ended_at if self.ended_at is not None else -1)

    def _close_ready(self) -> list[EdgeTally]:
        ready = []
        while self.boundaries and self.boundaries[0].b_frame <= self._known_up_to():
            boundary = self.boundaries.pop(0)
            self._feed_through(boundary.b_frame)
            ready.append(self.counter.close_edge(boundary.a, boundary.b, boundary.b_frame))
            self.closed.add((boundary.a, boundary.b))
        return ready

    def _feed_through(self, last: int) -> None:
        # Only the frames held are fed: a message chose ``last`` (an end of sequence, a keyframe's frame), and
        # walking every index up to it froze the detector on a jump to 1e8 (issue 22). The counter needs no
        # entry for a skipped frame: an edge's skipped frames are its span minus the frames processed.
        held = sorted(index for index in self.frames if index <= last)
        for index in held:
            detections = self.frames.pop(index)
            if index > self.fed_up_to:  # an older one came too late for its edge: dropped, never counted twice
                self.counter.add_frame(index, detections)
        self.fed_up_to = max(self.fed_up_to, last)
