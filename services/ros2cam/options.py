"""The live ROS 2 camera's command line, light to import: ``mopp ros2cam --help`` builds it without Zenoh."""

from __future__ import annotations

import argparse

from shared.service_options import service_parser

NAME = "ros2cam"
DESCRIPTION = "A live ROS 2 stereo camera (rmw_zenoh) as MOPP's camera source."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--left-topic", default="/stereo/left/image_raw", help="left image topic (%(default)s)")
    parser.add_argument("--right-topic", default="/stereo/right/image_raw", help="right image topic (%(default)s)")
    parser.add_argument("--left-info", help="left camera_info topic (default: camera_info beside the image topic)")
    parser.add_argument("--right-info", help="right camera_info topic (default: beside the image topic)")
    parser.add_argument("--compressed", action="store_true", help="the image topics are sensor_msgs/CompressedImage")
    parser.add_argument("--gnss-topic", help="a sensor_msgs/NavSatFix topic, published as GNSS fixes (default none)")
    parser.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    parser.add_argument("--node", default="mopp_camera", help="ROS 2 node name (default %(default)s)")
    parser.add_argument("--node-namespace", default="/", help="ROS 2 node namespace (default /)")
    parser.add_argument("--sequence", default="ros2", help="the sequence name on MOPP's bus (default %(default)s)")
    parser.add_argument("--frames", type=int, default=0, help="end the sequence after N pairs (0: never)")
    parser.add_argument("--idle-end", type=float, default=0.0,
                        help="end the sequence after S seconds without a pair, once one came (0: never)")
    parser.add_argument("--wait-for", default="", help="services that must be alive first (default none)")
    parser.add_argument("--wait-timeout", type=float, default=120.0)
    parser.add_argument("--finish-timeout", type=float, default=300.0,
                        help="seconds to keep answering mopp/camera/end until SLAM and the detector have finished")


def parser() -> argparse.ArgumentParser:
    """``mopp ros2cam``'s whole command line (the bus and runtime flags included)."""
    return service_parser(NAME, add_arguments, DESCRIPTION)
