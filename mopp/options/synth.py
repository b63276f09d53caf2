"""``mopp synth``'s command line, light to import (``mopp synth --help`` loads neither numpy nor OpenCV)."""

from __future__ import annotations

import argparse

from mopp.options.vocabulary import add_no_progress_argument

ROUTE_NAMES = ("default", "long", "short")  # mopp/synth/route.py's ROUTES (a test checks they agree)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mopp synth",
        description="Render the built-in synthetic town (or a town around a KITTI drive) as a KITTI odometry "
        "sequence: grey stereo PNGs, calib.txt, times.txt, poses, vehicles.json, manifest.json.",
    )
    parser.add_argument("--out", required=True, help="output root (gets sequences/NN/ and poses/NN.txt)")
    parser.add_argument("--sequence", default="00", help="two-digit sequence name (default 00)")
    parser.add_argument("--seed", type=int, default=0, help="town seed (default 0)")
    parser.add_argument("--frames", type=int, default=None, help="keep at most N frames")
    parser.add_argument(
        "--route",
        default="default",
        choices=ROUTE_NAMES,
        help="built-in drive: default (around two blocks, ~385 frames), short (once round one block and "
        "~40 m on past the start, ~190 frames, for tests) or long (the default drive, then round the second "
        "block and back, ~640 frames: over a minute of camera)",
    )
    parser.add_argument(
        "--poses", default=None, help="follow this KITTI poses file instead of a built-in route"
    )
    parser.add_argument("--every", type=int, default=1, help="use every K-th pose (default 1)")
    parser.add_argument(
        "--vehicles", type=int, default=None, help="number of parked vehicles (default: by kerb length)"
    )
    parser.add_argument("--force", action="store_true", help="re-render even if a matching output exists")
    parser.add_argument("--workers", type=int, default=2, help="rendering processes (default 2)")
    add_no_progress_argument(parser)
    parser.add_argument("--camera", default=None, metavar="FX,BASELINE,WxH",
                        help="the stereo rig: focal length (px), baseline (m) and image size, principal point "
                             "at the centre, e.g. 436,0.11,752x480 (default: a KITTI-like rig)")
    return parser
