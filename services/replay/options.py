"""The replay's command line, light to import: ``mopp replay --help`` builds it without OpenCV or Zenoh."""

from __future__ import annotations

import argparse
import math
import os

from shared.service_options import service_parser
from shared.sources.options import add_source_arguments

NAME = "replay"
DESCRIPTION = "Publish a recorded stereo source (KITTI, EuRoC, ROS 2 bag) on the bus, paced like the camera."
ENV = "MOPP_REPLAY_"  # MOPP_REPLAY_SOURCE, _KITTI, _SEQUENCE, _RATE, _START, _END: the dataset as configuration


# --rate's range besides 0 (as fast as possible): 1e-300 was accepted and would have spaced two frames 1e299 s apart.
MIN_RATE, MAX_RATE = 0.001, 1000.0
MAX_QUEUED = 16  # --max-queued: a limit at or above a consumer's inbox (the detector's holds 20) would never hold


def replay_rate(text: str) -> float:
    """``--rate``: 0 (as fast as possible) or a number of times real time in [MIN_RATE, MAX_RATE]."""
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text[:40]!r}") from None
    if not math.isfinite(rate) or rate < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (0 = as fast as possible), got {text[:40]!r}")
    if rate != 0 and not MIN_RATE <= rate <= MAX_RATE:
        raise argparse.ArgumentTypeError(f"must be 0 (as fast as possible) or {MIN_RATE:g}..{MAX_RATE:g} times real "
                                         f"time, got {text[:40]!r}")
    return rate


def queue_limit(text: str) -> int:
    """``--max-queued``: 0 (off) or a number of queued frames, below the smallest consumer inbox (20).

    >>> queue_limit("4"), queue_limit("0")
    (4, 0)
    >>> queue_limit("99")
    Traceback (most recent call last):
    argparse.ArgumentTypeError: must be 0 (off) or 1..16 frames, got '99'
    """
    try:
        limit = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text[:40]!r}") from None
    if not 0 <= limit <= MAX_QUEUED:
        raise argparse.ArgumentTypeError(f"must be 0 (off) or 1..{MAX_QUEUED} frames, got {text[:40]!r}")
    return limit


def _env(name: str, default: str | None = None) -> str | None:
    return os.environ.get(ENV + name, default)


def _env_int(name: str) -> int | None:
    value = _env(name)
    return int(value) if value not in (None, "") else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser, ENV)
    parser.add_argument("--kitti", default=_env("KITTI"), metavar="ROOT",
                        help=f"KITTI odometry root (ROOT/sequences/NN; env {ENV}KITTI)")
    parser.add_argument("--sequence", default=_env("SEQUENCE", "00"),
                        help=f"sequence number (default %(default)s; env {ENV}SEQUENCE)")
    parser.add_argument("--start", type=int, default=_env_int("START"), help="first frame (default 0)")
    parser.add_argument("--end", type=int, default=_env_int("END"),
                        help="frame after the last one (exclusive; default: all)")
    parser.add_argument("--rate", type=replay_rate, default=_env("RATE", "1.0"),
                        help=f"1 = real time (default), 2 = twice as fast, 0 = as fast as possible (env {ENV}RATE)")
    parser.add_argument("--wait-for", default="slam,detector",
                        help="services that must be alive before frames go out ('' = none; default %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=120.0)
    parser.add_argument("--max-queued", type=queue_limit, default=0, metavar="N",
                        help="hold each frame back while SLAM or the detector (of --wait-for) has N or more frames "
                             "waiting: a loaded machine slows the replay instead of making them drop frames "
                             "(tests, benchmarks; 0 = never wait, like a camera: default)")
    parser.add_argument("--no-verify", action="store_true", help="skip decoding every image before the replay")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--keep-serving", action="store_true",
                        help="after the last frame keep answering the calibration until stopped (mopp up)")
    parser.add_argument("--finish-timeout", type=float, default=300.0,
                        help="seconds to keep answering mopp/camera/end until SLAM and the detector have finished "
                             "(default %(default)s)")
    parser.add_argument("--router-timeout", type=float, default=5.0,
                        help="seconds to wait for the router before giving up (-1: forever; default %(default)s)")




def parser() -> argparse.ArgumentParser:
    """``mopp replay``'s whole command line (the bus and runtime flags included)."""
    return service_parser(NAME, add_arguments, DESCRIPTION)
