"""``mopp slam-offline``'s command line, light to import (its ``--help`` loads neither numpy nor OpenCV)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mopp.options.vocabulary import add_no_progress_argument
from services.slam.options import add_tracker_argument
from shared.sources.options import add_source_arguments


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp slam-offline", description="Offline stereo SLAM on a recorded "
                                     "source (KITTI, EuRoC, ROS 2 bag), no bus (also 'mopp slam --kitti ...').")
    add_source_arguments(parser)
    parser.add_argument("--kitti", type=Path, help="KITTI odometry root (holds sequences/); with --sequence")
    parser.add_argument("--sequence", default="00", help="sequence number with --kitti, e.g. 06")
    parser.add_argument("--out", required=True, type=Path, help="output folder (created if missing)")
    parser.add_argument("--start", type=int, default=None, help="first frame (default 0)")
    parser.add_argument("--end", type=int, default=None, help="frame to stop before (exclusive; default all)")
    parser.add_argument(
        "--no-loop-closing", action="store_true", help="run the front end only (no back-end process)"
    )
    add_no_progress_argument(parser)
    add_tracker_argument(parser)
    parser.add_argument(
        "--backend-timeout", type=float, default=120.0, help="seconds for the final optimisation"
    )
    parser.add_argument("--format", default="kitti", metavar="tum|kitti",
                        help="also write trajectory.<fmt> and keyframes.<fmt> for evo; comma-separated "
                             "for both (default %(default)s)")
    return parser
