"""Exact multi-objective shortest paths: the complete Pareto set between two nodes.

Public entry point: :func:`pareto_paths`. It dispatches to the numba core in
:mod:`services.planner.search.compiled` (``backend="compiled"``) or to the plain-Python reference
implementation in :mod:`services.planner.search.reference` (``backend="python"``), which is the test
oracle for the compiled one.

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

import importlib.util
import math
import time
from collections.abc import Sequence
from operator import itemgetter

from services.planner.search.costgraph import CostGraph
from services.planner.search.kernelset import Kernels
from services.planner.search.reference import lower_bounds, search_python
from services.planner.search.result import UNREACHABLE, ParetoPath, ParetoResult, UnknownNodeError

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


# ---------------------------------------------------------------------- public entry point
def pareto_paths(
    graph: CostGraph,
    start: int,
    goal: int,
    *,
    backend: str = "auto",
    all_paths: bool = False,
    max_paths: int | None = None,
    kernels: Kernels | None = None,
) -> ParetoResult:
    """All Pareto-optimal paths from ``start`` to ``goal`` (exact multi-objective shortest path).

    Parameters
    ----------
    graph : CostGraph
        The multi-objective graph (finite, non-negative costs; see :class:`CostGraph`).
    start, goal : int
        Original node ids.
    backend : {"auto", "compiled", "python"}
        ``"compiled"``: the compiled kernels (:mod:`services.planner.search.compiled`); ``"python"``: the
        plain-Python reference (:mod:`services.planner.search.reference`); ``"auto"``: compiled when numba
        is installed, else python.
    all_paths : bool
        Also return every other loopless path whose cost equals an efficient vector (paths that differ
        only in which of two identical parallel edges they use are reported once).
    max_paths : int or None
        Return at most this many paths (the first in lexicographic cost order); if more exist the result
        has ``complete=False`` and a ``reason``.
    kernels : Kernels or None
        Which build of the compiled kernels runs (:mod:`services.planner.search.kernelset`); None:
        :func:`~services.planner.search.kernelset.default`, the ahead-of-time build when it is there.

    Returns
    -------
    ParetoResult
        Every Pareto-optimal cost vector once, each with one loopless path, sorted lexicographically by
        cost. ``start == goal`` gives the single path ``[start]`` with zero cost; an unreachable goal gives
        no paths, ``complete=True`` and ``reason="goal unreachable from start"``.

    Raises
    ------
    UnknownNodeError
        ``start`` or ``goal`` is not a node of ``graph``.
    ValueError
        Unknown ``backend``, or ``max_paths < 1``.

    Notes
    -----
    LTMOA* (Hernández et al., IJCAI 2023) with lazy truncated-front dominance checks, and, when objectives
    2 and 3 are small integers, O(1) dense staircase fronts (plus an O(1) bucket queue when all costs are
    integers); docs/planner-search.md has the method and the measurements.

    Examples
    --------
    Two ways from 1 to 3: short through a busy street, or long through a quiet one.

    >>> from services.planner.search import CostGraph, pareto_paths
    >>> g = CostGraph.from_edges([(1, 2, (1, 5)), (2, 3, (1, 5)), (1, 3, (4, 0))], 2)
    >>> result = pareto_paths(g, 1, 3)
    >>> [(p.nodes, p.cost) for p in result.paths]
    [([1, 2, 3], (2.0, 10.0)), ([1, 3], (4.0, 0.0))]
    >>> result.complete, pareto_paths(g, 1, 3, backend="python").costs() == result.costs()
    (True, True)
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

        run = compiled.search(graph, s, t, all_paths=all_paths, max_solutions=limit, original_ids=True,
                              kernels=kernels)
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
