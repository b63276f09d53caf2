"""A few clearly different routes out of a large Pareto set, for tables and pictures people read.

The planner's answer is the complete, exact Pareto set; on a city map it can hold hundreds of paths that a
person cannot compare. :func:`thin_routes` picks at most ``limit`` of them by *farthest-point selection* in
normalised cost space (Gonzalez, "Clustering to minimize the maximum intercluster distance", Theoretical
Computer Science 38, 1985, the 2-approximation of the k-centre problem):

1. every objective is scaled by its range over the set (0 = the best value, 1 = the worst);
2. the kept set starts with the best path on each objective (the extremes of the front; ties: the first);
3. then, repeatedly, the path farthest (Chebyshev distance) from every kept path is added, until ``limit``
   paths are kept or every remaining path lies within ``min_gap`` (default 10 % of each range) of a kept one.

Every path left out is therefore within the reported gap of a kept path on *every* objective: the kept routes
cover the front, and two kept routes differ by more than ``min_gap`` on some objective.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

DEFAULT_LIMIT = 8
DEFAULT_MIN_GAP = 0.1


def thin_routes(costs: Sequence[Sequence[float]], limit: int = DEFAULT_LIMIT,
                min_gap: float = DEFAULT_MIN_GAP) -> list[int]:
    """Indices (sorted by the first objective, then the others) of at most ``limit`` covering routes.

    >>> front = [(100.0, 9), (100.1, 8), (100.2, 7), (150.0, 2), (150.1, 1), (200.0, 0)]
    >>> thin_routes(front, limit=3)
    [0, 3, 5]
    >>> thin_routes(front, limit=8, min_gap=0.0)   # no gap: all of them
    [0, 1, 2, 3, 4, 5]
    """
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    values = np.asarray(costs, dtype=float).reshape(len(costs), -1)
    n = len(values)
    if n == 0:
        return []
    low, span = values.min(axis=0), np.ptp(values, axis=0)
    scaled = (values - low) / np.where(span > 0, span, 1.0)
    kept: list[int] = []
    for column in range(values.shape[1]):
        best = int(np.argmin(values[:, column]))  # the first of equals
        if best not in kept and len(kept) < limit:
            kept.append(best)
    distance = np.min([np.max(np.abs(scaled - scaled[k]), axis=1) for k in kept], axis=0)
    while len(kept) < limit:
        far = int(np.argmax(distance))
        if distance[far] <= min_gap:
            break
        kept.append(far)
        distance = np.minimum(distance, np.max(np.abs(scaled - scaled[far]), axis=1))
    return sorted(kept, key=lambda i: (tuple(values[i]), i))
