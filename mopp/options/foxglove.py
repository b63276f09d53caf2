"""``mopp foxglove``'s command line and the bridge options ``mopp record`` shares, light to import."""

from __future__ import annotations

import argparse

from mopp.options.ros2 import add_ros2_arguments
from mopp.options.vocabulary import add_namespace_argument
from shared.config import add_bus_arguments


def add_bridge_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--image-every", type=int, default=1, help="send every N-th camera frame (default 1)")
    parser.add_argument("--jpeg-quality", type=int, default=80)
    parser.add_argument("--plan", action="append", metavar="START:GOAL",
                        help="a standing plan, asked again whenever the map changes (repeatable)")
    parser.add_argument("--poll", type=float, default=1.0, help="seconds between map refreshes")
    add_bus_arguments(parser)
    add_namespace_argument(parser)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp foxglove", description="Foxglove WebSocket bridge of the MOPP bus.")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    parser.add_argument("--port", type=int, default=8765, help="Foxglove WebSocket port (default %(default)s)")
    parser.add_argument("--record", metavar="FILE.mcap", help="also write everything into this MCAP file")
    add_bridge_arguments(parser)
    add_ros2_arguments(parser)
    return parser
