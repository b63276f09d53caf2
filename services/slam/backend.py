"""SLAM back end: pose graph + loop closing, synchronously (:class:`BackendCore`) or in its own process.

:class:`BackendCore` takes keyframes in order. Each goes through the local bundle adjustment
(services/slam/local_mapping.py: a sliding window of keyframes and their stereo points) when
``BackendConfig.local_mapping`` is set (the default), into the pose graph (odometry factor from the BA-refined relative
pose, or from the front-end poses) and
through the loop detector, which is given the graph's current estimate of the
keyframe (front-end pose corrected by earlier loops) for its proximity gate. When a loop is accepted the
graph is optimised and two events come back, in this order: :class:`LoopAccepted` and
:class:`PosesOptimised` (with a version number that grows by one per optimisation).

:class:`BackendProcess` runs a BackendCore in a child OS process started with the ``spawn`` context:
gtsam holds the GIL while optimising, so a thread would stall the front end. The child exits when the
parent dies (a watchdog thread waits on the parent's sentinel), ignores Ctrl-C (the parent decides when
to close), and reports every exception as a :class:`BackendError` event instead of dying silently.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import queue
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.slam.keyframes import Keyframe
from services.slam.local_mapping import LocalBAResult, LocalMapper, LocalMappingConfig
from services.slam.loop_closing import (
    KeyframeFormatError,
    LoopAccepted,
    LoopConfig,
    LoopDetector,
    camera_matrix,
    validate_keyframe,
)
from services.slam.pose_graph import PoseGraph, PoseGraphConfig
from shared.camera import StereoCamera

__all__ = [
    "BackendConfig", "BackendCore", "BackendError", "BackendProcess", "BackendProcessError", "LoopAccepted",
    "PosesOptimised",
]


@dataclass(frozen=True)
class BackendConfig:
    """Pose-graph, loop-detector and local-BA settings of the back end.

    ``local_mapping``: the local bundle adjustment's settings (on by default), None to run without it; the
    odometry edges then come from the front-end poses. With it the synthetic 00 route's whole-run ATE is
    0.874 m instead of 1.155 m and every stretch beats ORB-SLAM3's; the KITTI 06 clip 0.079 m / 0.315 %
    instead of 0.088 m / 0.332 %; the synthetic 07 route 0.235 m instead of 0.220 m. It costs ~65-120 ms
    per keyframe on 2 shared cores, in the back end's process; see docs/slam.md.
    """

    pose_graph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    local_mapping: LocalMappingConfig | None = field(default_factory=LocalMappingConfig)


@dataclass(frozen=True)
class PosesOptimised:
    """All keyframe poses (``{id: 4x4 camera-to-world}``) after optimisation number ``version``."""

    version: int
    poses: dict[int, np.ndarray]


@dataclass(frozen=True)
class BackendError:
    """An exception in the back end (usually in the child process); ``keyframe_id`` when one caused it."""

    keyframe_id: int | None
    error_type: str
    message: str
    traceback: str = ""


class BackendProcessError(RuntimeError):
    """The back-end child process is not running (never started, died, or already closed)."""


class BackendCore:
    """Synchronous back end: ``add_keyframe(kf) -> [events]``, ``final_poses()``, ``graph()``."""

    def __init__(self, camera: StereoCamera, config: BackendConfig | None = None) -> None:
        self.config = config or BackendConfig()
        self.pose_graph = PoseGraph(self.config.pose_graph)
        self.detector = LoopDetector(camera, self.config.loops)
        self.loops: list[LoopAccepted] = []
        self.version = 0
        self._nodes: dict[int, tuple[int, float]] = {}
        self.local_mapper = self._local_mapper(camera)
        self.local_ba: list[LocalBAResult] = []  # one per keyframe, for cost figures
        self._frontend_pose: dict[int, np.ndarray] = {}

    def _local_mapper(self, camera: StereoCamera) -> LocalMapper | None:
        """The local BA (off unless ``config.local_mapping`` is set), with the rig's intrinsics and baseline."""
        if self.config.local_mapping is None:
            return None
        return LocalMapper(float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
                           float(camera.baseline), self.config.local_mapping)

    def add_keyframe(self, kf: Keyframe) -> list[LoopAccepted | PosesOptimised]:
        """Add one keyframe; returns [] or [LoopAccepted, PosesOptimised] when it closed a loop.

        Raises :class:`KeyframeFormatError` / ``PoseGraphError`` subclasses on bad input, before any
        state changes.
        """
        if kf.id in self._nodes:
            raise KeyframeFormatError(f"keyframe {kf.id} was already added")
        self.detector.check(kf)
        distance = float(kf.distance) if kf.distance > 0 else None  # None: use the camera-centre step
        odometry = self._refined_odometry(kf)
        self.pose_graph.add_keyframe(kf.id, kf.pose, kf.prev_id, distance, odometry)
        self._nodes[kf.id] = (int(kf.frame_index), float(kf.timestamp))
        loop = self.detector.process(kf, pose=self.pose_graph.estimate(kf.id))
        if loop is None:
            return []
        self.loops.append(loop)
        self.pose_graph.add_loop(loop.a, loop.b, loop.T_a_b)
        return [loop, self._optimise()]

    def _refined_odometry(self, kf: Keyframe) -> np.ndarray | None:
        """Run the local BA on ``kf``; its refined pose relative to ``prev_id`` (None: no local BA, or
        ``kf`` starts a new chain)."""
        if self.local_mapper is None:
            return None
        prev = self._frontend_pose.get(kf.prev_id) if kf.prev_id is not None else None
        self._frontend_pose = {kf.id: np.asarray(kf.pose, dtype=np.float64)}  # only the last is needed
        chained = prev is not None and kf.prev_id in self.local_mapper.ids
        relative = np.linalg.inv(prev) @ kf.pose if chained else None
        self.local_ba.append(self.local_mapper.insert(kf, relative))
        return self.local_mapper.relative(kf.prev_id, kf.id) if chained else None

    def final_poses(self) -> dict[int, np.ndarray]:
        """Optimise a last time and return ``{id: 4x4}`` for every keyframe."""
        return self._optimise().poses

    def _optimise(self) -> PosesOptimised:
        poses = self.pose_graph.optimise()
        self.detector.update_poses(poses)
        self.version += 1
        return PosesOptimised(self.version, poses)


# ---- the back end in its own process -------------------------------------------------------------

def _exit_when_parent_dies() -> None:
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(3)  # no cleanup: nobody is left to receive results

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _error_event(keyframe_id: int | None, exc: BaseException) -> BackendError:
    return BackendError(keyframe_id, type(exc).__name__, str(exc), traceback.format_exc())


def _child_main(camera: StereoCamera, config: BackendConfig | None, inbox: Any, outbox: Any) -> None:
    """Child process: run a BackendCore on messages (kind, payload) until 'close'."""
    _exit_when_parent_dies()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        core = BackendCore(camera, config)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, then the child ends
        outbox.put(("fatal", _error_event(None, exc)))
        return
    outbox.put(("ready", os.getpid()))
    while True:
        kind, payload = inbox.get()
        if kind == "keyframe":
            try:
                events: list[Any] = core.add_keyframe(payload)
            except Exception as exc:  # noqa: BLE001 - one bad keyframe must not end the back end
                events = [_error_event(getattr(payload, "id", None), exc)]
            for event in events:
                outbox.put(("event", event))
        elif kind == "close":
            try:
                outbox.put(("final", core.final_poses()))
            except Exception as exc:  # noqa: BLE001
                outbox.put(("fatal", _error_event(None, exc)))
            return


class BackendProcess:
    """A :class:`BackendCore` in a child process: ``start()``, ``submit(kf)``, ``poll()``, ``close()``.

    ``poll()`` never blocks and never raises: it returns the events that arrived (LoopAccepted,
    PosesOptimised, BackendError; a BackendError with ``error_type='BackendProcessDied'`` if the child
    vanished). ``submit`` validates the keyframe here (a bad one raises at once) and raises
    :class:`BackendProcessError` when the child is not running. ``close(timeout)`` asks for a last
    optimisation, returns the final poses and leaves no process behind; events that arrived meanwhile
    stay available to ``poll()``.
    """

    def __init__(self, camera: StereoCamera, config: BackendConfig | None = None,
                 start_method: str = "spawn") -> None:
        camera_matrix(camera)  # fail here, not in the child, on bad intrinsics
        self.camera = camera
        self.config = config
        self._ctx = mp.get_context(start_method)
        self._process: Any = None
        self._inbox: Any = None
        self._outbox: Any = None
        self._events: list[Any] = []
        self._final: dict[int, np.ndarray] | None = None
        self._died_reported = False
        self._closed = False

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def is_alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def start(self, timeout: float = 60.0) -> None:
        """Start the child and wait until its BackendCore is built (imports take ~1-2 s)."""
        if self._process is not None:
            raise BackendProcessError("the back-end process was already started")
        self._inbox, self._outbox = self._ctx.Queue(), self._ctx.Queue()
        self._process = self._ctx.Process(target=_child_main, name="mopp-slam-backend", daemon=True,
                                          args=(self.camera, self.config, self._inbox, self._outbox))
        self._process.start()
        deadline = time.monotonic() + timeout
        while True:
            kind, payload = self._receive(deadline)
            if kind == "ready":
                return
            if kind == "fatal":
                self._process.join(5.0)
                raise BackendProcessError(
                    f"back end failed to start: {payload.error_type}: {payload.message}")
            self._handle(kind, payload)

    def submit(self, kf: Keyframe) -> None:
        """Queue one keyframe for the child (validated here first)."""
        self._require_running()
        validate_keyframe(kf)
        self._inbox.put(("keyframe", kf))

    def poll(self) -> list[Any]:
        """Events that have arrived since the last poll (non-blocking)."""
        self._drain()
        events, self._events = self._events, []
        return events

    def _drain(self) -> None:
        """Move whatever the child sent into the event buffer; note a child that vanished."""
        if self._outbox is not None:
            while True:
                try:
                    kind, payload = self._outbox.get_nowait()
                except queue.Empty:
                    break
                self._handle(kind, payload)
        if self._process is not None and not self._closed and not self._process.is_alive() \
                and not self._died_reported:
            self._died_reported = True
            self._events.append(BackendError(None, "BackendProcessDied",
                                             f"back-end process exited with code {self._process.exitcode}"))

    def close(self, timeout: float = 60.0) -> dict[int, np.ndarray]:
        """Final optimisation in the child; returns its poses, then the child exits.

        Raises TimeoutError (the child is then terminated) or :class:`BackendProcessError` when the
        child died or failed instead of answering.
        """
        self._require_running()
        self._inbox.put(("close", None))
        deadline = time.monotonic() + timeout
        try:
            while self._final is None:
                self._handle(*self._receive(deadline))
        finally:
            self._closed = True
            self._shutdown(max(0.1, deadline - time.monotonic()))
        return self._final

    def __enter__(self) -> BackendProcess:
        if self._process is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._process is None or self._closed:
            return
        if self.is_alive():
            try:
                self.close()
            except (TimeoutError, BackendProcessError):
                pass  # _shutdown already terminated the child; do not mask the original exception
        else:
            self._closed = True
            self._shutdown(1.0)

    # ---- internals ------------------------------------------------------------------------------

    def _require_running(self) -> None:
        if self._process is None:
            raise BackendProcessError("the back-end process was not started (call start())")
        if self._closed:
            raise BackendProcessError("the back-end process was closed")
        if not self._process.is_alive():
            raise BackendProcessError(f"the back-end process died (exit code {self._process.exitcode})")

    def _receive(self, deadline: float) -> tuple[str, Any]:
        """Next message from the child; raises when the child is gone or the deadline passes."""
        while True:
            try:
                return self._outbox.get(timeout=0.1)
            except queue.Empty:
                pass
            if not self._process.is_alive():
                try:  # the child may have put its last message just before it exited
                    return self._outbox.get(timeout=0.5)
                except queue.Empty:
                    raise BackendProcessError(
                        f"the back-end process died (exit code {self._process.exitcode})") from None
            if time.monotonic() > deadline:
                self._process.terminate()
                raise TimeoutError("the back-end process did not answer in time; terminated it")

    def _handle(self, kind: str, payload: Any) -> None:
        if kind == "event":
            self._events.append(payload)
        elif kind == "final":
            self._final = payload
        elif kind == "fatal":
            self._events.append(payload)
            raise BackendProcessError(f"back end failed: {payload.error_type}: {payload.message}")

    def _shutdown(self, timeout: float) -> None:
        if self._inbox is None:
            return
        self._process.join(timeout)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(5.0)
        # drain what the child still sent so its queue feeder can finish, then release the pipes
        self._drain()
        self._inbox.cancel_join_thread()
        self._inbox.close()
        self._outbox.close()
        self._inbox = self._outbox = None
