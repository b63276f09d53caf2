"""The compiled planner reproduces the exact Pareto set sizes of the benchmark instances.

Instances: ../shared/bench/mosp (data beside the repository, found as ``$MOPP_SHARED`` or
``<repo root>/../shared``); their exact sizes are listed in docs/planner-search.md. road80 1-6400 (20421
vectors) is left to ``bench/bench_planner.py``: it takes seconds, too long for the suite.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.planner.search.costgraph import CostGraph, read_edges_csv
from services.planner.search.pareto import pareto_paths
from tests.conftest import require_shared

EXPECTED_SIZES = {
    "road20": {(1, 400): 103, (390, 102): 177, (194, 83): 67, (31, 390): 45, (47, 285): 64, (209, 370): 4},
    "grid30": {(1, 900): 1271, (432, 109): 123, (653, 193): 158, (686, 522): 68, (553, 710): 23,
               (737, 628): 16},
    "road40": {(1, 1600): 1889, (261, 1283): 529, (569, 992): 217, (863, 453): 60, (295, 267): 33,
               (1067, 1220): 13},
    "road80": {(1, 6400): 20421, (5916, 3795): 642, (3660, 4418): 478, (4075, 4578): 382, (2950, 1815): 54,
               (3714, 3311): 5},
}
TOO_SLOW_FOR_SUITE = {("road80", (1, 6400))}


def mosp_dir() -> Path:
    return require_shared("bench", "mosp")


def read_queries(path: Path) -> list[tuple[int, int]]:
    rows = [line.split(",") for line in path.read_text().splitlines() if line.strip()]
    return [(int(s), int(t)) for s, t in rows]


_graphs: dict[str, CostGraph] = {}


def load(instance: str) -> CostGraph:
    if instance not in _graphs:
        _graphs[instance] = read_edges_csv(mosp_dir() / instance / "edges.csv")
    return _graphs[instance]


CASES = [(name, query) for name, queries in EXPECTED_SIZES.items() for query in queries
         if (name, query) not in TOO_SLOW_FOR_SUITE]


def test_queries_files_match_the_table() -> None:
    base = mosp_dir()
    for name, queries in EXPECTED_SIZES.items():
        assert set(read_queries(base / name / "queries.csv")) == set(queries), name


@pytest.mark.parametrize(("instance", "query"), CASES, ids=[f"{n}-{s}-{t}" for n, (s, t) in CASES])
def test_pareto_size_matches_reference(instance: str, query: tuple[int, int]) -> None:
    graph = load(instance)
    start, goal = query
    result = pareto_paths(graph, start, goal, backend="compiled")
    assert result.complete
    assert len(result.paths) == EXPECTED_SIZES[instance][query]
    costs = np.array(result.costs())
    # Mutually non-dominated: no vector is <= another in every objective.
    le = np.all(costs[:, None, :] <= costs[None, :, :], axis=2)
    np.fill_diagonal(le, False)
    assert not le.any()
    # Every path is loopless, joins start to goal and its edges sum to its cost.
    edge_cost = {}
    for u, v, c in graph.edges():
        edge_cost[(u, v)] = edge_cost[(v, u)] = c
    for path in result.paths:
        assert path.nodes[0] == start and path.nodes[-1] == goal
        assert len(set(path.nodes)) == len(path.nodes)
        total = np.sum([edge_cost[(a, b)] for a, b in zip(path.nodes, path.nodes[1:], strict=False)], axis=0)
        assert tuple(total) == path.cost
