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

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "KIND",
    "MAX_DECLARED_NODES",
    "MAX_FILE_BYTES",
    "MAX_LINE_BYTES",
    "EdgeColumns",
    "format_row",
    "header_columns",
    "header_row",
    "is_header",
    "parse_node_id",
    "write_edges_csv",
]

KIND = "kind"
# Reading limits (issue 22: ``--edges /dev/zero`` grew to 8 GB): the file is streamed line by line, and refused
# past these. 1 GiB holds about 20 million rows, more than a continent's road network at one row per road edge;
# a row of 64 KiB holds thousands of costs.
MAX_FILE_BYTES = 1 << 30
MAX_LINE_BYTES = 64 * 1024
MAX_DECLARED_NODES = 100_000_000  # the ``# n=`` header declares nodes 1..n, each of which is allocated
_INT_TEXT = re.compile(r"-?[0-9]+")  # ASCII digits only: int() would also take "1_0" or "٣"
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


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


def parse_node_id(text: str) -> int:
    """A node id field as an int; ValueError (with the reason) for anything but a 64-bit ASCII integer.

    >>> parse_node_id("42")
    42
    >>> parse_node_id("12345678901234567890")
    Traceback (most recent call last):
    ValueError: node id 12345678901234567890 does not fit in a signed 64-bit integer
    """
    if _INT_TEXT.fullmatch(text) is None:
        raise ValueError(f"node ids must be integers (ASCII digits), got {text[:40]!r}")
    value = int(text)
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise ValueError(f"node id {text[:40]} does not fit in a signed 64-bit integer")
    return value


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
    """
    rows = list(rows)
    kinds = {kind is None for kind, *_ in rows}
    if len(kinds) > 1:
        raise ValueError("either every edge row has a kind or none has")
    with_kind = not rows or kinds == {False}
    lines = [header_row(names, with_kind)] + [format_row(a, b, costs, kind) for kind, a, b, costs in rows]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
