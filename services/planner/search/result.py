"""What a Pareto search returns: the efficient paths, and why an answer is empty or incomplete."""

from __future__ import annotations

__all__ = ["UNREACHABLE", "ParetoPath", "ParetoResult", "UnknownNodeError"]

UNREACHABLE = "goal unreachable from start"


class UnknownNodeError(KeyError):
    """A start or goal node id that is not in the graph."""

    def __str__(self) -> str:  # KeyError would print the message with quotes around it
        return str(self.args[0]) if self.args else "unknown node"


class ParetoPath:
    """One efficient path: ``nodes`` in original ids (start first), ``cost`` its cost vector.

    A plain class, not a dataclass: importing dataclasses (it imports inspect, ast, dis, tokenize) cost a
    one-shot ``mopp pareto`` 10-50 ms, a third of its whole run on a small query. Immutable, compared by
    value, like the frozen dataclass it was.

    >>> ParetoPath([1, 3], (4.0, 0.0)) == ParetoPath([1, 3], (4.0, 0.0)), ParetoPath([1, 3], (4.0, 0.0))
    (True, ParetoPath(nodes=[1, 3], cost=(4.0, 0.0)))
    """

    __slots__ = ("nodes", "cost")
    nodes: list[int]
    cost: tuple[float, ...]

    def __init__(self, nodes: list[int], cost: tuple[float, ...]) -> None:
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "cost", cost)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"cannot assign to field {name!r}")

    def __eq__(self, other: object) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        return (self.nodes, self.cost) == (other.nodes, other.cost)  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((self.nodes, self.cost))

    def __repr__(self) -> str:
        return f"ParetoPath(nodes={self.nodes!r}, cost={self.cost!r})"


class ParetoResult:
    """Result of :func:`pareto_paths` (a plain class for the reason :class:`ParetoPath` gives).

    Attributes:
        paths: efficient paths sorted lexicographically by cost (ties in all-paths mode: by node list).
        complete: False if the answer was truncated (``max_paths``).
        reason: why the answer is empty or incomplete (e.g. ``"goal unreachable from start"``), else None.
        labels_expanded: number of labels the search expanded (its main unit of work).
        elapsed_s: wall time of the whole call, heuristic included.
        heuristic_s: part of ``elapsed_s`` spent on the per-objective Dijkstra lower bounds.
        backend: which implementation ran (``"compiled-staircase"``, ``"compiled-generic"``, ``"python"``,
            ``"native"`` (the numpy-free path of ``mopp pareto``), or ``"trivial"`` when no search was needed).
    """

    __slots__ = ("paths", "complete", "reason", "labels_expanded", "elapsed_s", "heuristic_s", "backend")

    def __init__(self, paths: list[ParetoPath], complete: bool, reason: str | None, labels_expanded: int,
                 elapsed_s: float, heuristic_s: float = 0.0, backend: str = "") -> None:
        self.paths = paths
        self.complete = complete
        self.reason = reason
        self.labels_expanded = labels_expanded
        self.elapsed_s = elapsed_s
        self.heuristic_s = heuristic_s
        self.backend = backend

    def _fields(self) -> tuple:
        return tuple(getattr(self, name) for name in self.__slots__)

    def __eq__(self, other: object) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        return self._fields() == other._fields()  # type: ignore[attr-defined]

    __hash__ = None  # type: ignore[assignment]  # mutable, compared by value (as the dataclass was)

    def __repr__(self) -> str:
        return "ParetoResult(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__) + ")"

    def costs(self) -> list[tuple[float, ...]]:
        """The cost vectors of :attr:`paths`, in order."""
        return [p.cost for p in self.paths]
