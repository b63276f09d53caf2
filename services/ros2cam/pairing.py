"""Live stereo pairing: left and right images of a ROS 2 camera matched by header stamp (no bus).

Each side keeps its last few unpaired images. Left and right pair when their stamps are closer than
half a frame period (the median interval of the recent left stamps; the first images wait until two
left stamps give it). An image older than a completed pair can never pair any more: it is dropped and
counted in ``unmatched``, as is one pushed out of a full side.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PAIR_TOLERANCE = 0.5  # of a frame period
HISTORY = 8  # unpaired images kept per side, and left stamps kept for the period
LEFT, RIGHT = 0, 1


@dataclass
class StereoPairer:
    """Feed ``add(side, stamp, image)``; it returns the pairs ``(left stamp, left, right)`` it completes.

    >>> p = StereoPairer()
    >>> p.add(LEFT, 0.0, "l0"), p.add(RIGHT, 0.0, "r0"), p.add(LEFT, 0.1, "l1")
    ([], [], [(0.0, 'l0', 'r0')])
    >>> p.add(RIGHT, 0.2, "r2"), p.add(LEFT, 0.2, "l2"), p.unmatched   # l1's right never came
    ([], [(0.2, 'l2', 'r2')], 1)
    """

    history: int = HISTORY
    unmatched: int = 0
    _waiting: tuple[deque, deque] = field(default_factory=lambda: (deque(), deque()))
    _left_stamps: deque = field(default_factory=lambda: deque(maxlen=HISTORY))

    def period(self) -> float | None:
        """The median left interval, or None before two left stamps."""
        steps = np.diff(sorted(self._left_stamps))
        steps = steps[steps > 0]
        return float(np.median(steps)) if len(steps) else None

    def add(self, side: int, stamp: float, image: Any) -> list[tuple[float, Any, Any]]:
        waiting = self._waiting[side]
        waiting.append((stamp, image))
        if len(waiting) > self.history:
            waiting.popleft()
            self.unmatched += 1
        if side == LEFT:
            self._left_stamps.append(stamp)
        pairs = []
        while (pair := self._match()) is not None:
            pairs.append(pair)
        return pairs

    def _match(self) -> tuple[float, Any, Any] | None:
        period = self.period()
        if period is None:
            return None
        tolerance = PAIR_TOLERANCE * period
        lefts, rights = self._waiting
        for li, (left_stamp, left) in enumerate(lefts):
            if not rights:
                return None
            ri = min(range(len(rights)), key=lambda k: abs(rights[k][0] - left_stamp))
            right_stamp, right = rights[ri]
            if abs(right_stamp - left_stamp) < tolerance:
                del lefts[li]
                del rights[ri]
                self._drop_before(min(left_stamp, right_stamp))
                return left_stamp, left, right
        return None

    def _drop_before(self, stamp: float) -> None:
        for waiting in self._waiting:
            while waiting and waiting[0][0] < stamp:
                waiting.popleft()
                self.unmatched += 1
