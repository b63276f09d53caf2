"""``mopp pareto``'s command line, light to import (``mopp pareto --help`` loads no numpy)."""

from __future__ import annotations

import argparse

from mopp.options.vocabulary import add_plan_argument
from shared.node_id import parse_node_id

BACKENDS = ("auto", "compiled", "python")  # services/planner/search/pareto.py checks it is its list
DESCRIPTION = "``mopp pareto``: the complete Pareto set between two nodes of an edge file, offline (no bus)."


def node_id(text: str) -> int:
    """A node id of the edge file (shared/edgefile.py's rule), as argparse wants it."""
    try:
        return parse_node_id(text.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp pareto", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--edges", required=True, help="edge file: rows [kind,]u,v,c1,...,ck (as mopp slam "
                                                       "--out writes)")
    add_plan_argument(parser, help="start and goal node ids, e.g. 1:1600", start_type=node_id)
    parser.add_argument("--objectives", help="objectives to use, in order: 1-based indices or names, "
                                             "e.g. 1,3 or c1,c3 (default: all)")
    parser.add_argument("--directed", action="store_true", help="an edge u,v allows u -> v only")
    parser.add_argument("--all-paths", action="store_true",
                        help="list every loopless path with an efficient cost, not one per cost vector")
    parser.add_argument("--max-paths", type=int, help="print at most N paths (the answer is then marked "
                                                      "incomplete if more exist)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="search implementation; auto (default): on a plain file the numpy-free C kernel "
                             "(built on first use; MOPP_NATIVE=0 turns it off), else the compiled kernels")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    return parser
