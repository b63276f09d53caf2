"""An immutable, compiled multi-objective graph for the planner.

`CostGraph` maps arbitrary integer node ids to dense indices ``0..n-1`` and stores the arcs in CSR
(compressed sparse row) form: the arcs leaving dense node ``u`` are ``indptr[u]:indptr[u+1]`` with heads
``heads[a]`` and cost vectors ``costs[a, :]``. An undirected edge becomes two arcs. Parallel edges are kept
(they can carry different cost vectors). Costs must be finite and non-negative, which every exact label
setting algorithm in :mod:`services.planner.search.pareto` relies on.

The arrays are plain numpy (``int32`` indices, ``float64`` costs), so the numba core in
:mod:`services.planner.search.compiled` can consume them directly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import edgefile

__all__ = ["CostGraph", "EdgeFile", "EdgeFileError", "read_edge_file", "read_edges_csv"]

EdgeFileError = edgefile.EdgeFileError  # where callers of the reader have always found it


@dataclass(frozen=True, eq=False)
class CostGraph:
    """Immutable multi-objective graph in CSR form.

    Attributes:
        node_ids: ``(n,)`` int64, original id of each dense index.
        indptr: ``(n+1,)`` int32, CSR row pointers of the forward arcs.
        heads: ``(A,)`` int32, dense head of each forward arc.
        costs: ``(A, k)`` float64, cost vector of each forward arc.
        arc_edge: ``(A,)`` int32, index of the input edge each arc came from.
        rev_indptr, rev_heads, rev_costs: the reverse graph (arcs turned around), used for heuristics
            computed backwards from a goal. For an undirected graph these are the forward arrays.
        edges_u, edges_v: ``(E,)`` int32 dense endpoints of the input edges, in input order.
        edge_costs: ``(E, k)`` float64 cost vectors of the input edges.
        directed: whether an edge ``(u, v)`` allows travel ``u -> v`` only.
    """

    node_ids: np.ndarray
    indptr: np.ndarray
    heads: np.ndarray
    costs: np.ndarray
    arc_edge: np.ndarray
    rev_indptr: np.ndarray
    rev_heads: np.ndarray
    rev_costs: np.ndarray
    edges_u: np.ndarray
    edges_v: np.ndarray
    edge_costs: np.ndarray
    directed: bool
    _index: dict[int, int] = field(repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_edges(
        cls,
        edges: Iterable[tuple[int, int, Sequence[float]]],
        num_objectives: int,
        directed: bool = False,
        nodes: Iterable[int] | None = None,
    ) -> CostGraph:
        """Compile a graph from ``(u, v, costs)`` triples.

        Args:
            edges: ``(u, v, costs)`` with integer node ids and ``num_objectives`` costs each.
            num_objectives: number of objectives ``k >= 1``.
            directed: if False each edge is usable both ways.
            nodes: optional extra node ids (isolated nodes, or to fix the dense order: listed nodes get
                indices first, in the given order; nodes only seen in edges follow in first-seen order).

        Returns:
            The compiled graph.

        Raises:
            ValueError: ``num_objectives < 1``, a cost vector of the wrong length, a negative, NaN or
                infinite cost (the message names the edge), costs whose column sums overflow a double,
                or a node id outside the signed 64-bit range.
            TypeError: a node id that is not an integer.

        Example:
            >>> graph = CostGraph.from_edges([(10, 20, (1.5, 2)), (20, 30, (1.0, 0))], 2)
            >>> graph.num_nodes, graph.num_arcs, graph.nodes()
            (3, 4, [10, 20, 30])
            >>> CostGraph.from_edges([(1, 2, (1e308,)), (2, 3, (1e308,))], 1)  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ValueError: costs too large: the sum of objective c1 over all edges overflows a double ...
        """
        if num_objectives < 1:
            raise ValueError(f"num_objectives must be >= 1, got {num_objectives}")
        index: dict[int, int] = {}
        order: list[int] = []

        def dense(node: object) -> int:
            key = _as_node_id(node)
            found = index.get(key)
            if found is None:
                found = index[key] = len(order)
                order.append(key)
            return found

        for node in nodes or ():
            dense(node)
        us: list[int] = []
        vs: list[int] = []
        rows: list[Sequence[float]] = []
        for number, edge in enumerate(edges):
            try:
                u, v, cost = edge
            except (TypeError, ValueError) as exc:
                raise ValueError(f"edge #{number} must be (u, v, costs), got {edge!r}") from exc
            us.append(dense(u))
            vs.append(dense(v))
            rows.append(_checked_cost(cost, num_objectives, f"edge #{number} ({u}, {v})"))
        edge_costs = np.asarray(rows, dtype=np.float64).reshape(len(rows), num_objectives)
        _check_sums(edge_costs)
        return cls._compile(
            np.asarray(order, dtype=np.int64),
            index,
            np.asarray(us, dtype=np.int32),
            np.asarray(vs, dtype=np.int32),
            edge_costs,
            directed,
        )

    @classmethod
    def from_arrays(
        cls,
        us: np.ndarray,
        vs: np.ndarray,
        costs: np.ndarray,
        directed: bool = False,
        nodes: Iterable[int] | None = None,
    ) -> CostGraph:
        """The graph :meth:`from_edges` compiles from ``zip(us, vs, costs)``, built without a Python loop.

        For large inputs (an edge file of a city): endpoints ``us``, ``vs`` as integer arrays, ``costs``
        as an ``(edges, k)`` array. Same dense order, same checks (and errors) as :meth:`from_edges`.

        >>> a = CostGraph.from_arrays(np.array([10, 20]), np.array([20, 30]), np.array([[1.5, 2], [1.0, 0]]))
        >>> b = CostGraph.from_edges([(10, 20, (1.5, 2)), (20, 30, (1.0, 0))], 2)
        >>> a.nodes() == b.nodes() and a.edges() == b.edges()
        True
        """
        us, vs = np.asarray(us, dtype=np.int64).ravel(), np.asarray(vs, dtype=np.int64).ravel()
        costs = np.asarray(costs, dtype=np.float64)
        if costs.ndim != 2 or costs.shape[1] < 1 or len(costs) != len(us) or len(us) != len(vs):
            raise ValueError(f"costs must be (edges, k >= 1) with one row per edge, got shape {costs.shape} "
                             f"for {len(us)} and {len(vs)} endpoints")
        bad = np.flatnonzero(~(np.isfinite(costs) & (costs >= 0.0)).all(axis=1))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"edge #{i} ({us[i]}, {vs[i]}): costs must be finite and non-negative, "
                             f"got {costs[i].tolist()}")
        _check_sums(costs)
        listed = np.array([_as_node_id(node) for node in nodes], dtype=np.int64) if (
            nodes is not None and not isinstance(nodes, range)) else (
            np.arange(nodes.start, nodes.stop, nodes.step, dtype=np.int64) if nodes is not None
            else np.empty(0, np.int64))
        # Dense order as from_edges gives it: listed nodes first, then endpoints in first-seen order.
        seen = np.concatenate([listed, np.column_stack([us, vs]).ravel()])
        distinct, first = np.unique(seen, return_index=True)
        rank = np.empty(len(distinct), dtype=np.int64)
        rank[np.argsort(first, kind="stable")] = np.arange(len(distinct))
        node_ids = seen[np.sort(first)]
        index = dict(zip(node_ids.tolist(), range(len(node_ids)), strict=True))
        dense_u = rank[np.searchsorted(distinct, us)].astype(np.int32)
        dense_v = rank[np.searchsorted(distinct, vs)].astype(np.int32)
        return cls._compile(node_ids, index, dense_u, dense_v, np.array(costs, dtype=np.float64), directed)

    @classmethod
    def _compile(
        cls,
        node_ids: np.ndarray,
        index: dict[int, int],
        edges_u: np.ndarray,
        edges_v: np.ndarray,
        edge_costs: np.ndarray,
        directed: bool,
    ) -> CostGraph:
        n = len(node_ids)
        edge_numbers = np.arange(len(edges_u), dtype=np.int32)
        if directed:
            tails, heads, arc_edge = edges_u, edges_v, edge_numbers
        else:
            tails = np.concatenate([edges_u, edges_v])
            heads = np.concatenate([edges_v, edges_u])
            arc_edge = np.concatenate([edge_numbers, edge_numbers])
        indptr, fwd_heads, fwd_costs, fwd_edge = _csr(n, tails, heads, edge_costs[arc_edge], arc_edge)
        if directed:
            rev_indptr, rev_heads, rev_costs, _ = _csr(n, heads, tails, edge_costs[arc_edge], arc_edge)
        else:
            rev_indptr, rev_heads, rev_costs = indptr, fwd_heads, fwd_costs
        arrays = (node_ids, indptr, fwd_heads, fwd_costs, fwd_edge, rev_indptr, rev_heads, rev_costs,
                  edges_u, edges_v, edge_costs)
        for array in arrays:
            array.setflags(write=False)
        return cls(*arrays, directed=bool(directed), _index=index)

    # ------------------------------------------------------------------ queries
    @property
    def num_nodes(self) -> int:
        """Number of nodes ``n``."""
        return len(self.node_ids)

    @property
    def num_edges(self) -> int:
        """Number of input edges (an undirected edge counts once)."""
        return len(self.edges_u)

    @property
    def num_arcs(self) -> int:
        """Number of forward arcs (an undirected edge counts twice)."""
        return len(self.heads)

    @property
    def num_objectives(self) -> int:
        """Number of objectives ``k``."""
        return self.edge_costs.shape[1]

    def has_node(self, node: int) -> bool:
        """Whether ``node`` (an original id) is in the graph."""
        return node in self._index

    def index_of(self, node: int) -> int:
        """Dense index of original id ``node``; raises ``KeyError`` if it is not in the graph."""
        return self._index[node]

    def nodes(self) -> list[int]:
        """Original node ids in dense order."""
        return [int(x) for x in self.node_ids]

    def edges(self) -> list[tuple[int, int, tuple[float, ...]]]:
        """The input edges as ``(u, v, costs)`` in original ids and input order."""
        ids = self.node_ids
        return [
            (int(ids[u]), int(ids[v]), tuple(float(c) for c in row))
            for u, v, row in zip(self.edges_u, self.edges_v, self.edge_costs, strict=True)
        ]

    def objectives_subset(self, indices: Sequence[int]) -> CostGraph:
        """A graph over the chosen objectives (0-based ``indices``) in the given order.

        Raises:
            ValueError: empty selection, an index out of range, or a repeated index.
        """
        chosen = [int(i) for i in indices]
        if not chosen:
            raise ValueError("objectives_subset needs at least one objective index")
        k = self.num_objectives
        bad = [i for i in chosen if not 0 <= i < k]
        if bad:
            raise ValueError(f"objective indices {bad} out of range for a graph with {k} objectives")
        if len(set(chosen)) != len(chosen):
            raise ValueError(f"objective indices must not repeat, got {chosen}")
        return CostGraph._compile(
            self.node_ids.copy(),
            dict(self._index),
            self.edges_u.copy(),
            self.edges_v.copy(),
            np.ascontiguousarray(self.edge_costs[:, chosen]),
            self.directed,
        )

    def __repr__(self) -> str:
        kind = "directed" if self.directed else "undirected"
        return (f"CostGraph({kind}, nodes={self.num_nodes}, edges={self.num_edges}, "
                f"objectives={self.num_objectives})")


# ---------------------------------------------------------------------- helpers
def _as_node_id(node: object) -> int:
    if isinstance(node, bool) or not isinstance(node, (int, np.integer)):
        raise TypeError(f"node ids must be integers, got {node!r}")
    if not -(2**63) <= int(node) < 2**63:
        raise ValueError(f"node id {node} does not fit in a signed 64-bit integer")
    return int(node)


def _check_sums(edge_costs: np.ndarray) -> None:
    """Refuse costs whose sums could overflow to ``inf`` (that would turn answers wrong, not slow).

    A loopless path uses each edge at most once, so its cost is at most the column sum ``S``; a search
    also adds a lower bound of at most ``S`` to it. ``2 * S`` finite keeps every sum finite.
    """
    with np.errstate(over="ignore"):
        doubled = 2.0 * edge_costs.sum(axis=0)
    bad = np.flatnonzero(~np.isfinite(doubled))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"costs too large: the sum of objective c{i + 1} over all edges overflows a double "
                         f"(largest cost {edge_costs[:, i].max():.3g}); scale that objective down")


def _checked_cost(cost: Sequence[float], k: int, where: str) -> list[float]:
    try:
        values = [float(c) for c in cost]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: costs must be a sequence of numbers, got {cost!r}") from exc
    if len(values) != k:
        raise ValueError(f"{where}: expected {k} costs, got {len(values)}")
    for c in values:
        if math.isnan(c) or math.isinf(c) or c < 0.0:
            raise ValueError(f"{where}: costs must be finite and non-negative, got {values}")
    return values


def _csr(
    n: int, tails: np.ndarray, heads: np.ndarray, costs: np.ndarray, arc_edge: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sort arcs by tail (stable, so input order is kept among a node's arcs) into CSR arrays."""
    order = np.argsort(tails, kind="stable")
    counts = np.bincount(tails, minlength=n) if len(tails) else np.zeros(n, dtype=np.int64)
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(counts, out=indptr[1:])
    return (
        indptr,
        np.ascontiguousarray(heads[order], dtype=np.int32),
        np.ascontiguousarray(costs[order], dtype=np.float64).reshape(len(order), costs.shape[1]),
        np.ascontiguousarray(arc_edge[order], dtype=np.int32),
    )


def read_edges_csv(path: str | Path, directed: bool = False) -> CostGraph:
    """Read an edge file (the ``edges.csv`` format of :mod:`shared.edgefile`) into a graph.

    Same as :func:`read_edge_file` without the column names.
    """
    return read_edge_file(path, directed).graph


@dataclass(frozen=True)
class EdgeFile:
    """An edge file read by :func:`read_edge_file`: the graph and the names of its cost columns."""

    graph: CostGraph
    names: tuple[str, ...]


def read_edge_file(path: str | Path, directed: bool = False) -> EdgeFile:
    """Read an edge file (rows ``[kind,]u,v,c1,...,ck``, :func:`shared.edgefile.read_edge_rows`) into a graph.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        EdgeFileError: anything else that makes the file unusable, in one line naming the file (and the
            line), as :func:`shared.edgefile.read_edge_rows` says, or costs so large that path costs would
            overflow.
    """
    rows = edgefile.read_edge_rows(path)
    try:
        graph = CostGraph.from_arrays(rows.us, rows.vs, rows.costs, directed=directed, nodes=rows.nodes)
    except ValueError as exc:  # costs whose sums overflow
        raise EdgeFileError(f"{rows.path}: {exc}") from None
    return EdgeFile(graph, rows.names)
