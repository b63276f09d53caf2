"""``mopp replay``: publish a recorded stereo source on the bus, paced like the camera.

The source is a KITTI sequence folder, an EuRoC folder or a ROS 2 bag (``--source PATH``, its kind
detected: shared/sources/detect.py), or ``--kitti ROOT --sequence NN``; the bus protocol is the one of
every camera source (shared/camera_source.py, docs/sources.md). A service like the others
(shared/runtime.py): liveliness, ``mopp/stats/replay``, ``--log-level``, and supervisable by
``mopp up --services ...,replay`` with its dataset as configuration (flags, or the ``MOPP_REPLAY_*``
environment variables). The source is validated completely (folders, counts, calibration, every image
decodable) before the process joins the bus, so a broken dataset is one clear error naming the file,
never half a replay. Then: calibration (published and answered on ``mopp/camera/calibration``), every
stereo pair on ``mopp/camera/stereo`` at ``--rate`` times real time (GNSS fixes and IMU batches, when the
source has them, interleaved by time on ``mopp/camera/gnss`` and ``mopp/camera/imu``), and
``mopp/camera/end``. It exits when done, or with ``--keep-serving`` (what ``mopp up`` passes, so that a
supervisor does not replay it again) keeps answering the calibration until stopped.

With ``--no-verify`` an image that turns out unreadable during the replay is skipped with one line
naming it (SLAM and the detector see a dropped frame); the replay goes on, sends its end message,
and exits with code 2 so that a script notices. Run by hand it gives up on a missing router after
``--router-timeout`` seconds with one line and code 1, like ``mopp plan``.

With ``--max-queued N`` (tests and benchmarks) the replay holds each frame back while SLAM or the detector
has N or more frames waiting, so that a loaded machine slows it down instead of making them drop frames
(services/replay/pacing.py).

The end of the sequence is also state: when SLAM or the detector is among ``--wait-for``, the replay
keeps answering ``mopp/camera/end`` after sending it, until each of them reports the sequence finished
(``mopp/stats/<service>``, ``sequences_finished``) or ``--finish-timeout`` passes. A SLAM that was down
when the end went out asks for it when it comes back and runs its final optimisation then; a detector
closes its last edges.
"""

from __future__ import annotations

import argparse

from services.replay import options
from services.replay.options import ENV, MAX_RATE, MIN_RATE, replay_rate
from services.replay.pacing import ConsumerPacer, verify_images
from shared.camera_source import (
    FINISHERS,
    CameraSource,
    announce,
    finish_sequence,
    progress,
    publish_recorded,
    report_skipped,
    source_spec,
    wait_for_services,
    wanted_services,
)
from shared.kitti import DatasetError
from shared.log import fields
from shared.messages import EndOfSequence
from shared.progress import progress_bar
from shared.runtime import ServiceConfigError, ServiceContext, ServiceSpec, run_service
from shared.sources.detect import source_from_args

__all__ = ["ENV", "MAX_RATE", "MIN_RATE", "build", "main", "open_dataset", "replay_rate"]


def open_dataset(args: argparse.Namespace) -> CameraSource:
    """The validated source, before anything joins the bus; a bad one is a ServiceConfigError (names the file)."""
    try:
        source = source_from_args(args, "mopp replay", ENV)
        if not args.no_verify:
            verify_images(source, progress=not args.no_progress)
    except DatasetError as exc:
        raise ServiceConfigError(f"invalid dataset: {exc}") from None
    return source


def build(ctx: ServiceContext) -> ServiceSpec:
    args, source = ctx.args, ctx.args.prepared
    ctx.log.info("dataset ok", extra=fields(source=args.source or args.kitti, kind=source.kind,
                                            sequence=source.sequence, frames=len(source), rate_hz=source.rate_hz))

    async def main() -> int:
        wanted = wanted_services(args.wait_for)
        if wanted and not await wait_for_services(ctx.bus, wanted, args.wait_timeout, ctx.log, ctx.keys):
            return 1
        await announce(ctx, source.calibration, source.sequence, source.camera_height)
        finishers = [name for name in FINISHERS if name in wanted]
        before = {name: await progress(ctx.bus, name, ctx.keys) for name in finishers}
        with progress_bar(total=len(source), desc=f"replay {source.sequence}", unit="frame",
                          enabled=not args.no_progress) as bar:
            pacer = None
            if args.max_queued and (consumers := [n for n in FINISHERS if n in wanted]):
                pacer = ConsumerPacer(ctx.bus, ctx.keys, consumers, args.max_queued, ctx.log, ctx.stats)
            sent, skipped = await publish_recorded(ctx, source, args.rate, bar, pace=pacer)
        ctx.log.info("replay done", extra=fields(frames=sent, skipped=len(skipped),
                                                 held_back=ctx.stats.counters.get("frames_held_back", 0)))
        end = EndOfSequence(source.sequence, sent, int(source.frame_indices[-1]))
        await finish_sequence(ctx, end, finishers, before, args.finish_timeout)
        if args.keep_serving:
            await ctx.stop.wait()
        report_skipped("mopp replay", skipped)
        return 2 if skipped else 0

    return source_spec(ctx.keys, source.calibration, source.sequence, main, camera_height=source.camera_height,
                       stats=lambda: {"frames": len(source), "sequence": source.sequence, "kind": source.kind})


def main(argv: list[str] | None = None) -> int:
    return run_service(options.NAME, build, argv, check=open_dataset, parser=options.parser)
