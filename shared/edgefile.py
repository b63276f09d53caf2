"""The ``edges.csv`` format: what ``mopp slam --out`` writes and ``mopp pareto --edges`` reads.

It lives here, below both services, because it is a contract between them (like the bus messages): the
SLAM side writes it, the planner side reads it, and neither may import the other.

One line per edge, comma-separated::

    # n=3 m=2 k=1              optional first line (benchmark files): declares nodes 1..n, m rows, k costs
    kind,a,b,distance          optional header row naming the columns
    odometry,0,1,1.250000      [kind,] node, node, cost 1, ..., cost k

- ``kind`` is an optional leading text column (``odometry``, ``loop``, ...). It is for people reading
  the file; the planner ignores it. A file has it on every row or on none.
- node ids are integers that fit in a signed 64-bit integer, written in ASCII digits.
- ``k >= 1`` costs per row, finite and non-negative, the same ``k`` on every row.
- ``#`` lines and blank lines are skipped anywhere.

The reader (:func:`read_edge_rows`) sits next to the writer (:func:`write_edges_csv`) and returns plain
rows; the planner compiles them into its search graph
(:func:`services.planner.search.costgraph.read_edge_file`).

The header row is recognised by its first two fields not being integers (``kind,a,b,...`` or
``u,v,c1,...``); only a header starting with ``kind`` declares the kind column. Without a header row the
columns are named ``c1..ck`` and there is no kind column.

Example:
    >>> columns = header_columns(["kind", "a", "b", "distance"])
    >>> columns.has_kind, columns.names
    (True, ('distance',))
    >>> format_row(0, 1, [1.25], kind="odometry")
    'odometry,0,1,1.250000'
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.node_id import _INT_TEXT, parse_node_id

__all__ = [
    "KIND",
    "MAX_DECLARED_NODES",
    "MAX_FILE_BYTES",
    "MAX_LINE_BYTES",
    "EdgeColumns",
    "EdgeFileError",
    "EdgeRows",
    "format_row",
    "header_columns",
    "header_row",
    "is_header",
    "parse_node_id",
    "read_edge_rows",
    "write_edges_csv",
]

KIND = "kind"
# Reading limits (issue 22: ``--edges /dev/zero`` grew to 8 GB): the file is streamed line by line, and refused
# past these. 1 GiB holds about 20 million rows, more than a continent's road network at one row per road edge;
# a row of 64 KiB holds thousands of costs.
MAX_FILE_BYTES = 1 << 30
MAX_LINE_BYTES = 64 * 1024
MAX_DECLARED_NODES = 100_000_000  # the ``# n=`` header declares nodes 1..n, each of which is allocated
# Optional first line of the benchmark format: "# n=400 m=724 k=3".
_BENCHMARK_HEADER = re.compile(r"^#\s*n=(\d+)\s+m=(\d+)\s+k=(\d+)\s*$")


class EdgeFileError(ValueError):
    """An edge file could not be parsed; the message names the file and line."""


@dataclass(frozen=True, eq=False)
class EdgeRows:
    """An edge file's content: the rows' endpoints ``us``, ``vs`` (int64) and ``costs`` (``(rows, k)``
    float64), the cost columns' names, and the declared nodes (``1..n`` of a benchmark header, else None:
    just the nodes the rows name)."""

    path: Path
    us: np.ndarray
    vs: np.ndarray
    costs: np.ndarray
    names: tuple[str, ...]
    nodes: range | None

    @property
    def k(self) -> int:
        """Costs per row."""
        return self.costs.shape[1]

    @property
    def edges(self) -> list[tuple[int, int, list[float]]]:
        """The rows as ``(u, v, costs)`` triples."""
        return list(zip(self.us.tolist(), self.vs.tolist(), self.costs.tolist(), strict=True))


@dataclass(frozen=True)
class EdgeColumns:
    """What a header row says: whether rows start with a ``kind`` column, and the cost columns' names."""

    has_kind: bool
    names: tuple[str, ...]


def is_header(fields: Sequence[str]) -> bool:
    """Whether the first data line of a file is a header row: neither of its first two fields is an integer.

    >>> is_header(["kind", "a", "b", "distance"]), is_header(["u", "v", "c1"]), is_header(["1", "x", "2"])
    (True, True, False)
    """
    return len(fields) >= 2 and not any(_INT_TEXT.fullmatch(f) for f in fields[:2])


def header_columns(fields: Sequence[str]) -> EdgeColumns:
    """The columns a header row declares (``[kind,]a,b,name1,...``); names may be empty (then ``c<i>``)."""
    has_kind = bool(fields) and fields[0].strip().lower() == KIND
    names = tuple(name.strip() for name in fields[(3 if has_kind else 2):])
    return EdgeColumns(has_kind, tuple(name or f"c{i + 1}" for i, name in enumerate(names)))


def header_row(names: Sequence[str], with_kind: bool = True) -> str:
    """The header row for cost columns ``names`` (``kind,a,b,<names>`` or ``a,b,<names>``)."""
    return ",".join([*([KIND] if with_kind else []), "a", "b", *names])


def format_row(a: int, b: int, costs: Sequence[float], kind: str | None = None) -> str:
    """One edge row; costs with six decimals (sub-millimetre for metres)."""
    if kind is not None and ("," in kind or not kind.strip()):
        raise ValueError(f"an edge kind must be a non-empty word without commas, got {kind!r}")
    values = [f"{float(c):.6f}" for c in costs]
    return ",".join([*([kind] if kind is not None else []), str(int(a)), str(int(b)), *values])


def write_edges_csv(
    path: str | Path, rows: Iterable[tuple[str | None, int, int, Sequence[float]]], names: Sequence[str]
) -> None:
    """Write ``(kind, a, b, costs)`` rows under a header naming the costs; ``kind`` None on every row omits it.

    Mixing rows with and without a kind is refused: a file has the column on every row or on none.

    Parameters
    ----------
    path : str or Path
        The file to write (replaced).
    rows : iterable of (str or None, int, int, sequence of float)
        Kind (or None), the two node ids and the edge's costs, one row per edge.
    names : sequence of str
        The cost columns' names, as many as each row has costs.

    Raises
    ------
    ValueError
        When some rows have a kind and others do not, or a kind is empty or holds a comma.

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "edges.csv"
    >>> write_edges_csv(path, [("odometry", 0, 1, [12.5]), ("loop", 1, 0, [0.8])], ["distance"])
    >>> print(path.read_text(), end="")
    kind,a,b,distance
    odometry,0,1,12.500000
    loop,1,0,0.800000
    >>> write_edges_csv(path, [("odometry", 0, 1, [1.0]), (None, 1, 2, [1.0])], ["distance"])
    Traceback (most recent call last):
    ValueError: either every edge row has a kind or none has
    """
    rows = list(rows)
    kinds = {kind is None for kind, *_ in rows}
    if len(kinds) > 1:
        raise ValueError("either every edge row has a kind or none has")
    with_kind = not rows or kinds == {False}
    lines = [header_row(names, with_kind)] + [format_row(a, b, costs, kind) for kind, a, b, costs in rows]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def read_edge_rows(path: str | Path) -> EdgeRows:
    """Read an edge file: rows ``[kind,]u,v,c1,...,ck``.

    The number of costs ``k`` is taken from the header row or the first data row; every row must have the
    same number of columns. If the first line is the benchmark header ``# n=<n> m=<m> k=<k>``, nodes
    ``1..n`` are declared (so isolated nodes exist) and ``m`` and ``k`` are checked against the rows. Files
    written by ``mopp slam --out`` (header ``kind,a,b,distance``) read as one cost named ``distance``.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = Path(folder) / "edges.csv"
    ...     write_edges_csv(path, [("odometry", 0, 1, [1.25]), ("loop", 1, 2, [0.5])], ["distance"])
    ...     rows = read_edge_rows(path)
    >>> rows.edges, rows.names
    ([(0, 1, [1.25]), (1, 2, [0.5])], ('distance',))
    >>> rows.costs.shape
    (2, 1)

    Raises:
        FileNotFoundError: ``path`` does not exist.
        EdgeFileError: anything else that makes the file unusable, in one line naming the file (and the
            line): not readable (a directory, no permission), not UTF-8 text, a malformed row (wrong
            column count, non-integer or out-of-range id, non-number or negative cost), or a header that
            disagrees with the rows.
    """
    path = Path(path)
    try:
        with path.open("rb") as handle:
            text = _bounded_text(path, handle)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise EdgeFileError(f"{path}: cannot read the edge file: {exc.strerror or exc}") from None
    return _parse_plain_rows(path, text) or _parse_rows(path, text.splitlines())


def _bounded_text(path: Path, handle) -> str:
    """The file as text, read a line at a time within :data:`MAX_LINE_BYTES` and :data:`MAX_FILE_BYTES`.

    Why not ``read_text``: ``--edges /dev/zero`` grew the tool to 8 GB in 6 s (issue 22); a line or a file
    past the limits now ends the read at once, whatever the file is (a device, a pipe, a sparse file).
    """
    lines: list[bytes] = []
    offset = 0
    while raw := handle.readline(MAX_LINE_BYTES + 1):
        if len(raw) > MAX_LINE_BYTES:
            raise EdgeFileError(f"{path}: a line at byte offset {offset} is longer than {MAX_LINE_BYTES} bytes "
                                "(is this an edge file?)")
        offset += len(raw)
        if offset > MAX_FILE_BYTES:
            raise EdgeFileError(f"{path}: larger than the {MAX_FILE_BYTES >> 20} MiB an edge file may have")
        lines.append(raw)
    data = b"".join(lines)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise EdgeFileError(f"{path}: not UTF-8 text (byte {data[exc.start]:#04x} at offset {exc.start})") from None


# The characters of a plain file: digits, signs, points, exponents, commas and newlines. Benchmark and planner
# files have nothing else; a file with anything else (spaces, a kind column, comments) is read line by line.
_NOT_PLAIN = re.compile(r"[^0-9.,eE+\-\n]")
_NOT_ID = re.compile(r"[^0-9\-]")


def _parse_plain_rows(path: Path, text: str) -> EdgeRows | None:
    """The same rows as :func:`_parse_rows` for a file of plain ``u,v,c1..ck`` rows, read in bulk; else None.

    Why: a road map has tens of thousands of rows, and reading them one by one in Python took longer than
    the search on them. numpy converts the fields (as ``int`` and ``float`` would); a file that does not
    pass every check here goes the careful way, which also words the errors.
    """
    header: tuple[int, int, int] | None = None
    body = text
    if body.startswith("#"):
        first, _, body = body.partition("\n")
        match = _BENCHMARK_HEADER.match(first.strip())
        if match is None:
            return None
        header = (int(match[1]), int(match[2]), int(match[3]))
    body = body.rstrip("\n")
    if not body or _NOT_PLAIN.search(body):
        return None
    lines = body.split("\n")
    commas = {line.count(",") for line in lines}
    if len(commas) != 1 or (k := commas.pop() - 1) < 1:
        return None  # ragged rows, blank lines, or no cost column
    width = k + 2
    fields = body.replace("\n", ",").split(",")
    id_fields = fields[0::width] + fields[1::width]
    if _NOT_ID.search("".join(id_fields)):
        return None
    try:
        ids = np.array(id_fields, dtype=np.int64).reshape(2, len(lines))
        costs = np.ascontiguousarray(np.array(fields, dtype=np.float64).reshape(len(lines), width)[:, 2:])
    except (OverflowError, ValueError):
        return None  # a malformed number, or an id beyond 64 bits
    if not (np.isfinite(costs).all() and (costs >= 0.0).all()):
        return None
    nodes: range | None = None
    if header is not None:
        n, m, hk = header
        if hk != k or m != len(lines) or ids.min() < 1 or ids.max() > n or n > MAX_DECLARED_NODES:
            return None
        nodes = range(1, n + 1)
    return EdgeRows(path, ids[0], ids[1], costs, tuple(f"c{i + 1}" for i in range(k)), nodes)


def _parse_rows(path: Path, lines: list[str]) -> EdgeRows:
    header: tuple[int, int, int] | None = None
    columns: EdgeColumns | None = None
    edges: list[tuple[int, int, list[float]]] = []
    k: int | None = None
    has_kind = False
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            match = _BENCHMARK_HEADER.match(line)
            if number == 1 and match:
                header = (int(match[1]), int(match[2]), int(match[3]))
            continue
        fields = [f.strip() for f in line.split(",")]
        where = f"{path}:{number}"
        if k is None and columns is None and is_header(fields):
            columns = header_columns(fields)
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
            u, v = parse_node_id(fields[ids_at]), parse_node_id(fields[ids_at + 1])
            cost = _row_costs(fields[ids_at + 2:])
        except ValueError as exc:
            raise EdgeFileError(f"{where}: {exc}: {_short(line)}") from None
        edges.append((u, v, cost))
    if k is None:
        if header is None:
            raise EdgeFileError(f"{path}: no edges and no '# n=.. m=.. k=..' header")
        k = header[2]
    nodes: range | None = None
    if header is not None:
        n, m, hk = header
        if n > MAX_DECLARED_NODES:
            raise EdgeFileError(f"{path}:1: the header declares {str(n)[:40]} nodes, more than {MAX_DECLARED_NODES}")
        if hk != k or m != len(edges):
            raise EdgeFileError(f"{path}:1: header says m={m} k={hk} but the file has {len(edges)} rows "
                                f"with k={k}")
        bad = next(((u, v) for u, v, _ in edges if not (1 <= u <= n and 1 <= v <= n)), None)
        if bad is not None:
            raise EdgeFileError(f"{path}: edge {bad} has a node outside 1..{n} declared by the header")
        nodes = range(1, n + 1)
    names = columns.names if columns is not None else tuple(f"c{i + 1}" for i in range(k))
    us = np.array([u for u, _, _ in edges], dtype=np.int64)
    vs = np.array([v for _, v, _ in edges], dtype=np.int64)
    costs = np.array([c for _, _, c in edges], dtype=np.float64).reshape(len(edges), k)
    return EdgeRows(path, us, vs, costs, names, nodes)


def _row_costs(fields: Sequence[str]) -> list[float]:
    """A row's cost fields as floats; ValueError unless each is a finite, non-negative number."""
    try:
        values = [float(c) for c in fields]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"row: costs must be a sequence of numbers, got {list(fields)!r}") from exc
    for c in values:
        if math.isnan(c) or math.isinf(c) or c < 0.0:
            raise ValueError(f"row: costs must be finite and non-negative, got {values}")
    return values


def _short(line: str, limit: int = 80) -> str:
    """A row quoted for an error message, cut to ``limit`` characters (a bad file can have huge lines)."""
    return repr(line if len(line) <= limit else line[:limit] + "...")
