"""``mopp pareto``: the complete Pareto set between two nodes of an edge file, offline (no bus).

Usage::

    mopp pareto --edges FILE --plan S:G [--objectives 1,3 | c1,c3] [--directed]
                [--all-paths] [--max-paths N] [--backend auto|compiled|python] [--json]

``FILE`` holds rows ``[kind,]u,v,c1,...,ck`` with an optional header row naming the columns: the
``edges.csv`` format of :mod:`shared.edgefile`, which ``mopp slam --out`` writes (``#`` lines are
comments). Output is a table, or with ``--json`` one object
``{"paths": [{"nodes": [...], "cost": [...]}, ...], "complete": bool, "reason": str|null, "elapsed_s": s}``.
Exit status: 0 on success (an unreachable goal included), 2 on bad input (missing file, malformed row,
unknown node, bad option).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from mopp.options.pareto import build_parser
from mopp.options.vocabulary import plan_ends
from services.planner.search.result import ParetoResult, UnknownNodeError

__all__ = ["main", "parse_objectives"]

_MAX_SHOWN_NODES = 12  # the table abbreviates longer paths; --json always has them whole


class UsageError(ValueError):
    """A command-line value that cannot be used (reported on stderr with exit status 2)."""


def parse_objectives(text: str, num_objectives: int, names: Sequence[str] = ()) -> list[int]:
    """Turn ``"1,3"``, ``"c1,c3"`` (1-based) or column names from the file's header into 0-based indices.

    >>> parse_objectives("c3,1", 3), parse_objectives("distance", 1, ["distance"])
    ([2, 0], [0])

    Raises:
        UsageError: an empty item, an unknown name, or an index outside ``1..num_objectives``.
    """
    indices = []
    for item in (part.strip() for part in text.split(",")):
        if item in names:
            indices.append(list(names).index(item))
            continue
        number = item[1:] if item.lower().startswith("c") else item
        if not (number.isascii() and number.isdigit()):
            raise UsageError(f"--objectives: {item!r} is neither an index (1..{num_objectives}) nor a name "
                             f"c1..c{num_objectives}")
        index = int(number)
        if not 1 <= index <= num_objectives:
            raise UsageError(f"--objectives: {item!r} is out of range; the file has {num_objectives} "
                             f"objectives (c1..c{num_objectives})")
        indices.append(index - 1)
    if len(set(indices)) != len(indices):
        raise UsageError(f"--objectives: {text!r} names an objective twice")
    return indices


def main(argv: list[str]) -> int:
    """Run ``mopp pareto`` with ``argv`` (the arguments after ``pareto``); returns the exit status."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        args.start, args.goal = plan_ends(parser, args)
    except SystemExit as exc:  # argparse has printed the usage message already
        return int(exc.code or 0)
    try:
        if args.max_paths is not None and args.max_paths < 1:
            raise UsageError(f"--max-paths must be >= 1, got {args.max_paths}")
        answer = _without_numpy(args) if args.backend == "auto" and not args.all_paths else None
        if answer is None:
            answer = _with_numpy(args)
        result, names, description = answer
    except FileNotFoundError:
        return _fail(f"edge file not found: {args.edges}")
    except (UnknownNodeError, UsageError) as exc:
        return _fail(str(exc))
    except ValueError as exc:
        if _edge_file_error(exc):
            return _fail(str(exc))
        raise
    if args.json:
        print(json.dumps(_as_json(result)))
    else:
        print(_table(result, names, description))
    return 0


def _edge_file_error(exc: ValueError) -> bool:
    """Whether ``exc`` is the edge-file reader's error. Only the numpy path raises one, and it has imported
    shared.edgefile then; the numpy-free path must not import it (numpy) just to name the class."""
    edgefile = sys.modules.get("shared.edgefile")
    return edgefile is not None and isinstance(exc, edgefile.EdgeFileError)


def _without_numpy(args: argparse.Namespace) -> tuple[ParetoResult, list[str], str] | None:
    """The search on a plain edge file by the C kernel (services/planner/search/native.py), or None when that
    path cannot answer it exactly (then :func:`_with_numpy` does, and words any error)."""
    from services.planner.search import native

    lib = native.kernel()
    edges = native.read_plain(args.edges) if lib is not None else None
    if lib is None or edges is None:
        return None
    names = list(edges.names)
    if args.objectives:
        chosen = parse_objectives(args.objectives, edges.k, names)
        edges, names = native.choose_columns(edges, chosen), [names[i] for i in chosen]
    result = native.search_plain(lib, edges, args.start, args.goal, directed=args.directed, max_paths=args.max_paths)
    return None if result is None else (result, names, edges.describe(args.directed))


def _with_numpy(args: argparse.Namespace) -> tuple[ParetoResult, list[str], str]:
    from services.planner.search.costgraph import read_edge_file
    from services.planner.search.pareto import pareto_paths

    edge_file = read_edge_file(args.edges, directed=args.directed)
    graph, names = edge_file.graph, list(edge_file.names)
    if args.objectives:
        chosen = parse_objectives(args.objectives, graph.num_objectives, names)
        graph = graph.objectives_subset(chosen)
        names = [names[i] for i in chosen]
    result = pareto_paths(graph, args.start, args.goal, backend=args.backend, all_paths=args.all_paths,
                          max_paths=args.max_paths)
    return result, names, repr(graph)


def _fail(message: str) -> int:
    print(f"mopp pareto: error: {message}", file=sys.stderr)
    return 2


def _as_json(result: ParetoResult) -> dict[str, object]:
    return {
        "paths": [{"nodes": p.nodes, "cost": [_number(c) for c in p.cost]} for p in result.paths],
        "complete": result.complete,
        "reason": result.reason,
        "elapsed_s": result.elapsed_s,
    }


def _number(value: float) -> float | int:
    """Integral costs print as integers (the benchmark files are integers)."""
    return int(value) if float(value).is_integer() else value


def _table(result: ParetoResult, names: Sequence[str], description: str) -> str:
    header = ["#", *names, "hops", "path"]
    rows = []
    for number, path in enumerate(result.paths, start=1):
        nodes = path.nodes
        shown = nodes if len(nodes) <= _MAX_SHOWN_NODES else [*nodes[:5], "...", *nodes[-5:]]
        costs = [str(_number(c)) for c in path.cost]
        rows.append([str(number), *costs, str(len(nodes) - 1), " ".join(str(x) for x in shown)])
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(cell.rjust(w) if i < len(header) - 1 else cell
                       for i, (cell, w) in enumerate(zip(row, widths, strict=True)))
             for row in [header, *rows]]
    status = "complete" if result.complete else "INCOMPLETE"
    summary = (f"{len(result.paths)} Pareto-optimal path(s), {status}"
               f"{f' ({result.reason})' if result.reason else ''}; {result.labels_expanded} labels expanded "
               f"in {result.elapsed_s * 1000:.1f} ms [{result.backend}] on {description}")
    return "\n".join([*lines, summary])
