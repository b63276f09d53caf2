"""``mopp export``'s command line, light to import (``mopp export --help`` loads neither numpy nor Zenoh)."""

from __future__ import annotations

import argparse

from mopp.options.vocabulary import add_namespace_argument, add_plan_file_argument
from shared.config import add_bus_arguments


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp export", description="The map and plans as GeoJSON or GraphML.")
    parser.add_argument("format", choices=("geojson", "graphml"))
    parser.add_argument("--out", required=True, help="output file")
    parser.add_argument("--graph", help="graph JSON file (default: ask the planner's mopp/graph)")
    add_plan_file_argument(parser, help="geojson: write this plan (mopp plan --json; '-' = stdin) instead of the map")
    parser.add_argument("--datum", help="geojson: LAT,LON[,HEADING[,HEIGHT]] of the first camera (degrees; "
                                        "heading clockwise from north); default: the map's georeference "
                                        "from GNSS fixes")
    parser.add_argument("--timeout", type=float, default=10.0)
    add_bus_arguments(parser)
    add_namespace_argument(parser)
    return parser
