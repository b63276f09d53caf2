"""The slam service: stereo SLAM on the camera stream, keyframes and loops on the bus.

Zenoh wiring only: the SLAM is services/slam/system.py (tracking, keyframes) with the back end
(loop closing + gtsam pose graph) in its own OS process (backend.py), because gtsam holds the GIL.
Publishes every keyframe at once (``mopp/slam/keyframe``), every accepted loop (``mopp/slam/loop``)
and the optimised poses after each optimisation (``mopp/slam/poses``); answers ``mopp/slam/graph``
with the whole graph for late joiners. A final optimisation runs at the end of the sequence.

With ``--state-dir`` every keyframe (event, features, the newest stereo pair), loop and optimised pose set
is persisted as it is made (services/slam/persistence.py). A restarted service (crash, ``kill -9``)
reloads them, answers ``mopp/slam/graph`` with everything, republishes it (receivers ignore what they
hold), hands the keyframes to its new back end, and relocalises against the last keyframe before making
new ones (services/slam/system.py, ``SlamSystem.restore``): a ``resumed`` SlamStatus says how far the
camera moved while SLAM was down, a ``map_split`` one that it could not find its place again. The map is
also republished when keyframes have subscribers again after a time without (a router outage: what was
sent meanwhile, or in flight when it died, was lost).
"""

from __future__ import annotations

import argparse
import asyncio

import numpy as np
import zenoh

from services.slam.backend import BackendProcess, LoopAccepted, PosesOptimised
from services.slam.camera import StereoCamera
from services.slam.persistence import SlamState, SlamStateStore, optimised_events
from services.slam.system import ResumeConfig, ResumeError, SlamConfig, SlamSystem
from services.slam.tracking import TrackingState
from shared import keys
from shared.bus import Request
from shared.log import fields
from shared.messages import (
    Calibration,
    EndOfSequence,
    GraphSnapshot,
    KeyframeEvent,
    LoopEvent,
    MessageError,
    PosesEvent,
    SlamStatus,
    StereoFrame,
    decode,
    pose_to_list,
)
from shared.runtime import ServiceContext, add_state_argument, open_store, run_service

# Frames waiting for tracking: enough to ride out a few seconds of CPU contention (tracking fails when
# frames are lost at speed), bounded so that a tracker that cannot keep up loses the oldest, never stalls
# the camera.
FRAME_QUEUE = 30
CONTROL = zenoh.Priority.INTERACTIVE_HIGH
LISTENER_CHECK_S = 0.25  # how often SLAM checks that its keyframes have subscribers (see check_listeners)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-loop-closing", action="store_true", help="run the front end only")
    parser.add_argument("--resume-max-failed-frames", type=int, default=ResumeConfig().max_failed_frames,
                        help="after a restart, frames that may fail to relocalise before a new chain starts "
                             "(the map is then split; default %(default)s)")
    add_state_argument(parser)


class SlamService:
    """One SLAM session per calibration; converts SLAM results into bus messages."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.calibration: Calibration | None = None
        self.system: SlamSystem | None = None
        self.backend: BackendProcess | None = None
        self.lock = asyncio.Lock()  # one SlamSystem call at a time (frames run in a worker thread)
        self.keyframes: dict[int, KeyframeEvent] = {}
        self.loops: list[LoopEvent] = []
        self.poses: PosesEvent | None = None
        self.events_seen = 0
        self.state = TrackingState.OK
        self.finished = False
        self.attaching: asyncio.Task | None = None
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.listeners_lost = False
        store = open_store(ctx.args, "slam")
        self.store = SlamStateStore(store) if store is not None else None
        self.restored = self.store.load() if self.store is not None else SlamState()
        self.recover()

    # --- output --------------------------------------------------------------------------------

    def declare_publishers(self) -> None:
        """Declared publishers for SLAM's outputs (see :meth:`wait_for_listeners`)."""
        self.publishers = {key: self.ctx.bus.publisher(key, priority=CONTROL)
                           for key in (keys.SLAM_KEYFRAME, keys.SLAM_LOOP, keys.SLAM_POSES, keys.SLAM_STATUS)}

    async def wait_for_listeners(self, timeout: float = 2.0) -> None:
        """Wait until keyframes have a subscriber: a new session's first messages can be lost behind a
        router until it has learnt the subscribers (docs: notes-zenoh.md); after a restart those are the
        republished graph and the resumed keyframe (seen lost here without this wait)."""
        if not await self.ctx.bus.wait_matching(self.publishers[keys.SLAM_KEYFRAME], timeout):
            self.ctx.log.info("nobody listens to keyframes yet", extra=fields(waited_s=timeout))
        # status has no subscriber in a plain deployment: a short wait, for whoever watches (mopp, tests)
        await self.ctx.bus.wait_matching(self.publishers[keys.SLAM_STATUS], timeout / 4)

    def send(self, key: str, payload: bytes) -> None:
        publisher = self.publishers.get(key)
        if publisher is None:  # before declare_publishers (unit use): a plain put
            self.ctx.bus.put(key, payload, priority=CONTROL)
        else:
            publisher.put(payload)

    # --- persistence -----------------------------------------------------------------------------

    def recover(self) -> None:
        """Take the graph stored by an earlier run (keyframe poses: the latest optimised ones)."""
        state = self.restored
        self.keyframes = {event.id: event for event in optimised_events(state)}
        self.loops = list(state.loops)
        self.poses = state.poses
        # A new back end numbers its optimisations from 1 again; receivers keep only newer versions.
        self.version_offset = state.poses.version if state.poses else 0
        if state.unreadable:
            self.ctx.stats.count("unreadable_stored_items", state.unreadable)
        if not state.empty:
            self.ctx.stats.count("recovered_keyframes", len(state.events))
            self.ctx.log.info("map recovered from disk", extra=fields(
                keyframes=len(state.events), loops=len(state.loops), last_id=state.events[-1].id,
                last_frame=state.events[-1].frame_index, unreadable=state.unreadable))

    def republish(self, reason: str) -> None:
        """Send the whole graph again (receivers ignore what they already hold; they may have missed some)."""
        if not self.keyframes:
            return
        for kf_id in sorted(self.keyframes):
            self.send(keys.SLAM_KEYFRAME, self.keyframes[kf_id].encode())
        for loop in self.loops:
            self.send(keys.SLAM_LOOP, loop.encode())
        if self.poses is not None:
            self.send(keys.SLAM_POSES, self.poses.encode())
        self.ctx.stats.count("republished")
        self.ctx.log.info("graph republished", extra=fields(reason=reason, keyframes=len(self.keyframes),
                                                            loops=len(self.loops)))

    def resume_system(self, msg: Calibration) -> None:
        """Continue the stored map in the new SlamSystem, if it was made with this calibration."""
        state = self.restored
        if state.empty:
            if self.store is not None:
                self.store.save_calibration(msg)
            return
        problem = None
        if state.calibration is not None and state.calibration != msg:
            problem = f"the stored map was made with another calibration ({state.calibration})"
        else:
            try:
                self.system.restore(state.keyframes, state.last_left, state.last_right)
            except ResumeError as exc:
                problem = str(exc)
        if problem is not None:
            # Never mix two maps in one store: this run keeps its map in memory only.
            self.ctx.stats.count("resume_refused")
            self.ctx.log.error("cannot resume the stored map; this run is not persisted",
                               extra=fields(reason=problem))
            self.store, self.restored = None, SlamState()
            self.recover()
            return
        self.ctx.log.info("resuming the stored map: relocalising against the last keyframe",
                          extra=fields(keyframe=state.events[-1].id, frame=state.events[-1].frame_index,
                                       stereo_pair=state.last_left is not None))

    # --- set-up ----------------------------------------------------------------------------------

    async def on_calibration(self, msg: Calibration, _sample=None) -> None:
        if self.calibration is not None:
            if msg != self.calibration:
                self.ctx.log.warning("ignoring a different calibration while a map is being built",
                                     extra=fields(sequence=msg.sequence))
            return
        self.calibration = msg
        camera = StereoCamera(fx=msg.fx, fy=msg.fy, cx=msg.cx, cy=msg.cy, baseline=msg.baseline,
                              width=msg.width, height=msg.height)
        # Tracking starts at once; the back end (a new process importing gtsam: seconds) joins when
        # it is up and is handed the keyframes made meanwhile, so no frame waits for it.
        config = SlamConfig(resume=ResumeConfig(max_failed_frames=self.ctx.args.resume_max_failed_frames))
        self.system = SlamSystem(camera, config)
        self.resume_system(msg)
        if not self.ctx.args.no_loop_closing:
            self.attaching = self.ctx.spawn(self.attach_backend(camera), "start back end")
        self.ctx.log.info("calibration received", extra=fields(sequence=msg.sequence, fx=msg.fx,
                                                                 baseline=round(msg.baseline, 4)))

    async def attach_backend(self, camera: StereoCamera) -> None:
        backend = BackendProcess(camera)
        await asyncio.get_running_loop().run_in_executor(None, backend.start)
        async with self.lock:
            for keyframe in self.system.keyframes:
                backend.submit(keyframe)
            self.backend = self.system.backend = backend
        self.ctx.log.info("back end attached", extra=fields(pid=backend.pid, keyframes=len(self.system.keyframes)))

    async def fetch_calibration(self) -> None:
        for reply in await self.ctx.bus.get(keys.CAMERA_CALIBRATION, timeout=2.0):
            if reply.ok:
                try:
                    await self.on_calibration(decode(Calibration, reply.payload))
                    return
                except Exception as exc:  # a bad calibration is the replay's problem: say it, carry on
                    self.ctx.stats.reject(keys.CAMERA_CALIBRATION, str(exc))

    # --- frames ----------------------------------------------------------------------------------

    async def run_frames(self) -> None:
        loop = asyncio.get_running_loop()
        async for frame in self.ctx.messages(keys.CAMERA_STEREO, StereoFrame, maxsize=FRAME_QUEUE,
                                             dropped_counter="frames_dropped_by_queue"):
            if self.system is None:
                await self.fetch_calibration()
                if self.system is None:
                    self.ctx.stats.count("frames_without_calibration")
                    continue
            cal = self.calibration
            if (frame.width, frame.height) != (cal.width, cal.height):
                self.ctx.stats.reject(keys.CAMERA_STEREO, f"frame {frame.index} is {frame.width}x{frame.height}, "
                                                          f"calibration says {cal.width}x{cal.height}")
                continue
            left, right = frame.images()
            async with self.lock:
                result = await loop.run_in_executor(None, self.system.process, frame.index, frame.timestamp,
                                                    left, right)
            self.ctx.stats.count("frames_tracked")
            self.report_state(frame.index, result)
            if result.keyframe is not None:
                self.publish_keyframe(result.keyframe, left, right)
            self.publish_backend_events()

    def report_state(self, index: int, result) -> None:
        for warning in result.warnings:
            self.ctx.log.warning("tracking", extra=fields(frame=index, warning=warning))
        if result.state != self.state:
            self.state = result.state
            message = "; ".join(result.warnings) or result.state.value
            self.send(keys.SLAM_STATUS, SlamStatus(index, result.state.value, message).encode())
            self.ctx.stats.count(f"state:{result.state.value}")

    def publish_keyframe(self, kf, left: np.ndarray | None = None, right: np.ndarray | None = None) -> None:
        prev = self.keyframes.get(kf.prev_id) if kf.prev_id is not None else None
        message = KeyframeEvent(kf.id, kf.frame_index, kf.timestamp, pose_to_list(kf.pose), kf.prev_id,
                                prev.frame_index if prev else None, float(kf.distance),
                                self.calibration.sequence)
        if self.store is not None:  # on disk before anyone hears of it: a restart never reuses a published id
            self.store.save_keyframe(message, kf, left, right)
        self.check_listeners()  # anything missed goes out again before this keyframe
        self.keyframes[kf.id] = message
        self.send(keys.SLAM_KEYFRAME, message.encode())
        self.ctx.stats.count("keyframes")
        self.report_resume(kf, prev)

    def report_resume(self, kf, prev: KeyframeEvent | None) -> None:
        """After a restart: say how the map was continued (straight-line edge) or that it is split."""
        reason = kf.extra.get("reason")
        if reason == "resumed":
            state, text = "resumed", (
                f"SLAM was down between frames {prev.frame_index} and {kf.frame_index}: relocalised against "
                f"keyframe {prev.id}; edge {prev.id} -> {kf.id} gets the straight-line distance "
                f"{kf.distance:.2f} m (the path driven meanwhile is unknown)")
        elif reason == "new_chain" and kf.extra.get("map_split"):
            after = kf.extra.get("after")
            state, text = "map_split", (
                f"SLAM could not relocalise against keyframe {after} after a restart: keyframe {kf.id} "
                f"(frame {kf.frame_index}) starts a new chain with no edge to the earlier map")
        else:
            return
        self.send(keys.SLAM_STATUS, SlamStatus(kf.frame_index, state, text).encode())
        self.ctx.stats.count(f"state:{state}")
        self.ctx.log.warning(text, extra=fields(state=state, keyframe=kf.id))

    def publish_backend_events(self) -> None:
        events = self.system.events if self.system else []
        for event in events[self.events_seen:]:
            if isinstance(event, LoopAccepted):
                loop = LoopEvent(int(event.a), int(event.b), pose_to_list(event.T_a_b), int(event.inliers),
                                 float(event.distance))
                if any((held.a, held.b) == (loop.a, loop.b) for held in self.loops):
                    continue  # found again by a back end rebuilt after a restart
                if self.store is not None:
                    self.store.save_loop(loop)
                self.loops.append(loop)
                self.send(keys.SLAM_LOOP, loop.encode())
                self.ctx.stats.count("loops")
                self.ctx.log.info("loop accepted", extra=fields(a=loop.a, b=loop.b, inliers=loop.inliers))
            elif isinstance(event, PosesOptimised):
                self.publish_poses(self.version_offset + event.version, event.poses)
            else:
                self.ctx.stats.count("backend_errors")
                self.ctx.log.error("back end reported an error", extra=fields(event=repr(event)[:300]))
        self.events_seen = len(events)

    def publish_poses(self, version: int, poses: dict[int, np.ndarray]) -> None:
        ids = sorted(int(i) for i in poses)
        message = PosesEvent(int(version), ids, [pose_to_list(poses[i]) for i in ids])
        if self.store is not None:
            self.store.save_poses(message)
        self.poses = message
        for i, pose in zip(message.ids, message.poses):
            if i in self.keyframes:
                self.keyframes[i].pose = pose
        self.send(keys.SLAM_POSES, message.encode())
        self.ctx.stats.count("optimisations")

    async def poll_backend(self) -> None:
        """Back-end events also arrive between frames (a loop found after the last frame)."""
        while True:
            await asyncio.sleep(0.25)
            if self.system is not None and not self.finished:
                async with self.lock:
                    self.system.poll_backend()
                self.publish_backend_events()

    def check_listeners(self) -> None:
        """Republish the graph when keyframes have subscribers again after a time without any.

        When the router goes down (or every listener does) nothing SLAM sends arrives, and the keyframe
        sent just before may be lost in flight. The republish must reach the receivers before any newer
        keyframe does (the detector closes edges in order), so this runs before each keyframe goes out
        and every ``LISTENER_CHECK_S`` between frames.
        """
        publisher = self.publishers.get(keys.SLAM_KEYFRAME)
        if publisher is None:
            return
        if not publisher.matching_status.matching:
            self.listeners_lost = True
        elif self.listeners_lost:
            self.listeners_lost = False
            self.ctx.stats.count("listeners_returned")
            self.republish("keyframes have listeners again (router or receivers back)")

    async def watch_listeners(self) -> None:
        while True:
            await asyncio.sleep(LISTENER_CHECK_S)
            self.check_listeners()

    async def on_end(self, msg: EndOfSequence, _sample=None) -> None:
        """The sequence is over: optimise a last time and publish the final poses."""
        if self.system is None or self.finished:
            return
        await asyncio.sleep(0.5)  # the last frames may still be in the inbox
        if self.attaching is not None:
            await asyncio.wait([self.attaching], timeout=120)  # the final optimisation needs the back end
        async with self.lock:
            if self.finished:  # the published end and an asked-for one may both arrive
                return
            self.finished = True
            run = await asyncio.get_running_loop().run_in_executor(None, self.system.finish)
        self.publish_backend_events()
        version = (self.poses.version if self.poses else 0) + 1
        self.publish_poses(version, run.keyframe_poses)
        self.ctx.stats.count("sequences_finished")
        self.ctx.log.info("sequence finished", extra=fields(sequence=msg.sequence, keyframes=len(self.keyframes),
                                                            loops=len(self.loops)))

    async def finish_missed_end(self) -> None:
        """Ask whether the sequence ended while SLAM (or the router) was down; if so, finish it now.

        The end is an event; a SLAM that was down at that moment, or whose router was, would never run
        its final optimisation. The replay answers ``mopp/camera/end`` from the moment it sent the end
        until SLAM has finished (services/replay/service.py). SLAM asks once it is ready, and again
        whenever the replay or the router declares its liveliness again.
        """
        if self.system is None or self.finished:
            return
        for reply in await self.ctx.bus.get(keys.CAMERA_END, timeout=2.0):
            if not reply.ok:
                continue
            try:
                end = decode(EndOfSequence, reply.payload)
            except MessageError as exc:
                self.ctx.stats.reject(keys.CAMERA_END, str(exc))
                continue
            self.ctx.stats.count("missed_ends_finished")
            self.ctx.log.info("the sequence ended while SLAM was down: finishing now",
                              extra=fields(sequence=end.sequence))
            try:
                await self.on_end(end)
            except Exception:  # as a listener would: logged and counted, the service carries on
                self.ctx.stats.count("handler_errors")
                self.ctx.log.exception("final optimisation after a missed end failed")
            return

    async def answer_graph(self, request: Request) -> None:
        snapshot = GraphSnapshot([k.encode() for k in self.keyframes.values()], [lp.encode() for lp in self.loops],
                                 self.poses.encode() if self.poses else None)
        request.reply(snapshot.encode())

    def close(self) -> None:
        if self.backend is not None and self.backend.is_alive() and not self.finished:
            try:
                self.backend.close(timeout=5.0)
            except Exception:  # shutting down: the child is terminated either way
                pass


async def serve(ctx: ServiceContext) -> None:
    service = SlamService(ctx)
    service.declare_publishers()
    ctx.listen(keys.CAMERA_CALIBRATION, Calibration, service.on_calibration)
    ctx.listen(keys.CAMERA_END, EndOfSequence, service.on_end)
    ctx.bus.serve(keys.SLAM_GRAPH, service.answer_graph)
    await service.wait_for_listeners()
    service.republish("restarted with a stored map")
    ctx.spawn(service.run_frames(), "frames")  # after the wait: no keyframe goes out before it can arrive
    ctx.spawn(service.poll_backend(), "backend events")
    ctx.spawn(service.watch_listeners(), "listener watch")
    await service.fetch_calibration()
    ctx.ready.set()
    ctx.spawn(service.finish_missed_end(), "missed end")
    ctx.on_peer_return(("replay",), service.finish_missed_end)
    try:
        await ctx.stop.wait()
    finally:
        service.close()


def main(argv: list[str] | None = None) -> int:
    return run_service("slam", serve, argv, add_arguments, description="Stereo visual SLAM service.")
