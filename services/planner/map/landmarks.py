"""Objects as landmarks: each counted track placed in the world, parked ones fused across passes.

The detector reports one *sighting* per counted track (``EdgeCounts.sightings``): its class, the keyframe edge
it was counted on, and camera-frame points of the object on a few frames (stereo depth inside its box,
services/detector/sightings.py). Here, with the keyframe poses SLAM publishes:

1. **Place.** Each point goes to the world with the camera pose of its frame, interpolated between the two
   keyframes around that frame (linear in position, spherical in rotation). Because the points stay in
   camera coordinates, every new pose-graph optimisation simply re-anchors them (:func:`build_landmarks` is
   re-run with the new poses).
2. **Moving or parked.** A track whose world points spread more than ``moving_spread`` metres from their
   median is *moving* (oncoming traffic, a car pulling out): it is not a landmark, it stays a per-pass count on
   its edge. Parked objects keep still in the world, whatever the camera does.
3. **Fuse.** Parked sightings of the same kind whose positions lie within ``fuse_radius`` metres (on the
   ground plane; ``truck_fuse_radius`` between two trucks, trucks being twice as long) are one landmark,
   whichever pass or track they came from: the same parked car seen on three passes, or one truck the tracker
   split into two tracks, is counted once. Greedy in the order the tracks were seen, against the running mean
   of each landmark. Vehicle classes (car, truck, bus) fuse with each other and the landmark takes the class
   most of its sightings had (ties: the first seen): the detector calls the same parked car a truck on one
   pass now and then, and that must not make two objects. Any other class (a stop sign, a traffic light)
   fuses only with its own class.

The camera sees the near surface of an object, not its centre: each point is pushed ``surface_to_centre``
metres further along its viewing ray before it is placed: a little less than half the length of the class
(1.8 m for a car, 3.2 m for a truck), since a parked vehicle is mostly seen from behind or ahead while the
camera drives up to it. Measured on 819 vehicle boxes of the synthetic KITTI 00 drive: stereo range (ground
plane) short of the centre by 1.7-2.1 m for cars and 3.2-3.8 m for trucks (medians at 5-15, 15-30, 30+ m).
Stereo depth error grows with range (about 1 % of range per 0.1 px of disparity error at 40 m on KITTI), so
the fuse radius grows by ``range_slack`` times the range of the farther of the two sightings (its nearest
point): a car seen only from 50 m away on one pass still fuses with the same car passed at 5 m on another.
A parked vehicle's points also wander along its body while the camera passes it (the box is cut by the
image border, the seen face turns from rear to side): hence ``moving_spread`` of 8 m, more than a car's
length and less than what oncoming traffic covers in the second a track lasts; and a track needs 4 points
or more to be called moving (with 2 or 3, one bad depth decides).

Tracks without any stereo point (too far, no texture, calibration not known yet) are not landmarks either;
like moving ones they are counted per pass on their edge (see :func:`transient_counts`).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from shared.messages import Sighting

GROUND = (0, 2)  # x and z: the ground plane of the first camera (y points down)
VEHICLES = frozenset({"car", "truck", "bus"})  # classes that fuse with each other (module docstring)


@dataclass(frozen=True)
class LandmarkSettings:
    """Thresholds of the landmark rules (docs/places.md says why these values)."""

    fuse_radius: float = 2.5
    truck_fuse_radius: float = 6.0
    range_slack: float = 0.04  # extra fuse radius per metre of range of the farther sighting
    moving_spread: float = 8.0
    moving_min_points: int = 4  # fewer points: one bad depth would make a parked car "move"
    surface_to_centre: tuple[tuple[str, float], ...] = (("car", 1.8), ("truck", 3.2), ("bus", 3.2))
    other_surface_to_centre: float = 0.3


@dataclass(frozen=True)
class SightingRecord:
    """A counted track as the planner keeps it: the edge it was counted on, camera-frame points per frame."""

    track: int
    cls: str
    a: int
    b: int
    points: tuple[tuple[int, float, float, float], ...]

    @classmethod
    def from_wire(cls, item: Sighting) -> SightingRecord:
        """From one ``EdgeCounts.sightings`` item (shared/messages.py ``Sighting``, validated there)."""
        return cls(item.track, item.cls, item.a, item.b,
                   tuple((int(p[0]), float(p[1]), float(p[2]), float(p[3])) for p in item.points))

    @property
    def first_frame(self) -> int:
        return min((p[0] for p in self.points), default=-1)

    @property
    def range(self) -> float:
        """Distance of its nearest point from the camera (metres; inf without points)."""
        return min((math.sqrt(x * x + y * y + z * z) for _, x, y, z in self.points), default=math.inf)


@dataclass
class Landmark:
    """One physical object: class, world position (mean of its sightings), frames and sighting count."""

    id: int
    cls: str
    position: tuple[float, float, float]
    first_frame: int
    last_frame: int
    sightings: int = 1
    tracks: list[int] = field(default_factory=list)
    edge: tuple[int, int] | None = None  # the place-graph edge it is counted on (set by the place graph)

    def as_json(self) -> dict:
        return {"id": self.id, "class": self.cls, "position": [round(v, 3) for v in self.position],
                "first_frame": self.first_frame, "last_frame": self.last_frame, "sightings": self.sightings,
                "tracks": list(self.tracks), "edge": list(self.edge) if self.edge is not None else None}


class PoseTrack:
    """Camera-to-world pose at any frame index, interpolated between keyframes.

    >>> eye = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0]
    >>> ahead = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 10.0]
    >>> track = PoseTrack([(0, eye), (10, ahead)])
    >>> track.to_world(5, (1.0, 0.0, 2.0)).round(3).tolist()
    [1.0, 0.0, 7.0]
    """

    def __init__(self, frames_and_poses: Iterable[tuple[int, Sequence[float]]]) -> None:
        items = sorted(frames_and_poses, key=lambda item: item[0])
        self.frames = [int(f) for f, _ in items]
        poses = np.array([np.reshape(np.asarray(p, float), (3, 4)) for _, p in items]).reshape(-1, 3, 4)
        self.translations = poses[:, :, 3]
        self.rotations = Rotation.from_matrix(_orthonormal(poses[:, :, :3])) if len(items) else None
        self._relative: np.ndarray | None = None  # rotation vector from each keyframe to the next

    def to_world(self, frame: int, point: Sequence[float]) -> np.ndarray:
        """World coordinates of camera-frame ``point`` seen on ``frame`` (clamped to the keyframe range)."""
        if not self.frames:
            raise ValueError("no keyframes to place a point with")
        j = bisect.bisect_left(self.frames, frame)
        if j <= 0 or j >= len(self.frames):
            k = 0 if j <= 0 else len(self.frames) - 1
            rotation, translation = self.rotations[k], self.translations[k]
        else:
            f0, f1 = self.frames[j - 1], self.frames[j]
            t = 0.0 if f1 == f0 else (frame - f0) / (f1 - f0)
            rotation = Slerp([0.0, 1.0], self.rotations[[j - 1, j]])(t)
            translation = (1 - t) * self.translations[j - 1] + t * self.translations[j]
        return rotation.apply(np.asarray(point, float)) + translation


    def to_world_many(self, frames: np.ndarray, points: np.ndarray) -> np.ndarray:
        """:meth:`to_world` for arrays of frames ``(N,)`` and camera-frame points ``(N, 3)`` at once."""
        if not self.frames:
            raise ValueError("no keyframes to place a point with")
        keyed = np.asarray(self.frames, float)
        if len(keyed) == 1:
            return self.rotations[[0] * len(points)].apply(points) + self.translations[0]
        j = np.clip(np.searchsorted(keyed, frames, side="left"), 1, len(keyed) - 1)
        f0, f1 = keyed[j - 1], keyed[j]
        t = np.clip((frames - f0) / np.where(f1 > f0, f1 - f0, 1.0), 0.0, 1.0)
        if self._relative is None:
            self._relative = (self.rotations[:-1].inv() * self.rotations[1:]).as_rotvec()
        rotation = self.rotations[j - 1] * Rotation.from_rotvec(t[:, None] * self._relative[j - 1])
        translation = (1 - t)[:, None] * self.translations[j - 1] + t[:, None] * self.translations[j]
        return rotation.apply(points) + translation


def _orthonormal(matrices: np.ndarray) -> np.ndarray:
    """Nearest rotations (poses carried as floats drift a little from orthonormal)."""
    u, _, vt = np.linalg.svd(matrices)
    fixed = u @ vt
    flip = np.linalg.det(fixed) < 0
    u[flip, :, -1] *= -1
    return u @ vt


@dataclass(frozen=True)
class PlacedSighting:
    """A sighting in the world: median position, spread of its points, moving or not."""

    record: SightingRecord
    position: tuple[float, float, float] | None
    spread: float
    moving: bool


def place_sightings(records: Sequence[SightingRecord], poses: PoseTrack,
                    settings: LandmarkSettings) -> list[PlacedSighting]:
    """World position (median of its points) of each sighting and whether it moved (module docstring).

    Moving: the median of the earlier half of its points (by frame) and that of the later half lie more than
    ``moving_spread`` apart. Noise spreads the points of a parked car, but it does not move their middle.
    All points of all sightings are placed in one vectorised pass (a map holds thousands).
    """
    push = dict(settings.surface_to_centre)
    points = [(i, f, _centre_of(x, y, z, push.get(r.cls, settings.other_surface_to_centre)))
              for i, r in enumerate(records) for f, x, y, z in sorted(r.points)]
    if not points or not poses.frames:
        return [PlacedSighting(r, None, 0.0, False) for r in records]
    world = poses.to_world_many(np.array([f for _, f, _ in points]), np.array([p for _, _, p in points])).tolist()
    out, k = [], 0
    for record in records:
        n = len(record.points)
        mine, k = world[k:k + n], k + n
        if not mine:
            out.append(PlacedSighting(record, None, 0.0, False))
            continue
        half = max(1, len(mine) // 2)
        early, late = _median(mine[:half]), _median(mine[-half:])
        spread = math.hypot(early[0] - late[0], early[2] - late[2])
        moving = len(mine) >= settings.moving_min_points and spread > settings.moving_spread
        out.append(PlacedSighting(record, _median(mine), spread, moving))
    return out


def _median(rows: list[list[float]]) -> tuple[float, float, float]:
    """Per-coordinate median of a few 3-D points (plain Python: faster than numpy for a handful)."""
    def middle(values: list[float]) -> float:
        values = sorted(values)
        m = len(values) // 2
        return values[m] if len(values) % 2 else 0.5 * (values[m - 1] + values[m])

    return (middle([r[0] for r in rows]), middle([r[1] for r in rows]), middle([r[2] for r in rows]))


def _centre_of(x: float, y: float, z: float, push: float) -> tuple[float, float, float]:
    """The point ``push`` metres further along its viewing ray (from the seen surface to the object's middle)."""
    norm = math.sqrt(x * x + y * y + z * z)
    if norm < 1e-9:
        return (x, y, z)
    k = (norm + push) / norm
    return (x * k, y * k, z * k)


def _kind(cls: str) -> str:
    return "vehicle" if cls in VEHICLES else cls


def build_landmarks(placed: Sequence[PlacedSighting], settings: LandmarkSettings) -> list[Landmark]:
    """Fuse parked, located sightings into landmarks (see the module docstring); ids follow first sighting.

    >>> rec = lambda t, f: SightingRecord(t, "car", 0, 1, ((f, 0.0, 0.0, 0.0),))
    >>> seen = [PlacedSighting(rec(1, 5), (10.0, 0.0, 3.0), 0.1, False),
    ...         PlacedSighting(rec(7, 90), (10.8, 0.0, 3.4), 0.2, False),   # the same car, next pass
    ...         PlacedSighting(rec(8, 91), (16.0, 0.0, 3.0), 0.2, False)]   # the car behind it
    >>> [(lm.id, lm.sightings, lm.tracks) for lm in build_landmarks(seen, LandmarkSettings())]
    [(0, 2, [1, 7]), (1, 1, [8])]
    """
    parked = [p for p in placed if p.position is not None and not p.moving]
    parked.sort(key=lambda p: (p.record.first_frame, p.record.track))
    landmarks: list[Landmark] = []
    sums: list[np.ndarray] = []
    votes: list[dict[str, int]] = []
    ranges: list[float] = []  # per landmark: the range of its nearest sighting
    cell = max(settings.fuse_radius, settings.truck_fuse_radius) + settings.range_slack * 80.0
    grid: dict[tuple[int, int], list[int]] = {}
    for p in parked:
        pos = np.asarray(p.position)
        key = (math.floor(pos[0] / cell), math.floor(pos[2] / cell))
        best, best_d = None, math.inf
        for dx in (-1, 0, 1):
            for dz in (-1, 0, 1):
                for i in grid.get((key[0] + dx, key[1] + dz), ()):
                    lm = landmarks[i]
                    if _kind(lm.cls) != _kind(p.record.cls):
                        continue
                    # The long radius only between two trucks: a car parked behind a truck stays a car.
                    both_trucks = lm.cls == "truck" and p.record.cls == "truck"
                    radius = settings.truck_fuse_radius if both_trucks else settings.fuse_radius
                    radius += settings.range_slack * max(ranges[i], p.record.range)
                    d = math.hypot(lm.position[0] - pos[0], lm.position[2] - pos[2])
                    if d <= radius and d < best_d:
                        best, best_d = i, d
        frames = [f for f, *_ in p.record.points]
        if best is None:
            landmarks.append(Landmark(len(landmarks), p.record.cls, tuple(pos.tolist()), min(frames), max(frames),
                                      1, [p.record.track]))
            sums.append(pos.copy())
            votes.append({p.record.cls: 1})
            ranges.append(p.record.range)
            grid.setdefault(key, []).append(len(landmarks) - 1)
            continue
        lm = landmarks[best]
        sums[best] += pos
        lm.sightings += 1
        lm.tracks.append(p.record.track)
        lm.position = tuple((sums[best] / lm.sightings).tolist())
        lm.first_frame, lm.last_frame = min(lm.first_frame, min(frames)), max(lm.last_frame, max(frames))
        votes[best][p.record.cls] = votes[best].get(p.record.cls, 0) + 1
        ranges[best] = min(ranges[best], p.record.range)
        lm.cls = max(votes[best].items(), key=lambda item: item[1])[0]  # dicts keep order: ties go to the first
    return landmarks


def transient_counts(counts: Mapping[tuple[int, int], Mapping[str, int]], placed: Sequence[PlacedSighting],
                     classes: Sequence[str]) -> dict[tuple[int, int], dict[str, int]]:
    """Per keyframe edge, the counted objects that are *not* landmarks (moving, unlocated, or still in view).

    The edge's count from the detector, less its sightings that became landmarks: what is left is counted per
    pass on that edge, as the keyframe layer does (:func:`take_counted`).
    """
    in_landmarks: dict[tuple[int, int], list[str]] = {}
    for p in placed:
        if p.position is not None and not p.moving:
            in_landmarks.setdefault(_key(p.record.a, p.record.b), []).append(p.record.cls)
    out = {}
    for edge, held in counts.items():
        left = {c: int(held.get(c, 0)) for c in classes}
        for cls in in_landmarks.get(edge, ()):
            take_counted(left, cls)
        out[edge] = left
    return out


def take_counted(left: dict[str, int], cls: str) -> None:
    """Remove the one object a sighting of class ``cls`` stands for from an edge's count ``left`` (in place).

    A sighting's class is its track's over the whole track, the count's the class the track had when it was
    counted (services/detector/sightings.py): a far truck counted as a car is a truck sighting. So when the edge
    holds no ``cls`` left, the object is one of the edge's other vehicles, and a vehicle sighting takes one of
    another vehicle class instead; otherwise the car would be counted twice, once as the truck landmark and
    once as a car left on the edge.

    >>> left = {"car": 1, "truck": 0}
    >>> take_counted(left, "truck"); left
    {'car': 0, 'truck': 0}
    >>> take_counted(left, "car"); left   # nothing left to take: counts never go negative
    {'car': 0, 'truck': 0}
    """
    if left.get(cls, 0) > 0:
        left[cls] -= 1
        return
    if cls not in VEHICLES:
        return
    other = next((c for c in left if c in VEHICLES and c != cls and left[c] > 0), None)
    if other is not None:
        left[other] -= 1


def _key(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a <= b else (b, a)
