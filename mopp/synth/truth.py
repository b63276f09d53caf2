"""Ground-truth vehicle counts of a synthetic sequence, per edge, for checking the detector.

What "a vehicle passed along an edge" means here mirrors the tracked counting rule
(services/detector/counting.py): a vehicle is *countable* in a frame when its visible box is at
least ``min_width`` pixels wide and at least ``min_visible`` of it is in view and unoccluded (0.3:
the detector finds vehicles cut by the image border or half hidden, so a stricter truth would
undercount what a camera really passes); its countable
frames split into *passes* wherever it is out of sight for more than ``max_gap`` frames (a street
driven twice passes its parked cars twice); each pass with at least ``min_frames`` countable
frames counts once, on the edge that owns its ``min_frames``-th countable frame (where a tracker
would confirm it). Edge ``(a, b)`` owns the frames ``(frame(a), frame(b)]``, the first edge also
owns ``frame(a)``.
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from collections.abc import Sequence


def countable_frames(vehicles_json: dict, min_width: float = 40.0, min_visible: float = 0.3) -> dict[int, list]:
    """Vehicle id -> sorted list of (frame, class) where the vehicle is countable."""
    seen: dict[int, list] = defaultdict(list)
    for frame, boxes in vehicles_json["frames"].items():
        for box in boxes:
            x1, _, x2, _ = box["box"]
            if x2 - x1 >= min_width and box["visible_fraction"] >= min_visible:
                seen[int(box["id"])].append((int(frame), box["class"]))
    return {vid: sorted(frames) for vid, frames in seen.items()}


def passes(frames: list, max_gap: int) -> list[list]:
    """Split a vehicle's countable frames into passes separated by more than ``max_gap`` frames."""
    out: list[list] = []
    for item in frames:
        if out and item[0] - out[-1][-1][0] <= max_gap:
            out[-1].append(item)
        else:
            out.append([item])
    return out


def edge_counts(vehicles_json: dict, edges: Sequence[tuple[int, int, int, int]],
                classes: Sequence[str] = ("car", "truck"),
                min_width: float = 40.0, min_visible: float = 0.3, min_frames: int = 3,
                max_gap: int = 10) -> dict[tuple[int, int], dict[str, int]]:
    """Ground-truth counts per edge; ``edges`` are (a, b, frame of a, frame of b) in driving order."""
    ordered = sorted(edges, key=lambda e: e[3])
    ends = [e[3] for e in ordered]
    counts = {(a, b): {c: 0 for c in classes} for a, b, _, _ in ordered}
    first_frame = ordered[0][2] if ordered else 0
    for frames in countable_frames(vehicles_json, min_width, min_visible).values():
        for one_pass in passes(frames, max_gap):
            if len(one_pass) < min_frames:
                continue
            frame, cls = one_pass[min_frames - 1]
            k = bisect.bisect_left(ends, frame)
            if cls not in classes or frame < first_frame or k == len(ordered):
                continue
            a, b, _, _ = ordered[k]
            counts[(a, b)][cls] += 1
    return counts
