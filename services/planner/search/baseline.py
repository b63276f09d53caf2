"""Tung & Chew (1992) multicriteria label setting, as the reference work used it (benchmark only).

C. T. Tung and K. L. Chew, "A multicriteria Pareto-optimal path algorithm", European Journal of
Operational Research 62 (1992) 203-209. Plain Python, kept to compare against the LTMOA* planner in
:mod:`services.planner.search.pareto`; it is exact but slow (full-dimension, eager dominance checks).

Algorithm, in the reference work's terms:

1. ``q_i(z, goal)``: for every criterion ``i`` a Dijkstra lower bound from every node ``z`` to the goal.
2. Labels ``alpha`` (a path's cost vector) are extended in order of the aggregate estimate
   ``sum_i (alpha_i + q_i(z))`` (ties: lexicographic), a best-first order that can never extend a label
   before one that dominates it, so each extended label is permanent.
3. A neighbour ``w`` of the extended label's node is rejected when ``w`` is already on the label's path,
   when ``alpha + c + q(w)`` is dominated by (or equal to) a found efficient vector of the goal, or when
   ``alpha + c`` is dominated by (or equal to) a label already kept at ``w``. A new label deletes the
   temporary labels at ``w`` that it dominates.
4. A label reaching the goal is efficient.
"""

from __future__ import annotations

import heapq
import math
import time

from services.planner.search.costgraph import CostGraph
from services.planner.search.pareto import ParetoPath, ParetoResult, UnknownNodeError, lower_bounds

__all__ = ["tung_chew"]


def _weakly_dominates(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return all(x <= y for x, y in zip(a, b, strict=True))


def tung_chew(graph: CostGraph, start: int, goal: int, *, time_limit_s: float | None = None) -> ParetoResult:
    """The exact Pareto set from ``start`` to ``goal`` (original ids) by Tung & Chew's label setting.

    Args:
        graph: the graph (non-negative costs).
        start, goal: original node ids.
        time_limit_s: give up after this many seconds; the result then has ``complete=False`` and a
            ``reason`` (the paths found so far are efficient, but others may be missing).

    Returns:
        A :class:`~services.planner.search.pareto.ParetoResult` (``backend="tung-chew"``), paths sorted
        lexicographically by cost.

    Raises:
        UnknownNodeError: ``start`` or ``goal`` is not in the graph.
    """
    t0 = time.perf_counter()
    for role, node in (("start", start), ("goal", goal)):
        if not graph.has_node(node):
            raise UnknownNodeError(f"{role} node {node!r} is not in the graph ({graph.num_nodes} nodes)")
    s, t = graph.index_of(start), graph.index_of(goal)
    k = graph.num_objectives
    if s == t:
        path = ParetoPath([int(start)], tuple(0.0 for _ in range(k)))
        return ParetoResult([path], True, None, 0, time.perf_counter() - t0, 0.0, "tung-chew")
    q = lower_bounds(graph, t)
    heuristic_s = time.perf_counter() - t0
    if math.isinf(q[s, 0]):
        elapsed = time.perf_counter() - t0
        return ParetoResult([], True, "goal unreachable from start", 0, elapsed, heuristic_s, "tung-chew")
    deadline = math.inf if time_limit_s is None else t0 + time_limit_s
    found, expanded, timed_out = _label_setting(graph, s, t, [tuple(row) for row in q.tolist()], deadline)
    ids = graph.node_ids
    paths = sorted((ParetoPath([int(ids[v]) for v in nodes], cost) for cost, nodes in found),
                   key=lambda p: (p.cost, p.nodes))
    reason = f"time limit of {time_limit_s} s reached" if timed_out else None
    return ParetoResult(paths, not timed_out, reason, expanded, time.perf_counter() - t0, heuristic_s,
                        "tung-chew")


def _label_setting(
    graph: CostGraph, s: int, t: int, q: list[tuple[float, ...]], deadline: float
) -> tuple[list[tuple[tuple[float, ...], list[int]]], int, bool]:
    indptr, heads = graph.indptr.tolist(), graph.heads.tolist()
    costs = [tuple(row) for row in graph.costs.tolist()]
    # Label store: cost, node, parent label, alive (False once deleted by a dominating label).
    cost_of: list[tuple[float, ...]] = [tuple(0.0 for _ in q[s])]
    node_of = [s]
    parent_of = [-1]
    alive = [True]
    at_node: list[list[int]] = [[] for _ in range(graph.num_nodes)]  # kept labels (temporary + permanent)
    at_node[s].append(0)
    efficient: list[int] = []
    estimate = tuple(x + y for x, y in zip(cost_of[0], q[s], strict=True))
    heap = [(sum(estimate), estimate, 0)]
    expanded = 0
    while heap:
        if expanded % 1024 == 0 and time.perf_counter() > deadline:
            return _paths(efficient, cost_of, node_of, parent_of), expanded, True
        _, _, label = heapq.heappop(heap)
        if not alive[label]:
            continue
        expanded += 1
        v = node_of[label]
        alpha = cost_of[label]
        if v == t:
            efficient.append(label)
            continue
        on_path = _path_nodes(label, node_of, parent_of)
        for a in range(indptr[v], indptr[v + 1]):
            w = heads[a]
            if w in on_path or math.isinf(q[w][0]):
                continue
            new = tuple(x + c for x, c in zip(alpha, costs[a], strict=True))
            bound = tuple(x + y for x, y in zip(new, q[w], strict=True))
            if any(_weakly_dominates(cost_of[e], bound) for e in efficient):
                continue
            kept = at_node[w]
            if any(_weakly_dominates(cost_of[other], new) for other in kept):
                continue
            for other in kept:  # the new label deletes the (necessarily temporary) labels it dominates
                if _weakly_dominates(new, cost_of[other]):
                    alive[other] = False
            kept[:] = [other for other in kept if alive[other]]
            created = len(cost_of)
            cost_of.append(new)
            node_of.append(w)
            parent_of.append(label)
            alive.append(True)
            kept.append(created)
            heapq.heappush(heap, (sum(bound), bound, created))
    return _paths(efficient, cost_of, node_of, parent_of), expanded, False


def _path_nodes(label: int, node_of: list[int], parent_of: list[int]) -> set[int]:
    nodes = set()
    while label >= 0:
        nodes.add(node_of[label])
        label = parent_of[label]
    return nodes


def _paths(
    efficient: list[int], cost_of: list[tuple[float, ...]], node_of: list[int], parent_of: list[int]
) -> list[tuple[tuple[float, ...], list[int]]]:
    out = []
    for label in efficient:
        nodes = []
        walk = label
        while walk >= 0:
            nodes.append(node_of[walk])
            walk = parent_of[walk]
        out.append((cost_of[label], nodes[::-1]))
    return out
