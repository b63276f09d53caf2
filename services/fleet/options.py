"""The fleet service's command line, light to import: ``mopp fleet --help`` builds it without gtsam or Zenoh."""

from __future__ import annotations

import argparse

from shared.keys import vehicle_namespace
from shared.service_options import service_parser

NAME = "fleet"
DESCRIPTION = "Fleet map service: merges the vehicles' maps into mopp/fleet (docs/fleet.md)."


def vehicles_argument(text: str) -> list[str]:
    """``--vehicles car1,car2``: valid vehicle names (one clear argparse line otherwise)."""
    names = [n for n in text.split(",") if n]
    for name in names:
        try:
            vehicle_namespace(name)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicles", type=vehicles_argument, default=[],
                        help="vehicles to listen to from the start, labelled a, b, ... in this order "
                             "(comma-separated; others are found by their SLAM's liveliness)")
    parser.add_argument("--merge-interval", type=float, default=1.0,
                        help="seconds between merges while anything changes (default %(default)s)")
    parser.add_argument("--check-interval", type=float, default=5.0,
                        help="seconds between checks of each vehicle's SLAM and detector digests, catching up when "
                             "the fleet's copy stays behind (a link back without any event, docs/mesh.md; 0: off; "
                             "default %(default)s)")


def parser() -> argparse.ArgumentParser:
    """``mopp fleet``'s whole command line (the bus and runtime flags included)."""
    return service_parser(NAME, add_arguments, DESCRIPTION)
