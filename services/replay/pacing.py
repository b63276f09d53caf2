"""Plain helpers of the replay: frame pacing and the up-front image check (no bus)."""

from __future__ import annotations

from shared.kitti import KittiSequence
from shared.progress import progress_bar


def verify_images(seq: KittiSequence, progress: bool = True) -> None:
    """Decode every image once so that a corrupt file stops the replay before it starts."""
    for i in progress_bar(range(len(seq)), desc="checking images", unit="pair", enabled=progress, leave=False):
        seq.read(i)


def schedule(timestamps: list[float], rate: float) -> list[float]:
    """Seconds after the start at which each frame is due (``rate`` 0: all at once).

    >>> schedule([10.0, 10.5, 11.0], 2.0)
    [0.0, 0.25, 0.5]
    >>> schedule([1.0, 2.0], 0)
    [0.0, 0.0]
    """
    if rate <= 0:
        return [0.0] * len(timestamps)
    t0 = timestamps[0]
    return [(t - t0) / rate for t in timestamps]
