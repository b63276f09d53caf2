"""The detector service: YOLOX-Nano on every camera frame it can, vehicle counts per edge.

Zenoh wiring only (model.py, detect.py, tracking.py, counting.py and pipeline.py do the work).
Frames come through a small drop-oldest inbox: when detection falls behind, the oldest frames are
dropped and counted as skipped, the camera is never stalled. Keyframe events and counts are
control messages: never dropped, sent at a higher priority. Each closed edge is published on
``mopp/detector/edge/{a}/{b}`` and kept for ``mopp/detector/counts`` (late joiners).
"""

from __future__ import annotations

import argparse
import asyncio

import numpy as np
import zenoh

from services.detector.counting import CountRule, EdgeCount, EdgeCounter
from services.detector.detect import DEFAULT_SIZE, Detector
from services.detector.pipeline import CountingPipeline
from shared import keys
from shared.bus import Request
from shared.log import fields
from shared.messages import (
    CountsSnapshot,
    EdgeCounts,
    EndOfSequence,
    GraphSnapshot,
    KeyframeEvent,
    MessageError,
    StereoFrame,
    decode,
)
from shared.runtime import ServiceContext, add_state_argument, open_store, run_service

FRAME_QUEUE = 20  # frames waiting for the detector (2 s at 10 Hz); older ones are dropped and reported
LOW_SCORE = 0.1  # ByteTrack's second stage: weak boxes may extend a track, never start one


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}",
                        help="network input HxW, multiples of 32 (default %(default)s)")
    parser.add_argument("--threshold", type=float, default=0.3, help="score threshold (default %(default)s)")
    parser.add_argument("--classes", default="car,truck", help="counted classes (default %(default)s)")
    parser.add_argument("--rule", default="tracked", choices=[r.value for r in CountRule],
                        help="counting rule (default %(default)s)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    parser.add_argument("--backend", default="torch", choices=("torch", "onnxruntime"))
    parser.add_argument("--optimise", default="eager", choices=("eager", "compile"),
                        help="torch: compile with inductor in the background, eager until ready (default %(default)s)")
    parser.add_argument("--with-detections", action="store_true",
                        help="attach per-frame boxes to each edge message (for pictures)")
    add_state_argument(parser)


def to_message(count: EdgeCount, revision: int, with_detections: bool) -> EdgeCounts:
    detections = count.as_dict()["detections"] if with_detections and count.detections is not None else None
    return EdgeCounts(count.a, count.b, dict(count.counts), count.rule, count.frames_processed,
                      count.frames_skipped, revision, detections, count.first_frame, count.last_frame)


class DetectorService:
    """State of one detector process: model, pipeline, and everything published so far."""

    def __init__(self, ctx: ServiceContext) -> None:
        args = ctx.args
        height, width = (int(v) for v in args.size.lower().split("x"))
        classes = tuple(c.strip() for c in args.classes.split(",") if c.strip())
        self.ctx = ctx
        # The model reports boxes down to LOW_SCORE so that the tracker's second association stage can
        # keep identities through weak frames; only boxes above --threshold ever start or count a vehicle.
        self.detector = Detector(size=(height, width), score_threshold=min(LOW_SCORE, args.threshold),
                                 classes=classes, device=args.device, threads=args.threads, backend=args.backend,
                                 optimise=args.optimise if args.backend == "torch" else "eager")
        self.store = open_store(args, "detector")
        self.published: dict[tuple[int, int], EdgeCounts] = self.recover()
        # After a restart, counting resumes after the last edge already counted; the frames the
        # detector could not see while it was down are reported as skipped on the next edge.
        resume_after = max((m.last_frame for m in self.published.values()), default=-1)
        self.pipeline = CountingPipeline(EdgeCounter(classes=classes, rule=args.rule, first_frame=resume_after + 1,
                                                     score_threshold=args.threshold,
                                                     low_score_threshold=min(LOW_SCORE, args.threshold),
                                                     keep_detections=args.with_detections),
                                         fed_up_to=resume_after, closed=set(self.published))
        self.frame_shape: tuple[int, int] | None = None
        self.with_detections = args.with_detections

    def recover(self) -> dict[tuple[int, int], EdgeCounts]:
        published = {}
        for _slot, payload in self.store.items() if self.store else []:
            try:
                message = decode(EdgeCounts, payload)
            except MessageError:
                self.ctx.stats.count("unreadable_stored_items")
                continue
            published[(message.a, message.b)] = message
        if published:
            self.ctx.stats.count("recovered_edges", len(published))
            self.ctx.log.info("counts recovered from disk", extra=fields(edges=len(published)))
        return published

    async def catch_up(self) -> None:
        """Keyframes SLAM announced while this detector was down (or before it started)."""
        for reply in await self.ctx.bus.get(keys.SLAM_GRAPH, timeout=3.0):
            if not reply.ok:
                continue
            try:
                snapshot = decode(GraphSnapshot, reply.payload)
            except MessageError as exc:
                self.ctx.stats.reject(keys.SLAM_GRAPH, str(exc))
                continue
            for item in snapshot.keyframes:
                try:
                    kf = decode(KeyframeEvent, item)
                except MessageError:
                    continue
                self.publish(self.pipeline.add_keyframe(kf.prev_id, kf.id, kf.frame_index, kf.prev_frame_index))
            self.ctx.log.info("caught up with slam", extra=fields(keyframes=len(snapshot.keyframes),
                                                                   pending=len(self.pipeline.pending())))

    def publish(self, counts: list[EdgeCount]) -> None:
        for count in counts:
            held = self.published.get((count.a, count.b))
            revision = 0 if held is None else held.revision + 1
            message = to_message(count, revision, self.with_detections)
            self.published[(count.a, count.b)] = message
            if self.store is not None:
                self.store.put(f"counts/{count.a}/{count.b}", message)
            self.ctx.bus.put(keys.detector_edge(count.a, count.b), message.encode(),
                             priority=zenoh.Priority.INTERACTIVE_HIGH)
            self.ctx.stats.count("edges_published")
            self.ctx.log.info("edge counted", extra=fields(a=count.a, b=count.b, counts=count.counts,
                                                           processed=count.frames_processed,
                                                           skipped=count.frames_skipped))

    def on_keyframe(self, msg: KeyframeEvent, _sample) -> None:
        self.publish(self.pipeline.add_keyframe(msg.prev_id, msg.id, msg.frame_index, msg.prev_frame_index))

    def on_end(self, msg: EndOfSequence, _sample) -> None:
        self.publish(self.pipeline.end_of_sequence(msg.last_index))

    async def run_frames(self) -> None:
        loop = asyncio.get_running_loop()
        # A frame that fails validation is rejected and counted; its index is unknown, so the next
        # good frame marks it skipped.
        async for frame in self.ctx.messages(keys.CAMERA_STEREO, StereoFrame, maxsize=FRAME_QUEUE,
                                             dropped_counter="frames_dropped_by_queue"):
            left, _ = frame.images()
            if self.frame_shape is None:
                self.frame_shape = left.shape
            if left.shape != self.frame_shape:
                self.ctx.stats.reject(keys.CAMERA_STEREO, f"frame {frame.index} is {left.shape}, "
                                                          f"stream is {self.frame_shape}")
                self.publish(self.pipeline.add_frame(frame.index, None))
                continue
            # The model runs in a worker thread (torch releases the GIL) so the loop keeps
            # taking keyframe events and queries meanwhile.
            detections = await loop.run_in_executor(None, self.detector.detect, left)
            self.ctx.stats.count("frames_processed")
            self.publish(self.pipeline.add_frame(frame.index, detections))

    async def answer_counts(self, request: Request) -> None:
        request.reply(CountsSnapshot([m.encode() for m in self.published.values()]).encode())

    def stats(self) -> dict:
        return {"pending_edges": len(self.pipeline.pending()), "out_of_order": self.pipeline.out_of_order,
                "late_keyframes": self.pipeline.late_keyframes}


async def serve(ctx: ServiceContext) -> None:
    service = DetectorService(ctx)
    # One warm-up inference, so that the first real frame is not slow and a broken model fails now.
    await asyncio.get_running_loop().run_in_executor(None, service.detector.detect, np.zeros((64, 64), np.uint8))
    ctx.listen(keys.SLAM_KEYFRAME, KeyframeEvent, service.on_keyframe)
    ctx.listen(keys.CAMERA_END, EndOfSequence, service.on_end)
    ctx.bus.serve(keys.DETECTOR_COUNTS, service.answer_counts)
    ctx.extra_stats.append(service.stats)
    ctx.spawn(service.run_frames(), "frames")
    await service.catch_up()
    ctx.on_peer_return(("slam",), service.catch_up)
    ctx.ready.set()
    await ctx.stop.wait()


def main(argv: list[str] | None = None) -> int:
    return run_service("detector", serve, argv, add_arguments,
                       description="Vehicle detector and per-edge counter service.")
