"""The slam service: stereo SLAM on the camera stream, keyframes and loops on the bus.

Wiring only: the session is services/slam/live.py (SLAM: system.py, back end: backend.py, resuming a
stored map: resume.py, persistence: persistence.py). Publishes every keyframe at once
(``mopp/slam/keyframe``), every accepted loop (``mopp/slam/loop``), the optimised poses after each
optimisation (``mopp/slam/poses``) and tracking-state changes (``mopp/slam/status``); answers
``mopp/slam/graph`` with the whole graph for late joiners. A final optimisation runs at the end of the
sequence.
"""

from __future__ import annotations

import argparse
import asyncio

from services.slam.cli import offline_help
from services.slam.live import LiveSlam
from services.slam.resume import ResumeConfig
from shared import keys
from shared.log import fields
from shared.messages import Calibration, EndOfSequence, StereoFrame
from shared.runtime import (
    CatchUp,
    Listen,
    Publish,
    ServiceContext,
    ServiceSpec,
    Stream,
    add_state_argument,
    every,
    open_store,
    run_service,
)

# Frames waiting for tracking: enough to ride out a few seconds of CPU contention (tracking fails when
# frames are lost at speed), bounded so that a tracker that cannot keep up loses the oldest, never stalls
# the camera.
FRAME_QUEUE = 30
LISTENER_CHECK_S = 0.25  # how often SLAM checks that its keyframes have subscribers (LiveSlam.check_listeners)
BACKEND_POLL_S = 0.25  # back-end events between frames (a loop found after the last frame)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-loop-closing", action="store_true", help="run the front end only")
    parser.add_argument("--resume-max-failed-frames", type=int, default=ResumeConfig().max_failed_frames,
                        help="after a restart, frames that may fail to relocalise before a new chain starts "
                             "(the map is then split; default %(default)s)")
    add_state_argument(parser)


def build(ctx: ServiceContext) -> ServiceSpec:
    args = ctx.args
    slam = LiveSlam(ctx, ctx.stats, ctx.log, open_store(args, "slam"), loop_closing=not args.no_loop_closing,
                    resume=ResumeConfig(max_failed_frames=args.resume_max_failed_frames))
    attaching: list[asyncio.Task] = []  # the back end's start, which the end of the sequence waits for

    def on_calibration(msg: Calibration) -> None:
        if slam.on_calibration(msg):
            attaching.append(ctx.spawn(slam.attach_backend(), "start back end"))

    calibration = CatchUp(keys.CAMERA_CALIBRATION, Calibration, handler=on_calibration, peers=("replay",),
                          timeout=2.0)

    async def on_end(msg: EndOfSequence) -> None:
        await ctx.drain(keys.CAMERA_STEREO)  # the end overtakes the last frames: track them first
        await slam.on_end(msg, next(iter(attaching), None))

    # The end is an event; a SLAM that was down when it went out (or whose router was) would never run its
    # final optimisation. The replay answers mopp/camera/end until SLAM has finished: ask at start-up and
    # whenever the replay or the router comes back (services/replay/service.py).
    async def on_missed_end(msg: EndOfSequence) -> None:
        if slam.system is None or slam.finished:
            return  # nothing tracked yet, or finished already: the end was not missed
        ctx.stats.count("missed_ends_finished")
        ctx.log.info("the sequence ended while SLAM was down: finishing now", extra=fields(sequence=msg.sequence))
        await on_end(msg)

    missed_end = CatchUp(keys.CAMERA_END, EndOfSequence, handler=on_missed_end, peers=("replay",), timeout=2.0)

    async def on_frame(frame: StereoFrame) -> None:
        if slam.system is None:
            await ctx.catch_up(calibration)
            if slam.system is None:
                ctx.stats.count("frames_without_calibration")
                return
        problem = slam.frame_problem(frame)
        if problem is not None:
            ctx.stats.reject(keys.CAMERA_STEREO, problem)
            return
        await slam.track(frame)
        ctx.record_frame(frame.sequence, frame.index)

    async def start() -> None:
        """No keyframe goes out before it can arrive: a new session's first messages can be lost behind a
        router until it has learnt the subscribers; after a restart those are the republished graph and the
        resumed keyframe."""
        if not await ctx.wait_for_listeners(keys.SLAM_KEYFRAME, 2.0):
            ctx.log.info("nobody listens to keyframes yet", extra=fields(waited_s=2.0))
        # status has no subscriber in a plain deployment: a short wait, for whoever watches (mopp, tests)
        await ctx.wait_for_listeners(keys.SLAM_STATUS, 0.5)
        slam.republish("restarted with a stored map")

    return ServiceSpec(
        publishes={key: Publish() for key in (keys.SLAM_KEYFRAME, keys.SLAM_LOOP, keys.SLAM_POSES, keys.SLAM_STATUS)},
        listen=[Listen(keys.CAMERA_CALIBRATION, Calibration, on_calibration),
                Listen(keys.CAMERA_END, EndOfSequence, on_end)],
        streams=[Stream(keys.CAMERA_STEREO, StereoFrame, on_frame, FRAME_QUEUE, "frames_dropped_by_queue")],
        answers={keys.SLAM_GRAPH: lambda request: request.reply(slam.snapshot().encode())},
        catch_up=[calibration, missed_end], start=start, recovered=slam.recovered, close=slam.close,
        tasks={"backend events": lambda: every(BACKEND_POLL_S, slam.poll_backend),
               "listener watch": lambda: every(LISTENER_CHECK_S, slam.check_listeners)})


def main(argv: list[str] | None = None) -> int:
    return run_service("slam", build, argv, add_arguments, description="Stereo visual SLAM service.",
                       epilog=offline_help(), one_per_bus=True)
