"""The GNSS fixes the planner keeps, and the map's georeference fitted from them (docs/georeference.md).

The source publishes :class:`shared.messages.GnssFix` on ``camera/gnss`` at its own rate (100 Hz for
KITTI OXTS). The planner needs them only at keyframe times, so it keeps at most one fix per
:data:`MIN_FIX_INTERVAL_S` (bounded memory and state file), sorted by time. The georeference is the
least-squares datum of shared/georeference.py over every keyframe that has a fix around its timestamp,
weighted by the fixes' reported accuracy; it is refitted lazily when keyframes, poses or fixes changed,
so it follows the map as it grows and as loop closures move it.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from shared.georeference import Georeference, fit_georeference, fixes_at
from shared.messages import GnssFix

MIN_FIX_INTERVAL_S = 0.05  # keyframes are >= 0.1 s apart; finer fixes add nothing to the fit
MAX_FIXES = 200_000  # about 3 hours at 20 Hz; later fixes are dropped rather than grow without bound
MIN_ACCURACY_M = 0.1  # a fix claiming better than this is weighted as this (no single fix dominates)


@dataclass
class GnssTrack:
    """Fixes sorted by timestamp, thinned to one per :data:`MIN_FIX_INTERVAL_S`."""

    times: list[float] = field(default_factory=list)
    rows: list[tuple[float, float, float, float]] = field(default_factory=list)  # lat, lon, alt, accuracy
    revision: int = 0

    def __len__(self) -> int:
        return len(self.times)

    def add(self, fix: GnssFix) -> bool:
        """Keep ``fix`` unless one is already held within the interval; True if kept."""
        at = bisect.bisect_left(self.times, fix.timestamp)
        neighbours = self.times[max(at - 1, 0):at + 1]
        if len(self.times) >= MAX_FIXES or any(abs(t - fix.timestamp) < MIN_FIX_INTERVAL_S for t in neighbours):
            return False
        self.times.insert(at, fix.timestamp)
        self.rows.insert(at, (fix.latitude, fix.longitude, fix.altitude, fix.accuracy))
        self.revision += 1
        return True

    def as_json(self) -> dict:
        return {"fixes": len(self), "first": self.times[0] if self.times else None,
                "last": self.times[-1] if self.times else None}


def fit_map_georeference(keyframes: Iterable, track: GnssTrack) -> Georeference | None:
    """The datum of the map from ``keyframes`` (``timestamp``, ``position``) and ``track``; None if too little."""
    if len(track) < 2:
        return None
    frames = sorted(keyframes, key=lambda kf: kf.timestamp)
    if not frames:
        return None
    times = np.array([kf.timestamp for kf in frames])
    positions = np.array([kf.position for kf in frames], dtype=np.float64)
    ok, values = fixes_at(times, np.array(track.times), np.array(track.rows))
    if not ok.any():
        return None
    weights = 1.0 / np.maximum(values[:, 3], MIN_ACCURACY_M) ** 2
    return fit_georeference(positions[ok], values[:, 0], values[:, 1], values[:, 2], weights)
