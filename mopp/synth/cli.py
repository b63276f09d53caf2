"""``mopp synth``: render the synthetic town as a KITTI odometry sequence (reused when already rendered)."""

from __future__ import annotations

import argparse
import sys

from mopp.synth.route import ROUTES, RouteError
from mopp.synth.town import TownError
from mopp.synth.writer import SynthError, SynthParams, render_sequence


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
        choices=sorted(ROUTES),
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
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 on success, 2 on bad arguments or an unusable poses file."""
    args = build_parser().parse_args(argv)
    params = SynthParams(
        sequence=args.sequence,
        seed=args.seed,
        frames=args.frames,
        poses=args.poses,
        every=args.every,
        vehicles=args.vehicles,
        route=args.route,
    )
    try:
        result = render_sequence(
            args.out, params, force=args.force, workers=args.workers, progress=not args.quiet
        )
    except (SynthError, RouteError, TownError) as exc:
        print(f"mopp synth: {exc}", file=sys.stderr)
        return 2
    if result.reused:
        print(
            f"reused {result.frames} frames in {result.sequence_dir} (matching manifest; --force re-renders)"
        )
    else:
        print(f"rendered {result.frames} frames to {result.sequence_dir} in {result.seconds:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
