"""Inter-vehicle place recognition: which keyframes of the other vehicles may show this place.

The shortlist only proposes; the owner of the candidate keyframe verifies (verification.py), and the robust
back end (merged_graph.py) has the last word. So recognition is tuned to recall: the ``top_k`` most similar
keyframes of every other vehicle above ``min_score``.

Similarity: cosine of the square-rooted bucket counts after subtracting the fleet-wide mean vector. The
mean is what every street shares (asphalt, sky, the camera's own vignetting all fill the same buckets);
without it any two keyframes look ~0.8 alike and the ranking is noise. The mean is recomputed from every
place held, so it follows the town the fleet drives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.fleet.descriptors import Place


@dataclass(frozen=True)
class RecognitionConfig:
    top_k: int = 3  # candidates per other vehicle
    min_score: float = 0.15  # centred cosine; unrelated keyframes score about 0 +- 0.05


@dataclass(frozen=True)
class Candidate:
    """A keyframe of another vehicle that may show the query's place."""

    vehicle: str
    keyframe: int
    score: float


@dataclass
class PlaceIndex:
    """Every place of every vehicle, searchable by similarity (see the module docstring)."""

    config: RecognitionConfig = field(default_factory=RecognitionConfig)
    places: dict[str, list[Place]] = field(default_factory=dict)
    _stacked: dict[str, np.ndarray] = field(default_factory=dict)
    _sum: np.ndarray | None = None
    _count: int = 0

    def add(self, place: Place) -> bool:
        """Hold ``place``; False (and nothing changes) when that keyframe is already held."""
        held = self.places.setdefault(place.vehicle, [])
        if any(p.keyframe == place.keyframe for p in held):
            return False
        held.append(place)
        self._stacked.pop(place.vehicle, None)
        self._sum = place.root_counts.copy() if self._sum is None else self._sum + place.root_counts
        self._count += 1
        return True

    def __len__(self) -> int:
        return self._count

    def place(self, vehicle: str, keyframe: int) -> Place | None:
        return next((p for p in self.places.get(vehicle, []) if p.keyframe == keyframe), None)

    def candidates(self, query: Place) -> list[Candidate]:
        """The best ``top_k`` keyframes of each other vehicle scoring at least ``min_score``, best first."""
        if self._sum is None:
            return []
        mean = self._sum / self._count
        q = query.root_counts - mean
        q_norm = float(np.linalg.norm(q))
        if q_norm == 0.0:
            return []
        found: list[Candidate] = []
        for vehicle, places in self.places.items():
            if vehicle == query.vehicle or not places:
                continue
            rows = self._rows(vehicle) - mean
            norms = np.linalg.norm(rows, axis=1) * q_norm
            scores = (rows @ q) / np.where(norms > 0, norms, np.inf)
            best = np.argsort(-scores)[: self.config.top_k]
            found += [Candidate(vehicle, places[i].keyframe, float(scores[i])) for i in best
                      if scores[i] >= self.config.min_score]
        return sorted(found, key=lambda c: -c.score)

    def _rows(self, vehicle: str) -> np.ndarray:
        if vehicle not in self._stacked:
            self._stacked[vehicle] = np.stack([p.root_counts for p in self.places[vehicle]])
        return self._stacked[vehicle]


__all__ = ["Candidate", "PlaceIndex", "RecognitionConfig"]
