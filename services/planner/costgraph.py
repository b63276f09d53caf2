"""An immutable, compiled multi-objective graph for the planner.

`CostGraph` maps arbitrary integer node ids to dense indices ``0..n-1`` and stores the arcs in CSR
(compressed sparse row) form: the arcs leaving dense node ``u`` are ``indptr[u]:indptr[u+1]`` with heads
``heads[a]`` and cost vectors ``costs[a, :]``. An undirected edge becomes two arcs. Parallel edges are kept
(they can carry different cost vectors). Costs must be finite and non-negative, which every exact label
setting algorithm in :mod:`services.planner.pareto` relies on.

The arrays are plain numpy (``int32`` indices, ``float64`` costs), so the numba core in
:mod:`services.planner.pareto_core` can consume them directly.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import edgefile

__all__ = ["CostGraph", "EdgeFile", "EdgeFileError", "read_edge_file", "read_edges_csv"]

# Optional header of the benchmark format: "# n=400 m=724 k=3".
_HEADER = re.compile(r"^#\s*n=(\d+)\s+m=(\d+)\s+k=(\d+)\s*$")


class EdgeFileError(ValueError):
    """An edge file could not be parsed; the message names the file and line."""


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
    """Read an edge file: rows ``[kind,]u,v,c1,...,ck`` (format: :mod:`shared.edgefile`).

    The number of objectives ``k`` is taken from the header row or the first data row; every row must
    have the same number of columns. If the first line is the benchmark header ``# n=<n> m=<m> k=<k>``,
    nodes ``1..n`` are declared (so isolated nodes exist and a query to them reports "unreachable") and
    ``m`` and ``k`` are checked against the rows. Files written by ``mopp slam --out`` (header
    ``kind,a,b,distance``) read as one objective named ``distance``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        EdgeFileError: anything else that makes the file unusable, in one line naming the file (and the
            line): not readable (a directory, no permission), not UTF-8 text, a malformed row (wrong
            column count, non-integer or out-of-range id, non-number or negative cost), a header that
            disagrees with the rows, or costs so large that path costs would overflow.
    """
    path = Path(path)
    try:
        with path.open("rb") as handle:
            return _parse_edges(path, _bounded_lines(path, handle), directed)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise EdgeFileError(f"{path}: cannot read the edge file: {exc.strerror or exc}") from None


def _bounded_lines(path: Path, handle) -> Iterable[str]:
    """The file's lines as text, read one at a time (never the whole file), within the format's limits."""
    offset = 0
    while True:
        raw = handle.readline(edgefile.MAX_LINE_BYTES + 1)
        if not raw:
            return
        if len(raw) > edgefile.MAX_LINE_BYTES:
            raise EdgeFileError(f"{path}: a line at byte offset {offset} is longer than "
                                f"{edgefile.MAX_LINE_BYTES} bytes (is this an edge file?)")
        if offset + len(raw) > edgefile.MAX_FILE_BYTES:
            raise EdgeFileError(f"{path}: larger than the {edgefile.MAX_FILE_BYTES >> 20} MiB an edge file may have")
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise EdgeFileError(f"{path}: not UTF-8 text (byte {raw[exc.start]:#04x} at offset "
                                f"{offset + exc.start})") from None
        offset += len(raw)
        yield line


def _parse_edges(path: Path, lines: Iterable[str], directed: bool) -> EdgeFile:
    header: tuple[int, int, int] | None = None
    columns: edgefile.EdgeColumns | None = None
    edges: list[tuple[int, int, list[float]]] = []
    k: int | None = None
    has_kind = False
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            match = _HEADER.match(line)
            if number == 1 and match:
                header = (int(match[1]), int(match[2]), int(match[3]))
                if header[0] > edgefile.MAX_DECLARED_NODES:
                    raise EdgeFileError(f"{path}:1: the header declares {_short(match[1], 40)} nodes, more than "
                                        f"{edgefile.MAX_DECLARED_NODES}")
            continue
        fields = [f.strip() for f in line.split(",")]
        where = f"{path}:{number}"
        if k is None and columns is None and edgefile.is_header(fields):
            columns = edgefile.header_columns(fields)
            has_kind, k = columns.has_kind, len(columns.names)
            if k < 1:
                raise EdgeFileError(f"{where}: the header row names no cost column: {_short(line)}")
            continue
        ids_at = 1 if has_kind else 0  # only a header row starting with "kind" declares that column
        if k is None:
            k = len(fields) - 2 - ids_at
            if k < 1:
                raise EdgeFileError(f"{where}: a row needs {'kind,' if has_kind else ''}u,v and at least "
                                    f"one cost: {_short(line)}")
        if len(fields) != k + 2 + ids_at:
            raise EdgeFileError(f"{where}: expected {k + 2 + ids_at} columns, got {len(fields)}: "
                                f"{_short(line)}")
        try:
            u, v = edgefile.parse_node_id(fields[ids_at]), edgefile.parse_node_id(fields[ids_at + 1])
        except ValueError as exc:
            raise EdgeFileError(f"{where}: {exc}: {_short(line)}") from None
        try:
            cost = _checked_cost(fields[ids_at + 2:], k, "row")
        except ValueError as exc:
            raise EdgeFileError(f"{where}: {exc}: {_short(line)}") from None
        edges.append((u, v, cost))
    if k is None:
        if header is None:
            raise EdgeFileError(f"{path}: no edges and no '# n=.. m=.. k=..' header")
        k = header[2]
    nodes: Iterable[int] | None = None
    if header is not None:
        n, m, hk = header
        if hk != k or m != len(edges):
            raise EdgeFileError(f"{path}:1: header says m={m} k={hk} but the file has {len(edges)} rows "
                                f"with k={k}")
        bad = next(((u, v) for u, v, _ in edges if not (1 <= u <= n and 1 <= v <= n)), None)
        if bad is not None:
            raise EdgeFileError(f"{path}: edge {bad} has a node outside 1..{n} declared by the header")
        nodes = range(1, n + 1)
    names = columns.names if columns is not None else tuple(f"c{i + 1}" for i in range(k))
    try:
        graph = CostGraph.from_edges(edges, k, directed=directed, nodes=nodes)
    except ValueError as exc:  # costs whose sums overflow
        raise EdgeFileError(f"{path}: {exc}") from None
    return EdgeFile(graph, names)


def _short(line: str, limit: int = 80) -> str:
    """A row quoted for an error message, cut to ``limit`` characters (a bad file can have huge lines)."""
    return repr(line if len(line) <= limit else line[:limit] + "...")
