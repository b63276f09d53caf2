"""The detector service: YOLOX-Nano on every camera frame it can, vehicle counts per edge.

Wiring only (state.py holds the counting state; model.py, detect.py, tracking.py, counting.py and
pipeline.py do the work). Frames come through a small drop-oldest inbox: when detection falls behind,
the oldest frames are dropped and counted as skipped, the camera is never stalled. Keyframe events and
counts are control messages: never dropped, sent at a higher priority. Each closed edge is published on
``mopp/detector/edge/{a}/{b}`` and kept for ``mopp/detector/counts`` (late joiners).
"""

from __future__ import annotations

import argparse
import asyncio
import time

from services.detector.cli import add_model_arguments, parse_camera_height
from services.detector.counting import CountRule
from services.detector.landmarks import locate
from services.detector.state import DetectorSettings, DetectorState, load_detector
from shared import keys
from shared.log import fields
from shared.messages import Calibration, EndOfSequence, GraphSnapshot, KeyframeEvent, StereoFrame
from shared.runtime import (
    CatchUp,
    Listen,
    Publish,
    ServiceContext,
    ServiceSpec,
    Stream,
    add_state_argument,
    open_store,
    run_service,
)

FRAME_QUEUE = 20  # frames waiting for the detector (2 s at 10 Hz); older ones are dropped and reported
DROPPED = "frames_dropped_by_queue"
END_DRAIN_S = 10.0  # the end waits at most this long for the frames it overtook (ServiceContext.drain)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, threads=1)
    parser.add_argument("--rule", default=CountRule.TRACKED.value, choices=[r.value for r in CountRule],
                        help="counting rule (default %(default)s)")
    parser.add_argument("--camera-height", type=parse_camera_height, default=None, metavar="M",
                        help="the camera's height above the road in metres, for the band rule and the height "
                             "check (default: the source's, from the calibration; KITTI and the synthetic town "
                             "give 1.65; unknown: whole image, no height check)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--with-detections", action="store_true",
                        help="attach per-frame boxes to each edge message (for pictures)")
    add_state_argument(parser)


async def build(ctx: ServiceContext) -> ServiceSpec:
    args, loop = ctx.args, asyncio.get_running_loop()
    settings = DetectorSettings(args.size, args.threshold, tuple(args.classes), args.rule, args.with_detections,
                                args.rows, args.camera_height)
    detector = await loop.run_in_executor(None, load_detector, settings, args.device, args.threads, args.backend,
                                          args.optimise)
    ctx.log.info("detector network: %s", detector.describe())
    if detector.probe_problem:
        ctx.log.warning(detector.probe_problem)
    state = DetectorState(settings, ctx, ctx.stats, ctx.log, open_store(args, "detector"))
    state.network = detector.describe()
    state.probe = None if detector.probe is None else detector.probe.as_dict()

    async def on_frame(frame: StereoFrame) -> None:
        problem = state.frame_problem(frame)
        if problem is not None:
            ctx.stats.reject(keys.CAMERA_STEREO, problem)
            state.on_detections(frame.index, None)
            return
        left, right = frame.images()
        state.timing.queued(ctx.pending(keys.CAMERA_STEREO))
        detector.rows = state.band  # --rows, or the band rule's once the calibration and frame size are known

        def detect_and_locate():  # each object with its stereo point, for the planner's landmarks
            start = time.perf_counter()
            found = detector.detect(left)
            detected = time.perf_counter()
            located = locate(found, left, right, state.camera)
            state.timing.add(detected - start, time.perf_counter() - detected)
            return located

        # The model runs in a worker thread (torch releases the GIL): the loop keeps taking keyframes.
        state.on_detections(frame.index, await loop.run_in_executor(None, detect_and_locate))
        ctx.record_frame(frame.sequence, frame.index)

    ending = [False]  # the published end and an asked-for one may both come: the first one closes

    async def on_end(msg: EndOfSequence) -> None:
        if ending[0] or state.ended:
            return
        ending[0] = True
        # The end overtakes the last frames: detect them before the last edges close.
        await ctx.drain(keys.CAMERA_STEREO, lambda: state.pipeline.processed_up_to >= msg.last_index,
                        max_s=END_DRAIN_S)
        state.on_end(msg)

    # The end closes the last edge; a detector that was down when it went out (or whose router was) would
    # never close it. The replay answers mopp/camera/end until the detector has finished too: ask after the
    # keyframes are caught up, and again whenever the replay, SLAM or the router comes back.
    async def on_missed_end(msg: EndOfSequence) -> None:
        if ending[0] or state.ended:
            return  # this process has the end already
        ctx.stats.count("missed_ends_finished")
        ctx.log.info("the sequence ended while the detector was down: closing its last edges now",
                     extra=fields(sequence=msg.sequence, pending=len(state.pipeline.pending())))
        await on_end(msg)

    return ServiceSpec(
        listen=[Listen(keys.SLAM_KEYFRAME, KeyframeEvent, state.on_keyframe),
                Listen(keys.CAMERA_END, EndOfSequence, on_end),
                Listen(keys.CAMERA_CALIBRATION, Calibration, state.on_calibration)],
        # A frame that fails validation is rejected and counted; the next good frame marks it skipped.
        streams=[Stream(keys.CAMERA_STEREO, StereoFrame, on_frame, FRAME_QUEUE, DROPPED)],
        answers={keys.DETECTOR_COUNTS: lambda request: request.reply(state.snapshot().encode())},
        catch_up=[CatchUp(keys.SLAM_GRAPH, GraphSnapshot, items={"keyframe": (KeyframeEvent, state.on_keyframe)},
                          peers=("slam",)),
                  CatchUp(keys.CAMERA_CALIBRATION, Calibration, handler=state.on_calibration, peers=("replay",)),
                  CatchUp(keys.CAMERA_END, EndOfSequence, handler=on_missed_end, peers=("replay", "slam"),
                          timeout=2.0)],
        publishes={keys.DETECTOR_EDGE_PATTERN: Publish()}, recovered=state.recovered,
        stats=lambda: {**state.report(), "frame_timing": state.timing.report(ctx.stats.counters[DROPPED])})


def main(argv: list[str] | None = None) -> int:
    return run_service("detector", build, argv, add_arguments,
                       description="Vehicle detector and per-edge counter service.", one_per_bus=True)
