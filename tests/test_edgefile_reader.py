"""The edge-file reader's bulk path reads exactly what the line-by-line path reads, and the compiled graph
built from arrays is the one built from triples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner.search.costgraph import CostGraph
from shared import edgefile
from tests.conftest import require_shared

GRAPH_FIELDS = ("node_ids", "indptr", "heads", "costs", "arc_edge", "rev_indptr", "rev_heads", "rev_costs",
                "edges_u", "edges_v", "edge_costs")


def same_rows(a: edgefile.EdgeRows, b: edgefile.EdgeRows) -> bool:
    return (a.edges == b.edges and a.names == b.names and a.nodes == b.nodes and a.us.dtype == b.us.dtype
            and a.costs.dtype == b.costs.dtype and a.costs.shape == b.costs.shape)


def same_graph(a: CostGraph, b: CostGraph) -> bool:
    return a._index == b._index and a.directed == b.directed and all(
        getattr(a, f).dtype == getattr(b, f).dtype and np.array_equal(getattr(a, f), getattr(b, f))
        for f in GRAPH_FIELDS)


@pytest.mark.parametrize("instance", ["road20", "road40", "road80", "grid30"])
def test_benchmark_files_take_the_bulk_path_and_read_the_same(instance: str) -> None:
    path = require_shared("bench", "mosp") / instance / "edges.csv"
    text = path.read_text()
    bulk = edgefile._parse_plain_rows(path, text)
    assert bulk is not None, "a benchmark file is plain: it must not fall back to the line-by-line path"
    assert same_rows(bulk, edgefile._parse_rows(path, text.splitlines()))


number = st.one_of(st.integers(0, 10**6).map(str), st.floats(0, 1e6, allow_nan=False).map(repr),
                   st.sampled_from(["1e3", "2.5E-1", ".5", "5.", "-0", "+1", "1e400", "-1", "1.2.3", "e5", ""]))
node = st.one_of(st.integers(-5, 40).map(str), st.sampled_from(["+3", "1e1", "99999999999999999999", "-", "4.0"]))


@settings(max_examples=300, deadline=None)
@given(rows=st.lists(st.tuples(node, node, st.lists(number, min_size=1, max_size=3)), min_size=1, max_size=12),
       header=st.sampled_from([None, "benchmark", "wrong"]), trailing_newline=st.booleans())
def test_bulk_path_agrees_with_the_line_by_line_path(tmp_path_factory: pytest.TempPathFactory, rows, header,
                                                     trailing_newline: bool) -> None:
    lines = [",".join([u, v, *costs]) for u, v, costs in rows]
    if header == "benchmark":
        lines.insert(0, f"# n=40 m={len(rows)} k={len(rows[0][2])}")
    elif header == "wrong":
        lines.insert(0, "# n=3 m=1 k=1")
    text = "\n".join(lines) + ("\n" if trailing_newline else "")
    path = tmp_path_factory.mktemp("edges") / "edges.csv"
    try:
        careful = edgefile._parse_rows(path, text.splitlines())
    except edgefile.EdgeFileError:
        careful = None
    bulk = edgefile._parse_plain_rows(path, text)
    if careful is None:
        assert bulk is None, "the bulk path accepted a file the careful path refuses"
    elif bulk is not None:
        assert same_rows(bulk, careful)


@settings(max_examples=200, deadline=None)
@given(edges=st.lists(st.tuples(st.integers(-3, 30), st.integers(-3, 30),
                                st.tuples(st.floats(0, 50, allow_nan=False), st.integers(0, 4))),
                      max_size=25),
       nodes=st.one_of(st.none(), st.lists(st.integers(-3, 40), max_size=6), st.just(range(1, 11))),
       directed=st.booleans())
def test_from_arrays_builds_the_graph_from_edges_builds(edges, nodes, directed: bool) -> None:
    us = np.array([u for u, _, _ in edges], dtype=np.int64)
    vs = np.array([v for _, v, _ in edges], dtype=np.int64)
    costs = np.array([c for _, _, c in edges], dtype=np.float64).reshape(len(edges), 2)
    expected = CostGraph.from_edges(edges, 2, directed=directed, nodes=nodes)
    assert same_graph(CostGraph.from_arrays(us, vs, costs, directed=directed, nodes=nodes), expected)


def test_from_arrays_refuses_a_negative_cost_naming_the_edge() -> None:
    with pytest.raises(ValueError, match=r"edge #1 \(2, 3\): costs must be finite and non-negative"):
        CostGraph.from_arrays(np.array([1, 2]), np.array([2, 3]), np.array([[1.0], [-1.0]]))


def test_a_file_with_a_kind_column_reads_the_same_either_way(tmp_path: Path) -> None:
    path = tmp_path / "edges.csv"
    edgefile.write_edges_csv(path, [("odometry", 0, 1, [1.25]), ("loop", 1, 2, [0.5])], ["distance"])
    rows = edgefile.read_edge_rows(path)
    assert rows.edges == [(0, 1, [1.25]), (1, 2, [0.5])] and rows.names == ("distance",)
