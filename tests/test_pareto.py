"""Property tests: the planner's Pareto sets equal brute force on random small graphs.

Oracle: enumerate every simple path (as a sequence of arcs, so parallel edges give separate paths), sum
its costs edge by edge from the start (the order the searches use, so float sums are bit-identical) and
keep the non-dominated cost vectors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.planner.search import compiled as pareto_core
from services.planner.search.baseline import tung_chew
from services.planner.search.costgraph import CostGraph
from services.planner.search.pareto import UNREACHABLE, ParetoResult, UnknownNodeError, pareto_paths

SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------- oracle
def enumerate_paths(graph: CostGraph, start: int, goal: int) -> dict[tuple[int, ...], set[tuple[float, ...]]]:
    """Every simple path from ``start`` to ``goal`` (original ids) -> the cost vectors it can have."""
    s, t = graph.index_of(start), graph.index_of(goal)
    ids = graph.node_ids
    k = graph.num_objectives
    out: dict[tuple[int, ...], set[tuple[float, ...]]] = {}

    def walk(v: int, nodes: list[int], cost: tuple[float, ...]) -> None:
        if v == t:
            out.setdefault(tuple(int(ids[x]) for x in nodes), set()).add(cost)
            return
        for a in range(graph.indptr[v], graph.indptr[v + 1]):
            w = int(graph.heads[a])
            if w in nodes:
                continue
            step = tuple(c + float(d) for c, d in zip(cost, graph.costs[a], strict=True))
            nodes.append(w)
            walk(w, nodes, step)
            nodes.pop()

    walk(s, [s], tuple(0.0 for _ in range(k)))
    return out


def non_dominated(vectors: set[tuple[float, ...]]) -> set[tuple[float, ...]]:
    return {v for v in vectors
            if not any(u != v and all(a <= b for a, b in zip(u, v, strict=True)) for u in vectors)}


# ---------------------------------------------------------------------- random graphs
INTEGER_COST = st.integers(min_value=0, max_value=6).map(float)
# Float costs as multiples of 1/64 (non-integer, so the float kernels run): their sums are exact in float64, so
# the brute force and the search agree on ties whatever order they add in. With arbitrary floats a path whose
# extra costs are absorbed by rounding (1 + 1e-38 == 1) ties in one summation order and not in another: the
# search is right to drop it (it is dominated before rounding), but an exact set comparison would fail.
FLOAT_COST = st.one_of(st.just(0.0), st.integers(min_value=1, max_value=50 * 64).map(lambda k: k / 64))


@st.composite
def cost_vectors(draw: st.DrawFn, k: int, mode: str) -> tuple[float, ...]:
    """``mode``: "integer", "float", or "mixed" (float distance, integer counts: the KITTI case)."""
    if mode == "mixed":
        return (draw(FLOAT_COST), *(draw(INTEGER_COST) for _ in range(k - 1)))
    element = INTEGER_COST if mode == "integer" else FLOAT_COST
    return tuple(draw(element) for _ in range(k))


@st.composite
def small_graphs(draw: st.DrawFn, max_nodes: int = 9, max_edges: int = 16) -> tuple[CostGraph, int, int]:
    """A random graph (directed or not, parallel edges, self loops, zero costs) and a start/goal pair."""
    n = draw(st.integers(min_value=1, max_value=max_nodes))
    ids = draw(st.lists(st.integers(min_value=-40, max_value=1000), min_size=n, max_size=n, unique=True))
    k = draw(st.integers(min_value=1, max_value=4))
    mode = draw(st.sampled_from(["integer", "float", "mixed"]))
    directed = draw(st.booleans())
    pair = st.tuples(st.sampled_from(ids), st.sampled_from(ids))
    ends = draw(st.lists(pair, max_size=max_edges))
    edges = [(u, v, draw(cost_vectors(k, mode))) for u, v in ends]
    graph = CostGraph.from_edges(edges, k, directed=directed, nodes=ids)
    return graph, draw(st.sampled_from(ids)), draw(st.sampled_from(ids))


def run_backend(name: str, graph: CostGraph, start: int, goal: int, **kwargs: object) -> ParetoResult:
    if name == "tung-chew":
        return tung_chew(graph, start, goal)
    if name.startswith("compiled-"):  # force one compiled variant, through the same result assembly
        variant = name.removeprefix("compiled-")
        if variant != "generic" and not pareto_core.staircase_eligible(graph):
            return pareto_paths(graph, start, goal, backend="compiled", **kwargs)
        return _compiled_variant(graph, start, goal, variant, **kwargs)
    return pareto_paths(graph, start, goal, backend=name, **kwargs)


def _compiled_variant(
    graph: CostGraph, start: int, goal: int, variant: str, **kwargs: object
) -> ParetoResult:
    from services.planner.search import pareto

    s, t = graph.index_of(start), graph.index_of(goal)
    if s == t:
        return pareto_paths(graph, start, goal, backend="compiled")
    if variant == "buckets" and not pareto_core.buckets_eligible(graph):
        variant = "staircase"
    run = pareto_core.search(graph, s, t, variant=variant, **kwargs)
    return pareto._result(graph, run.solutions, run.labels_expanded, None, 0.0, run.heuristic_s, run.kind,
                          all_paths=bool(kwargs.get("all_paths")))


BACKENDS = ["python", "compiled", "compiled-generic", "compiled-staircase", "compiled-buckets", "tung-chew"]


def check_paths_are_real(result: ParetoResult, paths: dict[tuple[int, ...], set[tuple[float, ...]]],
                         start: int, goal: int) -> None:
    for path in result.paths:
        assert path.nodes[0] == start and path.nodes[-1] == goal
        assert len(set(path.nodes)) == len(path.nodes), f"path has a loop: {path.nodes}"
        # The reported cost must be what this node sequence's edges sum to (for some parallel edge choice).
        assert path.cost in paths.get(tuple(path.nodes), set()), f"{path} is not a path with that cost"


# ---------------------------------------------------------------------- properties
@pytest.mark.parametrize("backend", BACKENDS)
@SETTINGS
@given(case=small_graphs())
def test_pareto_set_equals_brute_force(backend: str, case: tuple[CostGraph, int, int]) -> None:
    graph, start, goal = case
    paths = enumerate_paths(graph, start, goal)
    expected = non_dominated(set().union(*paths.values())) if paths else set()
    result = run_backend(backend, graph, start, goal)
    costs = result.costs()
    assert set(costs) == expected
    assert len(costs) == len(expected), "each efficient vector must appear exactly once"
    assert costs == sorted(costs)
    assert result.complete
    if start != goal:
        check_paths_are_real(result, paths, start, goal)
    if not expected:
        assert result.reason == UNREACHABLE


@pytest.mark.parametrize("backend", ["python", "compiled"])
@SETTINGS
@given(case=small_graphs(max_edges=13))
def test_all_paths_equals_brute_force(backend: str, case: tuple[CostGraph, int, int]) -> None:
    graph, start, goal = case
    paths = enumerate_paths(graph, start, goal)
    efficient = non_dominated(set().union(*paths.values())) if paths else set()
    expected = {(nodes, cost) for nodes, costs in paths.items() for cost in costs if cost in efficient}
    result = pareto_paths(graph, start, goal, backend=backend, all_paths=True)
    got = [(tuple(p.nodes), p.cost) for p in result.paths]
    if start == goal:
        assert got == [((start,), tuple(0.0 for _ in range(graph.num_objectives)))]
        return
    assert set(got) == expected
    assert len(got) == len(expected), "a path must not be listed twice"
    assert [c for _, c in got] == sorted(c for _, c in got)
    check_paths_are_real(result, paths, start, goal)


@SETTINGS
@given(case=small_graphs(), limit=st.integers(min_value=1, max_value=4))
def test_max_paths_keeps_the_lexicographic_prefix(case: tuple[CostGraph, int, int], limit: int) -> None:
    graph, start, goal = case
    full = pareto_paths(graph, start, goal, backend="compiled")
    for backend in ("compiled", "python"):
        cut = pareto_paths(graph, start, goal, backend=backend, max_paths=limit)
        assert cut.costs() == full.costs()[:limit]
        assert cut.complete == (len(full.paths) <= limit)
        if not cut.complete:
            assert "max_paths" in cut.reason


# ---------------------------------------------------------------------- edge cases
def diamond(directed: bool = False) -> CostGraph:
    return CostGraph.from_edges(
        [(10, 20, (1, 5, 0)), (20, 40, (1, 5, 0)), (10, 30, (2, 0, 1)), (30, 40, (2, 0, 1)),
         (10, 40, (9, 9, 9)), (50, 60, (1, 1, 1))],
        3, directed=directed)


@pytest.mark.parametrize("backend", ["python", "compiled", "auto"])
def test_diamond_known_answer(backend: str) -> None:
    result = pareto_paths(diamond(), 10, 40, backend=backend)
    assert [(p.nodes, p.cost) for p in result.paths] == [
        ([10, 20, 40], (2.0, 10.0, 0.0)),
        ([10, 30, 40], (4.0, 0.0, 2.0)),
    ]
    assert result.complete and result.reason is None and result.labels_expanded > 0


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_start_equals_goal(backend: str) -> None:
    result = pareto_paths(diamond(), 30, 30, backend=backend)
    assert [(p.nodes, p.cost) for p in result.paths] == [([30], (0.0, 0.0, 0.0))]
    assert result.complete


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_unreachable_goal(backend: str) -> None:
    result = pareto_paths(diamond(), 10, 60, backend=backend)
    assert result.paths == [] and result.complete and result.reason == UNREACHABLE
    one_way = diamond(directed=True)
    assert pareto_paths(one_way, 40, 10, backend=backend).reason == UNREACHABLE


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_unknown_node(backend: str) -> None:
    with pytest.raises(UnknownNodeError, match="goal node 99 is not in the graph"):
        pareto_paths(diamond(), 10, 99, backend=backend)
    with pytest.raises(KeyError):  # UnknownNodeError is a KeyError, so callers may catch either
        pareto_paths(diamond(), -1, 10, backend=backend)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="backend"):
        pareto_paths(diamond(), 10, 40, backend="fast")
    with pytest.raises(ValueError, match="max_paths"):
        pareto_paths(diamond(), 10, 40, max_paths=0)


def test_max_paths_truncation_reason() -> None:
    result = pareto_paths(diamond(), 10, 40, max_paths=1)
    assert [p.cost for p in result.paths] == [(2.0, 10.0, 0.0)]
    assert not result.complete and "max_paths=1" in result.reason
    exact = pareto_paths(diamond(), 10, 40, max_paths=2)
    assert exact.complete and len(exact.paths) == 2


@pytest.mark.parametrize("bad", [(-1.0, 0.0), (math.nan, 0.0), (math.inf, 1.0)])
def test_invalid_cost_rejected_naming_the_edge(bad: tuple[float, float]) -> None:
    with pytest.raises(ValueError, match=r"edge #1 \(2, 3\)"):
        CostGraph.from_edges([(1, 2, (1.0, 1.0)), (2, 3, bad)], 2)


def test_zero_cost_cycle_all_paths_stays_loopless() -> None:
    # A zero-cost triangle: every detour through it ties with the direct path.
    graph = CostGraph.from_edges([(1, 2, (0, 0)), (2, 3, (0, 0)), (3, 1, (0, 0)), (3, 4, (1, 1))], 2)
    for backend in ("python", "compiled"):
        result = pareto_paths(graph, 1, 4, backend=backend, all_paths=True)
        assert sorted(p.nodes for p in result.paths) == [[1, 2, 3, 4], [1, 3, 4]]


def test_bucket_core_matches_heap_core_on_a_grid() -> None:
    # A 6x6 grid with integer costs: both staircase queues must agree with the python reference.
    rng = np.random.default_rng(7)
    edges = []
    for r in range(6):
        for c in range(6):
            v = r * 6 + c
            for w in ([v + 1] if c < 5 else []) + ([v + 6] if r < 5 else []):
                edges.append((v, w, tuple(int(x) for x in rng.integers(0, 8, size=3))))
    graph = CostGraph.from_edges(edges, 3)
    reference = pareto_paths(graph, 0, 35, backend="python").costs()
    for variant in ("buckets", "staircase", "generic"):
        assert _compiled_variant(graph, 0, 35, variant).costs() == reference
    assert len(reference) > 5
