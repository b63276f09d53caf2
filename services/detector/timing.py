"""Per-frame timing of the detector service, for its stats and the demo's summary.

Each frame's two steps are timed apart: ``detect`` (the network with its pre/post-processing) and ``stereo``
(the depth of each box from the right image, ``landmarks.locate``). Percentiles are over the last
:data:`WINDOW` frames, so a long run reports how it runs now, in bounded memory. The queue length is the
frame inbox's depth when a frame is taken; a queue that stays full means frames are being dropped.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

WINDOW = 2000  # frames (over 3 minutes at 10 Hz)


def percentiles(values: deque[float]) -> dict:
    """``{"p50", "p95", "max", "n"}`` in ms, rounded to 0.1 ms (all None before the first frame)."""
    if not values:
        return {"p50": None, "p95": None, "max": None, "n": 0}
    p50, p95 = np.percentile(np.fromiter(values, float), (50, 95))
    return {"p50": round(float(p50), 1), "p95": round(float(p95), 1), "max": round(max(values), 1),
            "n": len(values)}


@dataclass
class FrameTiming:
    detect_ms: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW))
    stereo_ms: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW))
    queue_now: int = 0
    queue_max: int = 0

    def add(self, detect_s: float, stereo_s: float) -> None:
        self.detect_ms.append(detect_s * 1e3)
        self.stereo_ms.append(stereo_s * 1e3)

    def queued(self, depth: int) -> None:
        """The frame inbox's depth as a frame is taken off it."""
        self.queue_now = depth
        self.queue_max = max(self.queue_max, depth)

    def report(self, frames_dropped: int) -> dict:
        return {"detect_ms": percentiles(self.detect_ms), "stereo_ms": percentiles(self.stereo_ms),
                "queue_now": self.queue_now, "queue_max": self.queue_max, "frames_dropped": int(frames_dropped)}
