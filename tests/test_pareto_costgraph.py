"""CostGraph: dense ids, CSR arrays, reverse arcs, objective subsets, validation and the edge-file reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.planner.search.costgraph import CostGraph, EdgeFileError, read_edges_csv


def arcs_of(graph: CostGraph, reverse: bool = False) -> set[tuple[int, int, tuple[float, ...]]]:
    """Arcs as (tail id, head id, costs) from the CSR arrays."""
    indptr, heads, costs = ((graph.rev_indptr, graph.rev_heads, graph.rev_costs) if reverse
                            else (graph.indptr, graph.heads, graph.costs))
    ids = graph.node_ids
    return {(int(ids[u]), int(ids[heads[a]]), tuple(costs[a]))
            for u in range(graph.num_nodes) for a in range(indptr[u], indptr[u + 1])}


def test_undirected_edges_become_two_arcs() -> None:
    graph = CostGraph.from_edges([(7, -3, (1, 2)), (-3, 100, (3, 4))], 2)
    assert graph.nodes() == [7, -3, 100] and graph.index_of(100) == 2
    assert arcs_of(graph) == {(7, -3, (1.0, 2.0)), (-3, 7, (1.0, 2.0)), (-3, 100, (3.0, 4.0)),
                              (100, -3, (3.0, 4.0))}
    assert graph.num_edges == 2 and graph.num_arcs == 4 and graph.num_objectives == 2
    assert graph.indptr.dtype == graph.heads.dtype == np.int32 and graph.costs.dtype == np.float64


def test_directed_graph_has_a_reverse_graph() -> None:
    graph = CostGraph.from_edges([(1, 2, (5,)), (2, 3, (6,))], 1, directed=True)
    assert arcs_of(graph) == {(1, 2, (5.0,)), (2, 3, (6.0,))}
    assert arcs_of(graph, reverse=True) == {(2, 1, (5.0,)), (3, 2, (6.0,))}


def test_parallel_edges_are_kept_and_isolated_nodes_declared() -> None:
    graph = CostGraph.from_edges([(1, 2, (1, 0)), (1, 2, (0, 1))], 2, nodes=[9, 1, 2])
    assert graph.nodes() == [9, 1, 2] and graph.has_node(9) and not graph.has_node(3)
    assert sorted(arcs_of(graph)) == sorted({(1, 2, (1.0, 0.0)), (1, 2, (0.0, 1.0)), (2, 1, (1.0, 0.0)),
                                             (2, 1, (0.0, 1.0))})
    assert graph.edges() == [(1, 2, (1.0, 0.0)), (1, 2, (0.0, 1.0))]


def test_graph_arrays_are_read_only() -> None:
    graph = CostGraph.from_edges([(1, 2, (1, 0))], 2)
    with pytest.raises(ValueError):
        graph.costs[0, 0] = 5.0


def test_objectives_subset_reorders() -> None:
    graph = CostGraph.from_edges([(1, 2, (1, 2, 3))], 3, directed=True)
    sub = graph.objectives_subset([2, 0])
    assert sub.edges() == [(1, 2, (3.0, 1.0))] and sub.directed
    assert graph.edges() == [(1, 2, (1.0, 2.0, 3.0))]  # the original is untouched
    for bad, message in (([], "at least one"), ([3], "out of range"), ([0, 0], "repeat")):
        with pytest.raises(ValueError, match=message):
            graph.objectives_subset(bad)


@pytest.mark.parametrize(
    ("edges", "k", "error", "message"),
    [
        ([(1, 2, (1, -2))], 2, ValueError, r"edge #0 \(1, 2\): costs must be finite and non-negative"),
        ([(1, 2, (1,))], 2, ValueError, "expected 2 costs, got 1"),
        ([(1, 2, ("a", 1))], 2, ValueError, "sequence of numbers"),
        ([(1, 2)], 2, ValueError, r"edge #0 must be \(u, v, costs\)"),
        ([(1.5, 2, (1, 1))], 2, TypeError, "node ids must be integers"),
        ([], 0, ValueError, "num_objectives must be >= 1"),
    ],
)
def test_bad_edges_are_rejected(edges: list, k: int, error: type[Exception], message: str) -> None:
    with pytest.raises(error, match=message):
        CostGraph.from_edges(edges, k)


def test_read_edges_csv_with_header_comments_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "e.csv"
    path.write_text("# n=4 m=2 k=2\n\n1,2,3,4\n# a comment\n2, 3 ,5.5,0\n")
    graph = read_edges_csv(path)
    assert graph.nodes() == [1, 2, 3, 4]  # node 4 only declared by the header
    assert graph.edges() == [(1, 2, (3.0, 4.0)), (2, 3, (5.5, 0.0))]
    assert read_edges_csv(path, directed=True).directed


def test_read_edges_csv_without_header(tmp_path: Path) -> None:
    path = tmp_path / "e.csv"
    path.write_text("10,20,1\n20,30,2\n")
    assert read_edges_csv(path).nodes() == [10, 20, 30]


def test_read_edges_csv_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "e.csv"
    path.write_text("# nothing\n")
    with pytest.raises(EdgeFileError, match="no edges"):
        read_edges_csv(path)
    with pytest.raises(FileNotFoundError):
        read_edges_csv(tmp_path / "missing.csv")
