"""Exact multi-objective shortest paths: the complete Pareto set between two nodes.

Public entry point: :func:`pareto_paths`. It dispatches to the numba core in
:mod:`services.planner.search.compiled` (``backend="compiled"``) or to the plain-Python reference
implementation in this module (``backend="python"``), which is the test oracle for the compiled one.

Definitions. A path's cost is the vector sum of its edges' costs. Cost ``a`` dominates ``b`` if ``a <= b``
in every objective and ``a != b``. A path from start to goal is Pareto-optimal (efficient) if no path's cost
dominates it. The answer lists every Pareto-optimal cost vector once, each with one loopless path, sorted
lexicographically by cost (``all_paths=True``: every loopless path whose cost is Pareto-optimal).

Costs are compared exactly, as floats. Path costs are summed edge by edge from the start in path order, so
equal paths give bit-identical sums; with non-integer costs two different paths whose costs are equal in
exact arithmetic may differ in the last bit, and the heuristic (sums in reverse order) may be off by an ulp.
With integer-valued costs (up to 2**53) everything is exact.
"""

from __future__ import annotations

import heapq
import importlib.util
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from operator import itemgetter

import numpy as np

from services.planner.search.costgraph import CostGraph

__all__ = [
    "BACKENDS",
    "ParetoPath",
    "ParetoResult",
    "UnknownNodeError",
    "lower_bounds",
    "pareto_paths",
    "search_python",
]

BACKENDS = ("auto", "compiled", "python")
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


# ---------------------------------------------------------------------- heuristic
def lower_bounds(graph: CostGraph, goal: int) -> np.ndarray:
    """Per-objective shortest distances from every node to dense node ``goal`` (plain Python Dijkstra).

    Runs one Dijkstra per objective on the reverse graph. Each column is a consistent (monotone) lower
    bound on the remaining cost in that objective, the heuristic of NAMOA*/LTMOA* and Tung & Chew's
    ``q_i(z, goal)``.

    Returns:
        ``(n, k)`` float64; ``inf`` where the goal cannot be reached.
    """
    n, k = graph.num_nodes, graph.num_objectives
    bounds = np.full((n, k), math.inf)
    indptr, heads, costs = graph.rev_indptr.tolist(), graph.rev_heads.tolist(), graph.rev_costs.tolist()
    for i in range(k):
        dist = [math.inf] * n
        dist[goal] = 0.0
        heap = [(0.0, goal)]
        while heap:
            d, u = heapq.heappop(heap)
            if d > dist[u]:
                continue
            for a in range(indptr[u], indptr[u + 1]):
                nd = d + costs[a][i]
                w = heads[a]
                if nd < dist[w]:
                    dist[w] = nd
                    heapq.heappush(heap, (nd, w))
        bounds[:, i] = dist
    return bounds


# ---------------------------------------------------------------------- reference search
def _dominated_weak(fronts: list[tuple[float, ...]], x: tuple[float, ...]) -> bool:
    """Whether some vector in ``fronts`` is <= ``x`` in every component (equality counts)."""
    return any(all(a <= b for a, b in zip(t, x, strict=True)) for t in fronts)


def _dominated_strict(fronts: list[tuple[float, ...]], x: tuple[float, ...]) -> bool:
    """Whether some vector in ``fronts`` dominates ``x`` (<= everywhere and not equal)."""
    return any(t != x and all(a <= b for a, b in zip(t, x, strict=True)) for t in fronts)


def _on_path(node: int, label: int, label_node: list[int], label_parent: list[int]) -> bool:
    while label >= 0:
        if label_node[label] == node:
            return True
        label = label_parent[label]
    return False


def search_python(
    graph: CostGraph,
    start: int,
    goal: int,
    h: np.ndarray,
    *,
    all_paths: bool = False,
    max_solutions: int = -1,
) -> tuple[list[tuple[tuple[float, ...], list[int]]], int]:
    """LTMOA* label setting in plain Python (the reference implementation / test oracle).

    Algorithm: LTMOA* (C. Hernández, W. Yeoh, J. A. Baier, A. Felner, O. Salzman, H. Zhang, S.-H. Chan,
    S. Koenig: "Multi-objective search via lazy and efficient dominance checks", IJCAI 2023), with the
    check-skipping ideas of H. Zhang et al. ("Speeding up dominance checks in multi-objective search",
    SoCS 2024). Labels ``(node, g)`` sit in a priority queue ordered lexicographically by
    ``f = g + h`` where ``h`` holds per-objective exact distances to the goal (consistent). Because ``f``
    never decreases lexicographically along the pops and two labels at one node share ``h``, every label
    expanded earlier at the same node has ``g1`` no larger. So dominance at a node only needs the
    *truncated* vectors ``(g2..gk)`` of the labels expanded there, and dominance by a solution only needs
    the truncated ``f``. Checks are lazy (at extraction) plus cheap ones at generation; a label's arc back
    to its parent's node is skipped (the result would be dominated by the parent).

    With ``all_paths=True`` only strict dominance prunes (labels with equal cost survive) so every path
    with an efficient cost vector is produced; fronts then keep full vectors (the truncation argument
    needs weak dominance), and a label whose node is already on its path is rejected (with zero-cost
    cycles such a label would otherwise survive).

    Args:
        graph: the graph; ``start``/``goal`` are dense indices.
        h: ``(n, k)`` lower bounds from :func:`lower_bounds` (or the compiled equivalent).
        max_solutions: stop after this many solutions (``-1``: no limit).

    Returns:
        ``(solutions, labels_expanded)``; solutions are ``(cost, dense node list)`` in the order found
        (lexicographic by cost).

    Complexity: exponential in the worst case (the Pareto set itself can be); per expansion
    ``O(deg * |front|)`` for the linear front scans.
    """
    n = graph.num_nodes
    indptr, heads = graph.indptr.tolist(), graph.heads.tolist()
    costs = [tuple(row) for row in graph.costs.tolist()]
    hs = [tuple(row) for row in h.tolist()]
    dominated = _dominated_strict if all_paths else _dominated_weak
    # In default mode fronts hold truncated vectors (objectives 2..k); in all-paths mode full vectors.
    cut = 0 if all_paths else 1
    fronts: list[list[tuple[float, ...]]] = [[] for _ in range(n)]
    solution_front: list[tuple[float, ...]] = []
    label_node: list[int] = []
    label_parent: list[int] = []
    solutions: list[tuple[tuple[float, ...], list[int]]] = []

    zero = tuple(0.0 for _ in range(graph.num_objectives))
    counter = 0  # tie-breaker so the heap never compares beyond f
    heap: list[tuple[tuple[float, ...], int, tuple[float, ...], int, int]] = [(hs[start], 0, zero, start, -1)]
    while heap:
        f, _, g, v, parent = heapq.heappop(heap)
        if dominated(solution_front, f[cut:]) or dominated(fronts[v], g[cut:]):
            continue
        label = len(label_node)
        label_node.append(v)
        label_parent.append(parent)
        _add_to_front(fronts[v], g[cut:], prune=not all_paths)
        if v == goal:
            _add_to_front(solution_front, g[cut:], prune=not all_paths)
            solutions.append((g, _nodes_of(label, label_node, label_parent)))
            if 0 <= max_solutions <= len(solutions):
                break
            continue  # a path through the goal and back would have a loop
        parent_node = label_node[parent] if parent >= 0 else -1
        for a in range(indptr[v], indptr[v + 1]):
            w = heads[a]
            hw = hs[w]
            if w == parent_node or hw[0] == math.inf:
                continue
            g_new = tuple(x + c for x, c in zip(g, costs[a], strict=True))
            f_new = tuple(x + y for x, y in zip(g_new, hw, strict=True))
            if dominated(solution_front, f_new[cut:]) or dominated(fronts[w], g_new[cut:]):
                continue
            if all_paths and _on_path(w, label, label_node, label_parent):
                continue
            counter += 1
            heapq.heappush(heap, (f_new, counter, g_new, w, label))
    return solutions, len(label_node)


def _add_to_front(front: list[tuple[float, ...]], x: tuple[float, ...], prune: bool) -> None:
    """Append ``x``; with ``prune`` first drop vectors that ``x`` weakly dominates (they are redundant)."""
    if prune:
        front[:] = [t for t in front if not all(a <= b for a, b in zip(x, t, strict=True))]
    front.append(x)


def _nodes_of(label: int, label_node: list[int], label_parent: list[int]) -> list[int]:
    nodes = []
    while label >= 0:
        nodes.append(label_node[label])
        label = label_parent[label]
    nodes.reverse()
    return nodes


# ---------------------------------------------------------------------- public entry point
def pareto_paths(
    graph: CostGraph,
    start: int,
    goal: int,
    *,
    backend: str = "auto",
    all_paths: bool = False,
    max_paths: int | None = None,
) -> ParetoResult:
    """All Pareto-optimal paths from ``start`` to ``goal`` (exact multi-objective shortest path).

    Args:
        graph: the multi-objective graph (non-negative costs, see :class:`CostGraph`).
        start, goal: original node ids.
        backend: ``"compiled"`` (numba core, :mod:`services.planner.search.compiled`), ``"python"`` (the
            reference in this module), or ``"auto"`` (compiled when numba imports, else python).
        all_paths: also return every other loopless path whose cost equals an efficient vector (paths
            that differ only in which of two identical parallel edges they use are reported once).
        max_paths: return at most this many paths (the first ones in lexicographic cost order); if more
            exist the result has ``complete=False`` and a ``reason``.

    Returns:
        A :class:`ParetoResult`. ``start == goal`` gives the single path ``[start]`` with zero cost; an
        unreachable goal gives no paths, ``complete=True`` and ``reason="goal unreachable from start"``.

    Raises:
        UnknownNodeError: ``start`` or ``goal`` is not a node of ``graph``.
        ValueError: unknown ``backend`` or ``max_paths < 1``.

    Algorithm: LTMOA* (Hernández et al., IJCAI 2023) with lazy truncated-front dominance checks; see
    :func:`search_python` and :mod:`services.planner.search.compiled` (which adds O(1) dense staircase fronts
    when objectives 2..3 are small integers, and an O(1) bucket queue when all costs are integers).

    Example:
        >>> from services.planner.search.costgraph import CostGraph
        >>> g = CostGraph.from_edges([(1, 2, (1, 5)), (2, 3, (1, 5)), (1, 3, (4, 0))], 2)
        >>> [(p.nodes, p.cost) for p in pareto_paths(g, 1, 3, backend="python").paths]
        [([1, 2, 3], (2.0, 10.0)), ([1, 3], (4.0, 0.0))]
    """
    t0 = time.perf_counter()
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if max_paths is not None and (isinstance(max_paths, bool) or not isinstance(max_paths, int)
                                  or max_paths < 1):
        raise ValueError(f"max_paths must be a positive integer or None, got {max_paths!r}")
    s, t = _dense_or_raise(graph, start, "start"), _dense_or_raise(graph, goal, "goal")
    k = graph.num_objectives
    if s == t:
        path = ParetoPath([int(start)], tuple(0.0 for _ in range(k)))
        return ParetoResult([path], True, None, 0, time.perf_counter() - t0, 0.0, "trivial")

    if backend == "auto":
        backend = "compiled" if _numba_available() else "python"
    # Ask for one solution more than allowed, so truncation can be told apart from an exact fit.
    # In all-paths mode identical parallel edges can yield duplicate paths that are merged afterwards, so
    # there the search runs to the end and the answer is truncated afterwards.
    limit = -1 if max_paths is None or all_paths else max_paths + 1
    if backend == "compiled":
        from services.planner.search import compiled

        run = compiled.search(graph, s, t, all_paths=all_paths, max_solutions=limit, original_ids=True)
        solutions, expanded, heuristic_s, used = run.solutions, run.labels_expanded, run.heuristic_s, run.kind
    else:
        th = time.perf_counter()
        h = lower_bounds(graph, t)
        heuristic_s = time.perf_counter() - th
        used = "python"
        if math.isinf(h[s, 0]):
            solutions, expanded = [], 0
        else:
            solutions, expanded = search_python(graph, s, t, h, all_paths=all_paths, max_solutions=limit)
    return _result(graph, solutions, expanded, max_paths, t0, heuristic_s, used, all_paths=all_paths,
                   original_ids=backend == "compiled")


def _result(
    graph: CostGraph,
    solutions: Sequence[tuple[tuple[float, ...], Sequence[int]]],
    expanded: int,
    max_paths: int | None,
    t0: float,
    heuristic_s: float,
    backend: str,
    *,
    all_paths: bool = False,
    original_ids: bool = False,
) -> ParetoResult:
    """Assemble the result: node ids mapped back (unless ``original_ids``), sorted, truncated."""
    if not original_ids:
        ids = graph.node_ids.tolist()  # Python ints: indexing a list is far cheaper than numpy scalars
        solutions = [(cost, [ids[v] for v in nodes]) for cost, nodes in solutions]
    if all_paths:  # identical parallel edges can repeat a (cost, nodes) pair: keep one
        ordered = sorted({(tuple(map(float, cost)), tuple(nodes)) for cost, nodes in solutions})
    else:  # one path per cost vector already; the order is lexicographic or nearly so (Timsort: O(n))
        ordered = sorted(((tuple(map(float, cost)), nodes) for cost, nodes in solutions), key=itemgetter(0))
    complete, reason = True, None
    if not ordered:
        reason = UNREACHABLE
    if max_paths is not None and len(ordered) > max_paths:
        ordered = ordered[:max_paths]
        complete = False
        reason = f"truncated to max_paths={max_paths}; more efficient paths exist"
    paths = [ParetoPath(list(nodes), cost) for cost, nodes in ordered]
    elapsed = time.perf_counter() - t0
    return ParetoResult(paths, complete, reason, int(expanded), elapsed, heuristic_s, backend)


def _dense_or_raise(graph: CostGraph, node: int, role: str) -> int:
    try:
        return graph.index_of(node)
    except (KeyError, TypeError):
        message = f"{role} node {node!r} is not in the graph ({graph.num_nodes} nodes)"
        raise UnknownNodeError(message) from None


def _numba_available() -> bool:
    """Whether numba is installed, without importing it (that alone takes a few tenths of a second)."""
    return importlib.util.find_spec("numba") is not None
