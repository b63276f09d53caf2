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
from collections.abc import Callable

from services.detector.cli import add_model_arguments
from services.detector.counting import CountRule
from services.detector.landmarks import locate
from services.detector.state import DetectorSettings, DetectorState, load_detector
from shared import keys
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
END_GRACE_S = 3.0  # after the end message, wait at most this long for frames still queued or being detected
END_IDLE_S = 0.5  # ... and stop waiting once no frame has been detected for this long (the rest were lost)


async def wait_for_frames(detected_up_to: Callable[[], int], last_index: int, grace_s: float = END_GRACE_S,
                          idle_s: float = END_IDLE_S, poll_s: float = 0.02) -> bool:
    """Wait until ``detected_up_to()`` reaches ``last_index``, stalls for ``idle_s`` or ``grace_s`` passes.

    The end message travels at control priority and can overtake the last frames of the drop-oldest queue
    (and the one being detected); closing the last edge at once would report those frames as skipped.
    Returns True when every frame up to ``last_index`` was detected (or known bad).
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + grace_s
    seen, since = detected_up_to(), loop.time()
    while detected_up_to() < last_index and loop.time() < deadline:
        await asyncio.sleep(poll_s)
        if detected_up_to() != seen:
            seen, since = detected_up_to(), loop.time()
        elif loop.time() - since >= idle_s:
            break
    return detected_up_to() >= last_index


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_arguments(parser, threads=1)
    parser.add_argument("--rule", default=CountRule.TRACKED.value, choices=[r.value for r in CountRule],
                        help="counting rule (default %(default)s)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--with-detections", action="store_true",
                        help="attach per-frame boxes to each edge message (for pictures)")
    add_state_argument(parser)


async def build(ctx: ServiceContext) -> ServiceSpec:
    args, loop = ctx.args, asyncio.get_running_loop()
    settings = DetectorSettings(args.size, args.threshold, tuple(args.classes), args.rule, args.with_detections)
    detector = await loop.run_in_executor(None, load_detector, settings, args.device, args.threads, args.backend,
                                          args.optimise)
    ctx.log.info("detector network: %s", detector.describe())
    state = DetectorState(settings, ctx, ctx.stats, ctx.log, open_store(args, "detector"))

    async def on_frame(frame: StereoFrame) -> None:
        problem = state.frame_problem(frame)
        if problem is not None:
            ctx.stats.reject(keys.CAMERA_STEREO, problem)
            state.on_detections(frame.index, None)
            return
        left, right = frame.images()

        def detect_and_locate():  # each object with its stereo point, for the planner's landmarks
            return locate(detector.detect(left), left, right, state.camera)

        # The model runs in a worker thread (torch releases the GIL): the loop keeps taking keyframes.
        state.on_detections(frame.index, await loop.run_in_executor(None, detect_and_locate))

    async def on_end(msg: EndOfSequence) -> None:
        await wait_for_frames(lambda: state.pipeline.processed_up_to, msg.last_index)
        state.on_end(msg)

    return ServiceSpec(
        listen=[Listen(keys.SLAM_KEYFRAME, KeyframeEvent, state.on_keyframe),
                Listen(keys.CAMERA_END, EndOfSequence, on_end),
                Listen(keys.CAMERA_CALIBRATION, Calibration, state.on_calibration)],
        # A frame that fails validation is rejected and counted; the next good frame marks it skipped.
        streams=[Stream(keys.CAMERA_STEREO, StereoFrame, on_frame, FRAME_QUEUE, "frames_dropped_by_queue")],
        answers={keys.DETECTOR_COUNTS: lambda request: request.reply(state.snapshot().encode())},
        catch_up=[CatchUp(keys.SLAM_GRAPH, GraphSnapshot, items={"keyframe": (KeyframeEvent, state.on_keyframe)},
                          peers=("slam",)),
                  CatchUp(keys.CAMERA_CALIBRATION, Calibration, handler=state.on_calibration, peers=("replay",))],
        publishes={keys.DETECTOR_EDGE_PATTERN: Publish()}, recovered=state.recovered, stats=state.report)


def main(argv: list[str] | None = None) -> int:
    return run_service("detector", build, argv, add_arguments,
                       description="Vehicle detector and per-edge counter service.")
