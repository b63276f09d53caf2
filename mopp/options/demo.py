"""``mopp demo``'s command line, light to import (``mopp demo --help`` loads neither Zenoh nor the map)."""

from __future__ import annotations

import argparse

from mopp.options.vocabulary import add_plan_argument

DESCRIPTION = '``mopp demo``: the whole system, end to end, on the embedded synthetic town.'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="mopp-demo",
                        help="folder for the picture, JSON and logs (default %(default)s)")
    parser.add_argument("--source", metavar="PATH",
                        help="replay this camera source instead of the synthetic town: a KITTI sequence folder, an "
                             "EuRoC folder or a ROS 2 bag (its kind is detected)")
    parser.add_argument("--left-topic", help="with a bag: its left image topic (default: found)")
    parser.add_argument("--right-topic", help="with a bag: its right image topic")
    parser.add_argument("--kitti", metavar="ROOT",
                        help="replay this KITTI-layout dataset instead of the synthetic town")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--frames", type=int, help="synthetic town: number of frames (default: the built-in route)")
    parser.add_argument("--seed", type=int, default=7, help="synthetic town seed (default %(default)s)")
    parser.add_argument("--rate", type=float, default=None,
                        help="replay speed, 1 = camera rate (default; with --vehicles: mopp/fleet_demo.py FLEET_RATE)")
    parser.add_argument("--vehicles", type=int, default=None,
                        help="a fleet: N overlapping drives through the town at once, merged by the fleet service "
                             "into one map (docs/fleet.md)")
    parser.add_argument("--overlap", type=int, default=30, help="with --vehicles: frames each drive shares with "
                        "the next (default %(default)s)")
    parser.add_argument("--poses", help="synthetic town around this KITTI poses file instead of the built-in route")
    add_plan_argument(parser, help="plan between these keyframes, e.g. 3:17 (default: chosen automatically)",
                      start_type=int)
    parser.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds")
    parser.add_argument("--web", action="store_true",
                        help="serve the live web page (mopp web) during the drive, its URL printed first, and keep "
                             "it and the services open afterwards until Ctrl-C")
    parser.add_argument("--web-port", type=int, default=None,
                        help="port of the page (default 8321, or the next free one when it is taken)")
    parser.add_argument("--record", metavar="FILE.mcap",
                        help="record the run (camera, poses, map, the plan) into an MCAP file (needs '.[foxglove]')")
    parser.add_argument("--classes", default="car,truck",
                        help="COCO classes the detector counts, each a planner objective (default %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp demo", description=DESCRIPTION)
    add_arguments(parser)
    return parser
