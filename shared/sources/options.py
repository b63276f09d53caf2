"""``--source PATH`` and a bag's topics: the camera-source options, light to import (a command's ``--help``
shows them without loading OpenCV or numpy; the readers are in shared/sources/detect.py)."""

from __future__ import annotations

import argparse
import os

__all__ = ["add_source_arguments"]


def add_source_arguments(parser: argparse.ArgumentParser, env: str | None = None) -> None:
    """``--source PATH`` (kind detected) and a bag's ``--left-topic/--right-topic``; ``env`` names the
    environment variable prefix of a service's configuration (``MOPP_REPLAY_`` -> ``MOPP_REPLAY_SOURCE``)."""
    parser.add_argument("--source", default=os.environ.get(env + "SOURCE") if env else None, metavar="PATH",
                        help="a KITTI sequence folder (ROOT/sequences/NN), an EuRoC folder (mav0/ or its parent) "
                             "or a ROS 2 bag folder; its kind is detected" + (f" (env {env}SOURCE)" if env else ""))
    parser.add_argument("--left-topic", help="a bag's left image topic (default: found when the bag has one pair)")
    parser.add_argument("--right-topic", help="a bag's right image topic")
