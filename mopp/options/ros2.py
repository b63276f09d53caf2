"""``mopp ros2``'s command line and the ``--ros2`` options of other commands, light to import."""

from __future__ import annotations

import argparse

from mopp.options.vocabulary import add_namespace_argument
from shared.config import add_bus_arguments


def add_ros2_arguments(parser: argparse.ArgumentParser) -> None:
    """``--ros2`` for another command (mopp web, mopp foxglove): also publish the plans it answers."""
    group = parser.add_argument_group("ROS 2 (off by default)")
    group.add_argument("--ros2", action="store_true",
                       help="also publish each plan answered here, and the map, as ROS 2 topics over rmw_zenoh")
    group.add_argument("--ros2-domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    group.add_argument("--ros2-prefix", default="mopp", help="topic prefix (default %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp ros2", description="Plans and the map as ROS 2 topics (rmw_zenoh).")
    parser.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    parser.add_argument("--prefix", default="mopp", help="topic prefix (default %(default)s: /mopp/map, ...)")
    parser.add_argument("--node", default="mopp_bridge", help="ROS 2 node name (default %(default)s)")
    parser.add_argument("--node-namespace", default="/", help="ROS 2 node namespace (default /)")
    parser.add_argument("--path-topics", type=int, default=8, help="publish at most this many paths per plan")
    parser.add_argument("--map-every", type=float, default=5.0, help="resend the map every N seconds")
    parser.add_argument("--poll", type=float, default=1.0, help="seconds between map refreshes")
    parser.add_argument("--plan", action="append", metavar="START:GOAL",
                        help="a standing plan, asked again on every map change (repeatable); one whose keyframes "
                             "do not exist yet waits quietly")
    parser.add_argument("--sim-time", action="store_true",
                        help="also publish the data's time on /clock (for nodes run with use_sim_time:=true)")
    parser.add_argument("--camera", action="store_true",
                        help="also publish the left image (sensor_msgs/Image, mono8) and its CameraInfo")
    parser.add_argument("--image-every", type=int, default=1, help="with --camera: every N-th frame (default 1)")
    add_bus_arguments(parser)
    add_namespace_argument(parser)
    return parser
