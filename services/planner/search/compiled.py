"""The compiled exact multi-objective shortest path search: the Python side of the numba kernels.

Same results as the reference :func:`services.planner.search.pareto.search_python`: LTMOA* (Hernández et al.,
IJCAI 2023; per-objective Dijkstra lower bounds as a consistent heuristic, lazy truncated-front dominance
checks at extraction, cheap checks at generation, no arc back to the parent's node). The method, and why
the fronts are dense staircases, is written up in ``docs/planner-search.md``. :func:`search` picks one of
three variants automatically:

* **buckets** (three objectives, all integer costs: the benchmark instances, and any graph with integer
  distances): staircase fronts plus a bucket queue on ``f1``.
* **staircase** (three objectives, objectives 2 and 3 integers, objective 1 any float: KITTI distances):
  staircase fronts plus a 4-ary lexicographic heap.
* **generic** (any number of objectives, float costs, all-paths mode): linear-scan fronts, binary heap.

The first two are one kernel (:func:`services.planner.search.kernels.search_staircase`) whose queue
follows from the type of objective 1; the third is
:func:`services.planner.search.kernels.search_generic`. All keep only the expanded labels (node,
parent) for path rebuilding by parent pointers; generated labels live only in the queue. A staircase or
bucket array that would grow past its limit makes :func:`search` fall back to the next variant, so the
answer is always exact.

The kernels release the GIL (``nogil=True``), so a service can run a search in a worker thread and keep
its event loop responsive.

JIT: the first call in a fresh environment compiles the kernels (tens of seconds on a shared 2-core
machine; see :func:`warm_up`). With ``cache=True`` the machine code is stored in ``__pycache__`` and later
processes load only the kernels they call.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.planner.search import abi, kernelset
from services.planner.search.costgraph import CostGraph
from services.planner.search.kernelset import Kernels

__all__ = [
    "CoreRun",
    "BUCKETS_MAX",
    "STAIRCASE_MAX_ENTRIES",
    "VARIANTS",
    "buckets_eligible",
    "dijkstra_bounds",
    "search",
    "staircase_eligible",
    "warm_up",
]

# The staircase kernel packs (f2, f3) into one exact float64 (f2 * 2**26 + f3) and (node, parent) into
# another (node * 2**32 + parent + 1), so a loopless path's sum in objectives 2 and 3 must stay below
# 2**25 (f = g + h below 2**26) and the node count below 2**20.
_MAX_PATH_SUM = 2**25
_MAX_NODES = 2**20
# Largest staircase pool (int32 entries) before the search gives up and the generic core takes over.
STAIRCASE_MAX_ENTRIES = 2**27
# Largest bucket array (one int32 per integer value of f1) before the heap variant takes over.
BUCKETS_MAX = 2**24

# What each growable kernel array must hold after a GROW: labels, solutions, front pool or queue rows.
_LABELS, _SOLUTIONS, _POOL, _QUEUE = range(4)


@dataclass
class CoreRun:
    """What the compiled search returns to :func:`services.planner.search.pareto.pareto_paths`.

    ``solutions`` are ``(cost, node list)`` (dense indices, or node ids with ``original_ids``) in
    lexicographic cost order; ``search_s`` is the search plus path rebuilding inside numba (no
    heuristic, no conversion to Python lists); ``kind`` is
    ``"compiled-buckets"``, ``"compiled-staircase"`` or ``"compiled-generic"``; ``stats`` = (labels
    pushed, labels dropped at extraction, most labels open at once).
    """

    solutions: list[tuple[tuple[float, ...], list[int]]]
    labels_expanded: int
    heuristic_s: float
    search_s: float
    kind: str
    stats: tuple[int, int, int] = (0, 0, 0)


def dijkstra_bounds(indptr: np.ndarray, heads: np.ndarray, costs: np.ndarray, goal: int,
                    kernels: Kernels | None = None) -> np.ndarray:
    """Per-objective Dijkstra distances to ``goal`` over (reverse) CSR arrays; ``inf`` where unreachable."""
    return (kernels or kernelset.default()).dijkstra_bounds(indptr, heads, costs, goal)


def _grow_to(array: np.ndarray, need: int) -> np.ndarray:
    """``array`` itself if its first axis holds ``need`` rows, else a copy doubled until it does."""
    size = max(array.shape[0], 1)
    if need <= size:
        return array
    while size < need:
        size *= 2
    grown = np.empty((size, *array.shape[1:]), array.dtype)
    grown[: array.shape[0]] = array
    return grown


def _resume(
    kernel: Callable[..., int], fixed: tuple, growing: list[tuple[int, np.ndarray]], state: np.ndarray
) -> tuple[int, list[np.ndarray]]:
    """Call ``kernel(*fixed, *arrays, state)`` until it stops asking for room; returns (status, arrays).

    ``growing`` pairs each array the kernel may fill up with what its length must cover (``_LABELS``,
    ``_SOLUTIONS``, ``_POOL``, ``_QUEUE``); after a ``GROW`` each is grown to the size in ``state``.
    """
    roles = [role for role, _ in growing]
    arrays = [array for _, array in growing]
    while True:
        status = kernel(*fixed, *arrays, state)
        if status != abi.GROW:
            return status, arrays
        need = {_LABELS: state[abi.S_NEXP] + 1, _SOLUTIONS: state[abi.S_NSOL] + 1, _POOL: state[abi.S_NEED_POOL],
                _QUEUE: state[abi.S_NEED_QUEUE]}
        arrays = [_grow_to(array, int(need[role])) for role, array in zip(roles, arrays, strict=True)]


def _new_state() -> np.ndarray:
    state = np.zeros(abi.STATE_SIZE, np.int64)
    state[abi.S_STOP] = -1
    state[abi.S_MAXOPEN] = 1
    return state


def _stats(state: np.ndarray) -> tuple[int, int, int]:
    return int(state[abi.S_NPUSH]), int(state[abi.S_NDROP]), int(state[abi.S_MAXOPEN])


# ---------------------------------------------------------------------- Python-facing wrapper
VARIANTS = ("auto", "buckets", "staircase", "generic")


def staircase_eligible(graph: CostGraph) -> bool:
    """Whether the staircase cores apply: 3 objectives, objectives 2 and 3 small non-negative integers."""
    if graph.num_objectives != 3 or graph.num_nodes >= _MAX_NODES:
        return False
    tail = graph.edge_costs[:, 1:]
    if tail.size == 0:
        return True
    if not np.all(tail == np.floor(tail)):
        return False
    # A loopless path uses each edge at most once and has at most n - 1 edges.
    bound = np.minimum(tail.sum(axis=0), tail.max(axis=0) * max(graph.num_nodes - 1, 1))
    return bool(np.all(bound < _MAX_PATH_SUM))


def buckets_eligible(graph: CostGraph) -> bool:
    """Whether the bucket queue applies on top of the staircase: objective 1 integer-valued too."""
    c1 = graph.edge_costs[:, 0]
    return staircase_eligible(graph) and bool(np.all(c1 == np.floor(c1))) and float(c1.sum()) < 2**52


def search(
    graph: CostGraph,
    start: int,
    goal: int,
    *,
    all_paths: bool = False,
    max_solutions: int = -1,
    h: np.ndarray | None = None,
    variant: str = "auto",
    original_ids: bool = False,
    kernels: Kernels | None = None,
) -> CoreRun:
    """Run the compiled search between dense nodes ``start != goal``.

    Args:
        graph: the graph.
        start, goal: dense indices.
        all_paths: keep every path with an efficient cost (generic core only).
        max_solutions: stop after this many solutions (the first in lexicographic order); ``-1`` for all.
        h: precomputed :func:`dijkstra_bounds` for ``goal`` (computed here when None).
        original_ids: give the paths in the graph's node ids instead of dense indices.
        kernels: which build of the kernels runs (:mod:`services.planner.search.kernelset`); None: the
            default one, the ahead-of-time build when it is there, else the numba JIT.
        variant: ``"buckets"`` (staircase fronts + bucket queue, integer costs), ``"staircase"``
            (staircase fronts + lexicographic heap, float objective 1), ``"generic"``, or ``"auto"``: the
            first that applies (:func:`buckets_eligible`, :func:`staircase_eligible`, not ``all_paths``).
            A staircase or bucket array that would grow too large falls back to the next variant.

    Returns:
        A :class:`CoreRun`.

    Raises:
        ValueError: unknown ``variant``, or one requested where it does not apply.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    can_stair = staircase_eligible(graph) and not all_paths
    can_bucket = can_stair and buckets_eligible(graph)
    if (variant == "staircase" and not can_stair) or (variant == "buckets" and not can_bucket):
        raise ValueError(f"the {variant!r} core needs 3 objectives, integer objectives 2-3 (and 1 for "
                         "'buckets') and all_paths=False")
    kernels = kernels or kernelset.default()
    t0 = time.perf_counter()
    if h is None:
        h = kernels.dijkstra_bounds(graph.rev_indptr, graph.rev_heads, graph.rev_costs, goal)
    heuristic_s = time.perf_counter() - t0
    if math.isinf(h[start, 0]):
        return CoreRun([], 0, heuristic_s, 0.0, "compiled", (0, 0, 0))
    t1 = time.perf_counter()
    result = None
    if variant in ("auto", "buckets") and can_bucket:
        result = _run_staircase(kernels, graph, start, goal, h, max_solutions, buckets=True)
    if result is None and variant in ("auto", "buckets", "staircase") and can_stair:
        result = _run_staircase(kernels, graph, start, goal, h, max_solutions, buckets=False)
    if result is None:
        result = _run_generic(kernels, graph, start, goal, h, max_solutions, all_paths)
    kind, nexp, sol_cost, flat, offsets, stats = result
    search_s = time.perf_counter() - t1
    flat_list = (graph.node_ids[flat] if original_ids else flat).tolist()
    bounds = offsets.tolist()
    solutions = [
        (tuple(row), flat_list[bounds[i]: bounds[i + 1]]) for i, row in enumerate(sol_cost.tolist())
    ]
    return CoreRun(solutions, int(nexp), heuristic_s, search_s, kind, tuple(int(x) for x in stats))


def _run_staircase(
    k: Kernels, graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int, buckets: bool
) -> tuple[str, int, np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]] | None:
    """Run the staircase kernel (bucket queue or heap); None when its arrays would grow too large."""
    costs = graph.costs
    # Index the staircase by the objective with the smaller spread: shorter arrays, shorter inserts.
    swap = bool(costs[:, 2].sum() < costs[:, 1].sum())
    finite = np.isfinite(h[:, 0])
    hi = np.where(finite[:, None], h, 0.0).astype(np.int64)
    ix, iy = (2, 1) if swap else (1, 2)  # staircase order: the index objective x first
    arcs = np.stack([graph.heads.astype(np.int64), costs[:, ix].astype(np.int64),
                     costs[:, iy].astype(np.int64)], axis=1)
    node_h = np.ascontiguousarray(np.stack([hi[:, ix], hi[:, iy]], axis=1))
    state = _new_state()
    queue = _bucket_queue(graph, start, finite, hi, state) if buckets else _heap_queue(costs, start, h, hi, state)
    if queue is None:
        return None
    c1, h1, qa, qb = queue
    n = graph.num_nodes
    fixed = (graph.indptr, arcs, c1, h1, node_h, goal, max_solutions, STAIRCASE_MAX_ENTRIES, swap, qb,
             np.zeros((n, 2), np.int64))
    growing = [(_POOL, np.empty(max(1024, 8 * n), np.int32)), (_LABELS, np.empty(1 << 16, np.int32)),
               (_LABELS, np.empty(1 << 16, np.int32)), (_SOLUTIONS, np.empty(256, np.int32)),
               (_SOLUTIONS, np.empty((256, 3), np.float64)), (_SOLUTIONS, np.empty(256, np.bool_)),
               (_QUEUE, qa)]
    status, (_, enode, epar, sol_labels, sol_cost, alive, _) = _resume(k.search_staircase, fixed, growing,
                                                                        state)
    if status == abi.OVERFLOW:
        return None
    keep = np.flatnonzero(alive[: int(state[abi.S_NSOL])])
    sol_cost = sol_cost[keep]
    if swap:
        sol_cost = sol_cost[:, [0, 2, 1]]
    # Solutions of one c1 value can come out of the bucket queue in any order: sort lexicographically.
    order = np.lexsort(sol_cost.T[::-1])
    flat, offsets = k.rebuild_paths(enode, epar, np.ascontiguousarray(sol_labels[keep][order]), len(keep))
    kind = "compiled-buckets" if buckets else "compiled-staircase"
    return kind, int(state[abi.S_NEXP]), sol_cost[order], flat, offsets, _stats(state)


def _bucket_queue(
    graph: CostGraph, start: int, finite: np.ndarray, hi: np.ndarray, state: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """``(c1, h1, slots, buckets)`` of the bucket queue holding the start label; None if too wide."""
    c1 = graph.costs[:, 0].astype(np.int64)
    h1 = np.where(finite, hi[:, 0], -1)  # -1 marks "goal unreachable from here"
    # Largest rise of f1 along an arc between nodes that reach the goal: open labels span at most this,
    # so a circular bucket array longer than that never wraps open labels onto each other.
    tails = np.repeat(np.arange(graph.num_nodes), np.diff(graph.indptr))
    usable = finite[tails] & finite[graph.heads]
    rise = c1[usable] + h1[graph.heads[usable]] - h1[tails[usable]] if usable.any() else np.zeros(1)
    span = int(rise.max()) + 1 if len(rise) else 1
    if span > BUCKETS_MAX:
        return None
    slots = np.empty((1 << 14, 6), np.int32)
    slots[0] = (start, -1, 0, 0, -1, -1)
    buckets = np.full(1 << max(10, int(span - 1).bit_length()), -1, np.int32)
    buckets[0] = 0
    # (free slot list, slots used, open labels, current bucket, base = f1 of the start label)
    state[abi.S_Q0: abi.S_Q0 + 5] = (-1, 1, 1, 0, h1[start])
    return c1, h1, slots, buckets


def _heap_queue(
    costs: np.ndarray, start: int, h: np.ndarray, hi: np.ndarray, state: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(c1, h1, heap, unused)`` of the lexicographic heap holding the start label."""
    h1 = np.ascontiguousarray(h[:, 0])
    heap = np.empty((1 << 14, 4), np.float64)
    heap[0] = (h1[start], float(hi[start, 1] * 2**26 + hi[start, 2]), 0.0, start * 2.0**32)
    state[abi.S_Q0] = 1  # heap size
    return np.ascontiguousarray(costs[:, 0]), h1, heap, np.empty(1, np.int32)


def _run_generic(
    k: Kernels, graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int, all_paths: bool
) -> tuple[str, int, np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]]:
    """Run the generic kernel."""
    n, m = graph.num_nodes, graph.num_objectives
    d = max(m - (0 if all_paths else 1), 1)
    slots = 1 << 12
    sg = np.empty((slots, m), np.float64)
    snd, spr = np.empty(slots, np.int32), np.empty(slots, np.int32)
    heap = np.empty((slots, m + 1), np.float64)  # rows (f, slot): services.planner.search.heap
    sg[0], snd[0], spr[0], heap[0, :m], heap[0, m] = 0.0, start, -1, h[start], 0.0
    state = _new_state()
    state[abi.S_Q0], state[abi.S_Q1] = 1, 1  # heap size, slots used
    fixed = (graph.indptr, graph.heads, graph.costs, h, goal, max_solutions, all_paths, np.zeros(n, np.int64),
             np.zeros(n, np.int64), np.zeros(n, np.int64), *(np.empty(m, np.float64) for _ in range(4)))
    growing = [(_POOL, np.empty((max(64, 4 * n), d), np.float64)), (_LABELS, np.empty(1 << 12, np.int32)),
               (_LABELS, np.empty(1 << 12, np.int32)), (_SOLUTIONS, np.empty(64, np.int32)),
               (_SOLUTIONS, np.empty((64, m), np.float64)), (_QUEUE, sg), (_QUEUE, snd),
               (_QUEUE, spr), (_QUEUE, np.empty(slots, np.int32)), (_QUEUE, heap)]
    _, arrays = _resume(k.search_generic, fixed, growing, state)
    _, enode, epar, sol_labels, sol_cost = arrays[:5]
    nsol = int(state[abi.S_NSOL])
    flat, offsets = k.rebuild_paths(enode, epar, sol_labels[:nsol], nsol)
    return "compiled-generic", int(state[abi.S_NEXP]), sol_cost[:nsol], flat, offsets, _stats(state)


def warm_up(kernels: Kernels | None = None) -> float:
    """Compile (or load from the cache) every numba function on a tiny graph; returns seconds taken.

    ``kernels`` defaults to the JIT ones: warming up is what compiles them.
    """
    kernels = kernels or kernelset.jit()
    t0 = time.perf_counter()
    edges = [(1, 2, (1.0, 1.0, 0.0)), (2, 3, (1.0, 0.0, 1.0)), (1, 3, (3.0, 0.0, 0.0)),
             (3, 4, (1.0, 1.0, 1.0))]
    graph = CostGraph.from_edges(edges, 3)
    for variant in ("buckets", "staircase", "generic"):
        search(graph, 0, 3, variant=variant, kernels=kernels)
    search(graph, 0, 3, all_paths=True, kernels=kernels)
    return time.perf_counter() - t0
