"""Which camera frames a service processed: in memory, and in a journal that survives ``kill -9``."""

from __future__ import annotations

import bisect
import os
from collections.abc import Iterable
from pathlib import Path


class FrameRecord:
    """Which camera frames a service actually processed: run-length intervals per sequence, in memory (its
    stats, ``frames_seen``) and, with a state directory, appended to a journal that survives ``kill -9``.

    A frame published while the service (or its router) was down, or dropped by its inbox, is in no
    record: that is how a fault test tells the frames a service provably never saw, without timing. The
    journal is one ``"<sequence> <index>"`` line per frame, written with one unbuffered ``write`` each
    (the kernel keeps what was written when the process is killed; ~6 bytes a frame).
    """

    def __init__(self, journal: Path | None = None) -> None:
        self.intervals: dict[str, list[list[int]]] = {}
        self._journal = os.open(journal, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644) if journal else None

    def add(self, sequence: str, index: int) -> None:
        runs = self.intervals.setdefault(sequence, [])
        if runs and runs[-1][1] + 1 == index:
            runs[-1][1] = index
        elif not runs or index > runs[-1][1]:
            runs.append([index, index])
        else:  # out of order (never with one inbox per stream): keep the record exact all the same
            _insert_index(runs, index)
        if self._journal is not None:
            os.write(self._journal, f"{sequence} {index}\n".encode())

    def close(self) -> None:
        if self._journal is not None:
            os.close(self._journal)
            self._journal = None


def _insert_index(runs: list[list[int]], index: int) -> None:
    """Add ``index`` to sorted disjoint ``[first, last]`` runs in place, merging neighbours. Never walks the
    runs' frames: a hostile publisher's indices (0, 1e9, then 5) must not cost a loop over a billion."""
    pos = bisect.bisect_right(runs, index, key=lambda run: run[0])  # runs[pos - 1] starts at or before index
    if pos and runs[pos - 1][1] >= index:
        return
    joins_left = pos > 0 and runs[pos - 1][1] + 1 == index
    joins_right = pos < len(runs) and runs[pos][0] - 1 == index
    if joins_left and joins_right:
        runs[pos - 1][1] = runs.pop(pos)[1]
    elif joins_left:
        runs[pos - 1][1] = index
    elif joins_right:
        runs[pos][0] = index
    else:
        runs.insert(pos, [index, index])


def to_intervals(indices: Iterable[int]) -> list[list[int]]:
    """Sorted distinct ``indices`` as ``[first, last]`` runs."""
    runs: list[list[int]] = []
    for index in indices:
        if runs and runs[-1][1] + 1 == index:
            runs[-1][1] = index
        else:
            runs.append([index, index])
    return runs


def read_frame_journal(path: Path) -> dict[str, set[int]]:
    """The frames a :class:`FrameRecord` journal holds, per sequence; a last line without its newline (a
    write cut short, e.g. by a full disk) is not trusted."""
    seen: dict[str, set[int]] = {}
    for line in path.read_text(errors="replace").split("\n")[:-1]:
        sequence, _, index = line.partition(" ")
        if index.isdigit():
            seen.setdefault(sequence, set()).add(int(index))
    return seen
