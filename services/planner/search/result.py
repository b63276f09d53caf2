"""What a Pareto search returns: the efficient paths, and why an answer is empty or incomplete."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["UNREACHABLE", "ParetoPath", "ParetoResult", "UnknownNodeError"]

UNREACHABLE = "goal unreachable from start"


class UnknownNodeError(KeyError):
    """A start or goal node id that is not in the graph."""

    def __str__(self) -> str:  # KeyError would print the message with quotes around it
        return str(self.args[0]) if self.args else "unknown node"


@dataclass(frozen=True)
class ParetoPath:
    """One efficient path: ``nodes`` in original ids (start first), ``cost`` its cost vector."""

    nodes: list[int]
    cost: tuple[float, ...]


@dataclass
class ParetoResult:
    """Result of :func:`pareto_paths`.

    Attributes:
        paths: efficient paths sorted lexicographically by cost (ties in all-paths mode: by node list).
        complete: False if the answer was truncated (``max_paths``).
        reason: why the answer is empty or incomplete (e.g. ``"goal unreachable from start"``), else None.
        labels_expanded: number of labels the search expanded (its main unit of work).
        elapsed_s: wall time of the whole call, heuristic included.
        heuristic_s: part of ``elapsed_s`` spent on the per-objective Dijkstra lower bounds.
        backend: which implementation ran (``"compiled-staircase"``, ``"compiled-generic"``, ``"python"``,
            or ``"trivial"`` when no search was needed).
    """

    paths: list[ParetoPath]
    complete: bool
    reason: str | None
    labels_expanded: int
    elapsed_s: float
    heuristic_s: float = 0.0
    backend: str = ""

    def costs(self) -> list[tuple[float, ...]]:
        """The cost vectors of :attr:`paths`, in order."""
        return [p.cost for p in self.paths]
