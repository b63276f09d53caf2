"""Objects as landmarks: each counted track placed in the world, parked ones fused across passes.

The detector reports one *sighting* per counted track (``EdgeCounts.sightings``): its class, the keyframe edge
it was counted on, and camera-frame points of the object on a few frames (stereo depth inside its box,
services/detector/landmarks.py). Here, with the keyframe poses SLAM publishes:

1. **Place.** Each point goes to the world with the camera pose of its frame, interpolated between the two
   keyframes around that frame (linear in position, spherical in rotation). Because the points stay in
   camera coordinates, every new pose-graph optimisation simply re-anchors them (:func:`build_landmarks` is
   re-run with the new poses).
2. **Moving or parked.** A track whose world points spread more than ``moving_spread`` metres from their
   median is *moving* (oncoming traffic, a car pulling out): it is not a landmark, it stays a per-pass count on
   its edge. Parked objects keep still in the world, whatever the camera does.
3. **Fuse.** Parked sightings of the same kind whose positions lie within ``fuse_radius`` metres (on the
   ground plane; ``truck_fuse_radius`` when a truck is involved, trucks being twice as long) are one landmark,
   whichever pass or track they came from: the same parked car seen on three passes, or one truck the tracker
   split into two tracks, is counted once. Greedy in the order the tracks were seen, against the running mean
   of each landmark. Vehicle classes (car, truck, bus) fuse with each other and the landmark takes the class
   most of its sightings had (ties: the first seen): the detector calls the same parked car a truck on one
   pass now and then, and that must not make two objects. Any other class (a stop sign, a traffic light)
   fuses only with its own class.

The camera sees the near surface of an object, not its centre: each point is pushed ``surface_to_centre``
metres further along its viewing ray (half a car's width) before it is placed.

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

GROUND = (0, 2)  # x and z: the ground plane of the first camera (y points down)
VEHICLES = frozenset({"car", "truck", "bus"})  # classes that fuse with each other (module docstring)


@dataclass(frozen=True)
class LandmarkSettings:
    """Thresholds of the landmark rules (docs/places.md says why these values)."""

    fuse_radius: float = 2.5
    truck_fuse_radius: float = 4.0
    moving_spread: float = 3.0
    surface_to_centre: float = 0.9


@dataclass(frozen=True)
class SightingRecord:
    """A counted track as the planner keeps it: the edge it was counted on, camera-frame points per frame."""

    track: int
    cls: str
    a: int
    b: int
    points: tuple[tuple[int, float, float, float], ...]

    @classmethod
    def from_wire(cls, item: Mapping) -> SightingRecord:
        """From one ``EdgeCounts.sightings`` item (validated by shared/messages.py)."""
        return cls(int(item["track"]), str(item["cls"]), int(item["a"]), int(item["b"]),
                   tuple((int(p[0]), float(p[1]), float(p[2]), float(p[3])) for p in item["points"]))

    @property
    def first_frame(self) -> int:
        return min((p[0] for p in self.points), default=-1)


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


def place_sighting(record: SightingRecord, poses: PoseTrack, settings: LandmarkSettings) -> PlacedSighting:
    """World position (median of its points) of one sighting and whether it moved (see the module docstring).

    Moving: the median of the earlier half of its points (by frame) and that of the later half lie more than
    ``moving_spread`` apart. Noise spreads the points of a parked car, but it does not move their middle.
    """
    if not record.points or not poses.frames:
        return PlacedSighting(record, None, 0.0, False)
    by_frame = sorted(record.points)
    world = np.array([poses.to_world(f, _centre_of(x, y, z, settings.surface_to_centre)) for f, x, y, z in by_frame])
    median = np.median(world, axis=0)
    half = max(1, len(world) // 2)
    early, late = np.median(world[:half], axis=0), np.median(world[-half:], axis=0)
    spread = float(np.linalg.norm(early[list(GROUND)] - late[list(GROUND)]))
    return PlacedSighting(record, tuple(float(v) for v in median), spread, spread > settings.moving_spread)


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
    cell = max(settings.fuse_radius, settings.truck_fuse_radius)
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
                    radius = settings.truck_fuse_radius if "truck" in (lm.cls, p.record.cls) else settings.fuse_radius
                    d = math.hypot(lm.position[0] - pos[0], lm.position[2] - pos[2])
                    if d <= radius and d < best_d:
                        best, best_d = i, d
        frames = [f for f, *_ in p.record.points]
        if best is None:
            landmarks.append(Landmark(len(landmarks), p.record.cls, tuple(pos.tolist()), min(frames), max(frames),
                                      1, [p.record.track]))
            sums.append(pos.copy())
            votes.append({p.record.cls: 1})
            grid.setdefault(key, []).append(len(landmarks) - 1)
            continue
        lm = landmarks[best]
        sums[best] += pos
        lm.sightings += 1
        lm.tracks.append(p.record.track)
        lm.position = tuple((sums[best] / lm.sightings).tolist())
        lm.first_frame, lm.last_frame = min(lm.first_frame, min(frames)), max(lm.last_frame, max(frames))
        votes[best][p.record.cls] = votes[best].get(p.record.cls, 0) + 1
        lm.cls = max(votes[best].items(), key=lambda item: item[1])[0]  # dicts keep order: ties go to the first
    return landmarks


def transient_counts(counts: Mapping[tuple[int, int], Mapping[str, int]], placed: Sequence[PlacedSighting],
                     classes: Sequence[str]) -> dict[tuple[int, int], dict[str, int]]:
    """Per keyframe edge, the counted objects that are *not* landmarks (moving, unlocated, or still in view).

    The edge's count from the detector, less its sightings that became landmarks: what is left is counted per
    pass on that edge, as the keyframe layer does.
    """
    in_landmarks: dict[tuple[int, int], dict[str, int]] = {}
    for p in placed:
        if p.position is not None and not p.moving:
            edge = _key(p.record.a, p.record.b)
            bucket = in_landmarks.setdefault(edge, {})
            bucket[p.record.cls] = bucket.get(p.record.cls, 0) + 1
    out = {}
    for edge, held in counts.items():
        fused = in_landmarks.get(edge, {})
        out[edge] = {c: max(0, int(held.get(c, 0)) - fused.get(c, 0)) for c in classes}
    return out


def _key(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a <= b else (b, a)
