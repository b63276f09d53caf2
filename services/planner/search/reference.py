"""The plain-Python LTMOA* search and its Dijkstra heuristic: the reference and test oracle.

:func:`services.planner.search.pareto.pareto_paths` runs it with ``backend="python"``; the compiled
kernels (:mod:`services.planner.search.compiled`) must give the same answers, which the tests check.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from services.planner.search.costgraph import CostGraph

__all__ = ["lower_bounds", "search_python"]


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
