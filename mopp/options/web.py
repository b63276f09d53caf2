"""``mopp web``'s command line, light to import (``mopp web --help`` loads neither aiohttp nor Zenoh)."""

from __future__ import annotations

import argparse

from mopp.options.ros2 import add_ros2_arguments
from mopp.options.vocabulary import add_namespace_argument
from mopp.web.port import DEFAULT_PORT
from shared.config import add_bus_arguments

DESCRIPTION = '``mopp web``: the map as it grows, the live services, and Pareto plans from two clicks, in a browser.'


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp web", description=DESCRIPTION)
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    parser.add_argument("--port", type=int, default=None,
                        help=f"TCP port (default {DEFAULT_PORT}, or the next free one when it is taken; 0 = any)")
    parser.add_argument("--poll", type=float, default=1.0, help="seconds between map/status refreshes")
    add_bus_arguments(parser)
    add_namespace_argument(parser)
    add_ros2_arguments(parser)
    return parser
