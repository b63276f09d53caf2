"""``mopp plan``'s command line, light to import."""

from __future__ import annotations

import argparse

from mopp.options.vocabulary import DEFAULT_ROUTES, add_all_routes_argument, add_namespace_argument, add_plan_argument
from shared.config import add_bus_arguments


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp plan", description="Ask the planner for the Pareto set.")
    add_bus_arguments(parser)
    add_namespace_argument(parser)
    add_plan_argument(parser, help="start and goal keyframe ids, e.g. 3:17 (or X,Z:X,Z with --xy, LAT,LON:LAT,LON "
                                   "with --latlon)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--xy", action="store_true",
                       help="start/goal are positions; use the nearest keyframes")
    where.add_argument("--latlon", action="store_true",
                       help="start/goal are WGS84 latitude,longitude (a map georeferenced from GNSS fixes); "
                            "use the nearest keyframes")
    parser.add_argument("--objectives", help="comma-separated subset and order, e.g. distance,car")
    parser.add_argument("--max-paths", type=int)
    parser.add_argument("--layer", choices=("places", "keyframes"), default="places",
                        help="plan on the place graph (default) or on the keyframe log of passes")
    parser.add_argument("--thin", type=int, metavar="N",
                        help="ask the planner for at most N clearly different routes instead of the complete set")
    add_all_routes_argument(parser, help=f"table of every Pareto path (default: at most {DEFAULT_ROUTES} clearly "
                                         "different routes)")
    parser.add_argument("--json", action="store_true", help="print the planner's JSON reply (the complete set)")
    parser.add_argument("--plot", metavar="FILE.png", help="also draw the map and the paths")
    parser.add_argument("--timeout", type=float, default=10.0)
    return parser
