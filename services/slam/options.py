"""The SLAM service's command line, light to import: ``mopp slam --help`` builds it without OpenCV or gtsam."""

from __future__ import annotations

import argparse

from shared.service_options import add_state_argument, service_parser

NAME = "slam"
DESCRIPTION = "Stereo visual SLAM service."
# offline SLAM is a tool (mopp/slam_offline.py); ``mopp slam --kitti ...`` is routed there by the dispatcher
OFFLINE = "offline SLAM over a dataset, no bus: 'mopp slam-offline --help' (also 'mopp slam --kitti ...')"
# after a restart, frames that may fail to relocalise before a new chain starts (ResumeConfig's default)
DEFAULT_MAX_FAILED_FRAMES = 10
# the tracker presets of services/slam/tracking.py (TrackerConfig.preset), named here so --help needs no cv2
TRACKER_PRESETS = ("fast", "accurate")


def add_tracker_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tracker", choices=TRACKER_PRESETS, default="fast",
                        help="fast (default: keeps 10 Hz on two cores) or accurate (affine KLT and far-point "
                             "refinement: about half the rotation error on real highway images, about 2x the "
                             "front end's time; docs/slam.md)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-loop-closing", action="store_true", help="run the front end only")
    parser.add_argument("--resume-max-failed-frames", type=int, default=DEFAULT_MAX_FAILED_FRAMES,
                        help="after a restart, frames that may fail to relocalise before a new chain starts "
                             "(the map is then split; default %(default)s)")
    add_tracker_argument(parser)
    add_state_argument(parser)


def parser() -> argparse.ArgumentParser:
    """``mopp slam``'s whole command line (the bus and runtime flags included)."""
    return service_parser(NAME, add_arguments, DESCRIPTION, epilog=OFFLINE)
