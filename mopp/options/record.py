"""``mopp record``'s command line, light to import."""

from __future__ import annotations

import argparse

from mopp.options.foxglove import add_bridge_arguments


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp record", description="Record the MOPP bus into an MCAP file.")
    parser.add_argument("--out", help="Foxglove MCAP file to write (replaced if it exists)")
    parser.add_argument("--ros2", metavar="DIR",
                        help="rosbag2 directory to write (MCAP storage, ROS 2 CDR; must not exist yet)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--until-end", action="store_true",
                        help="stop once the replay's end of sequence arrived and the map is stable for --settle s")
    parser.add_argument("--settle", type=float, default=5.0)
    add_bridge_arguments(parser)
    return parser
