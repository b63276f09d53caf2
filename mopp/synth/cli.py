"""``mopp synth``: render the synthetic town as a KITTI odometry sequence (reused when already rendered)."""

from __future__ import annotations

import math
import sys

from mopp.options.synth import build_parser
from mopp.synth.render import stereo_rig
from mopp.synth.route import RouteError
from mopp.synth.town import TownError
from mopp.synth.writer import SynthError, SynthParams, render_sequence
from shared.camera import StereoCamera


def parse_camera(text: str) -> StereoCamera:
    """``FX,BASELINE,WIDTHxHEIGHT`` -> a centred stereo rig; SynthError with one line when malformed.

    >>> parse_camera("436,0.11,752x480").width
    752
    """
    try:
        fx, baseline, size = (part.strip() for part in text.split(","))
        width, height = (int(v) for v in size.lower().split("x"))
        camera = stereo_rig(float(fx), float(baseline), width, height)
    except ValueError as exc:
        detail = f" ({exc})" if "must be" in str(exc) else ""
        raise SynthError(f"--camera must be FX,BASELINE,WIDTHxHEIGHT, e.g. 436,0.11,752x480, got {text[:60]!r}"
                         f"{detail}") from None
    if not (math.isfinite(camera.fx) and math.isfinite(camera.baseline)) or not 16 <= width <= 8192 \
            or not 16 <= height <= 8192:
        raise SynthError("--camera needs a finite focal length and baseline and a size of 16-8192 px, "
                         f"got {text[:60]!r}")
    return camera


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
        camera = parse_camera(args.camera) if args.camera else None
        result = render_sequence(
            args.out, params, force=args.force, workers=args.workers, progress=not args.no_progress, camera=camera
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
