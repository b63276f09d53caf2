"""The SLAM façade: frames in, poses and keyframes out, keyframes fed to the back end.

:class:`SlamSystem` wires the front end (:class:`~services.slam.tracking.Tracker` + the keyframe policy)
to an optional back end (loop closing + pose graph), following ORB-SLAM's ``System``. The back end is
duck-typed so the front end runs without it:

- a synchronous core with ``add_keyframe(kf) -> list[event]`` and ``final_poses() -> dict``, or
- a process with ``submit(kf)``, ``poll() -> list[event]`` and ``close(timeout=...) -> dict``.

Events with ``T_a_b`` are accepted loops (``a``, ``b``, ``distance``), events with ``version`` and ``poses``
are optimised keyframe poses. :meth:`SlamSystem.finish` re-anchors every frame to its reference keyframe's
final pose: ``pose_frame = pose_kf_final @ inv(pose_kf_tracked) @ pose_frame_tracked``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from services.slam.camera import StereoCamera
from services.slam.keyframes import (
    Keyframe,
    KeyframePolicy,
    KeyframeStats,
    make_thumbnail,
    rotation_angle_deg,
)
from services.slam.loop_closing import KeyframeFormatError, LoopConfig, validate_keyframe, verify_loop_geometry
from services.slam.stereo import OrbExtractor, StereoConfig, StereoFeatures, extract_stereo_features
from services.slam.tracking import Tracker, TrackerConfig, TrackingState

if TYPE_CHECKING:
    from shared.kitti import KittiSequence

__all__ = [
    "Edge", "FrameResult", "Relocalisation", "ResumeConfig", "ResumeError", "SlamConfig", "SlamRun", "SlamSystem",
    "relocalise", "run_sequence",
]


class ResumeError(ValueError):
    """:meth:`SlamSystem.restore` was given state it cannot resume from (or was called too late)."""


@dataclass(frozen=True)
class ResumeConfig:
    """How a restored SLAM finds its place again after a restart (see :meth:`SlamSystem.restore`).

    ``max_failed_frames``: frames that may fail to relocalise against the last keyframe before a new chain
    (a keyframe without ``prev_id``: the map is split) starts. ``verification``: the matching and PnP
    thresholds of :func:`~services.slam.loop_closing.verify_loop_geometry` (the evidence a loop needs).
    ``scales``: the query frame is also described at these downscales, because after a gap the camera is
    closer to the keyframe's points than the keyframe was (the front end's descriptors are single-scale).
    ``max_gap_m``: a relocalised pose farther than this from the keyframe is not believed.
    ``stereo``: how the last keyframe's 3-D points are re-made from its stored stereo pair for
    relocalisation: without the tracker's 40-baseline depth limit, because the near points a keyframe tracks
    with are behind the camera after a few metres while far ones stay in view. Measured on the KITTI 06
    clip (keyframes 3, 7, 11): the keyframe's own near points relocalise frames up to 3 m ahead; all points
    (~1100 instead of ~450) up to 8-13 m ahead, 0.01-0.2 m from the tracked pose.
    """

    max_failed_frames: int = 10
    verification: LoopConfig = field(default_factory=LoopConfig)
    scales: tuple[float, ...] = (1.0, 1.44, 2.07)
    max_gap_m: float = 150.0
    stereo: StereoConfig = field(default_factory=lambda: StereoConfig(max_depth_baselines=0.0))

    def __post_init__(self) -> None:
        if self.max_failed_frames < 1:
            raise ValueError(f"max_failed_frames must be >= 1, got {self.max_failed_frames}")
        if not self.scales or min(self.scales) < 1.0:
            raise ValueError(f"scales must be a non-empty tuple of factors >= 1, got {self.scales}")


@dataclass(frozen=True)
class SlamConfig:
    """Front-end configuration: tracking (incl. features and stereo), the keyframe policy, resuming."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    keyframes: KeyframePolicy = field(default_factory=KeyframePolicy)
    resume: ResumeConfig = field(default_factory=ResumeConfig)


@dataclass(frozen=True)
class Relocalisation:
    """Result of :func:`relocalise`: ``pose`` (4x4 camera-to-world) is set only when it succeeded."""

    pose: np.ndarray | None
    reason: str
    matches: int = 0
    inliers: int = 0


def relocalise(
    left: np.ndarray, keyframe: Keyframe, extractor: OrbExtractor, K: np.ndarray, config: ResumeConfig
) -> Relocalisation:
    """Where is the camera that took ``left``, given it sees (part of) ``keyframe``'s 3-D points?

    ORB features of ``left`` (at every factor of ``config.scales``, keypoints mapped back to full-resolution
    pixels) are matched against the keyframe's descriptors and PnP-RANSAC fits the keyframe's stereo points
    to them (:func:`~services.slam.loop_closing.verify_loop_geometry`, the loop closer's verification, with
    no motion prior: after a restart the motion since the keyframe is unknown). The pose is
    ``keyframe.pose @ T_keyframe_query``, in the keyframe's (front-end) world frame.
    """
    pixels, descriptors = [], []
    for scale in config.scales:
        image = left if scale == 1.0 else cv2.resize(
            left, (round(left.shape[1] / scale), round(left.shape[0] / scale)), interpolation=cv2.INTER_AREA)
        points, desc = extractor.extract(image)
        pixels.append(np.asarray(points, np.float64).reshape(-1, 2) * scale)
        descriptors.append(np.asarray(desc, np.uint8).reshape(-1, 32))
    found = verify_loop_geometry(np.concatenate(pixels), np.concatenate(descriptors), keyframe.points_cam,
                                 keyframe.descriptors, K, config.verification)
    if not found.verified:
        return Relocalisation(None, found.reason, found.matches, found.inliers)
    pose = np.asarray(keyframe.pose, dtype=np.float64) @ found.T_a_b
    gap = float(np.linalg.norm(pose[:3, 3] - keyframe.pose[:3, 3]))
    if gap > config.max_gap_m:
        return Relocalisation(None, f"pose {gap:.0f} m from the keyframe (more than {config.max_gap_m:.0f} m)",
                              found.matches, found.inliers)
    return Relocalisation(pose, "relocalised", found.matches, found.inliers)


@dataclass
class _Resume:
    """A restored system that has not yet found its place: relocalise against ``anchor`` (the last keyframe)."""

    anchor: Keyframe
    failures: int = 0


@dataclass
class FrameResult:
    """One processed frame: ``pose`` 4x4 camera-to-world as tracked (before any back-end correction).

    ``keyframe`` is set when this frame became a keyframe; ``reference_id`` is the keyframe this frame's
    pose was measured against; ``inliers`` the PnP inliers; ``elapsed_ms`` the front-end time.
    """

    index: int
    pose: np.ndarray
    state: TrackingState
    keyframe: Keyframe | None
    warnings: list[str]
    timestamp: float = 0.0
    reference_id: int | None = None
    inliers: int = 0
    elapsed_ms: float = 0.0


@dataclass(frozen=True)
class Edge:
    """A pose-graph edge for the planner: ``kind`` is "odometry" or "loop"; ``distance`` in metres."""

    kind: str
    a: int
    b: int
    distance: float


@dataclass
class SlamRun:
    """Everything a finished run produced.

    ``poses`` (N, 4, 4): frame poses re-anchored to the final keyframe poses; ``tracked_poses``: as tracked;
    ``keyframe_poses``: final pose per keyframe id; ``frame_ms``: front-end time per frame;
    ``warnings``: ``(frame index, text)``, index -1 for the back end's shutdown.
    """

    frame_indices: np.ndarray
    timestamps: np.ndarray
    poses: np.ndarray
    tracked_poses: np.ndarray
    states: list[TrackingState]
    keyframes: list[Keyframe]
    keyframe_poses: dict[int, np.ndarray]
    edges: list[Edge]
    events: list[Any]
    frame_ms: np.ndarray
    warnings: list[tuple[int, str]]


class SlamSystem:
    """Stereo SLAM front end plus optional back end; feed frames in order with :meth:`process`."""

    def __init__(
        self, camera: StereoCamera, config: SlamConfig | None = None, backend: Any | None = None
    ) -> None:
        self.camera = camera
        self.config = config or SlamConfig()
        self.backend = backend
        self.tracker = Tracker(camera, self.config.tracker)
        self.keyframes: list[Keyframe] = []
        self.events: list[Any] = []
        self.loops: list[Any] = []
        self.latest_optimised: dict[int, np.ndarray] = {}
        self.finish_warnings: list[str] = []
        self._frames: list[FrameResult] = []
        self._reference_id: int | None = None
        self._since_keyframe = 0
        self._distance = 0.0
        self._last_pose: np.ndarray | None = None
        self._resume: _Resume | None = None

    # ---------------------------------------------------------------------------------------------
    def restore(
        self, keyframes: list[Keyframe], last_left: np.ndarray | None = None, last_right: np.ndarray | None = None
    ) -> None:
        """Continue a map made by an earlier run (a restart after a crash) instead of starting a new one.

        ``keyframes``: the earlier run's keyframes in id order, with their front-end (tracked) poses and
        features (services/slam/persistence.py stores them); ``last_left``/``last_right``: the newest one's
        stereo pair, from which its 3-D points are re-made at every depth for relocalisation (see
        :class:`ResumeConfig`; without them its own near points are used). New keyframes continue the
        ids after the last one. The camera moved while no SLAM ran, so the next frames are relocalised
        against the last keyframe (:func:`relocalise`); the first that succeeds becomes a keyframe whose
        odometry edge from the last keyframe has the *straight-line* distance between the two (reason
        ``"resumed"``). When ``config.resume.max_failed_frames`` usable frames fail (blank or broken frames
        do not count), tracking restarts with a keyframe without ``prev_id`` (reason ``"new_chain"``,
        ``extra["map_split"]``): the map is split until a loop joins the two parts. A back end set on this
        system must be given the restored keyframes by the caller (they are not resubmitted here).

        Raises :class:`ResumeError` when frames were already processed, ``keyframes`` is empty, ids do not
        increase, a keyframe's arrays are malformed, or ``last_left`` does not fit the camera.
        """
        if self._frames or self.keyframes:
            raise ResumeError("restore() must be called before the first frame, on an empty system")
        if not keyframes:
            raise ResumeError("restore() needs at least one keyframe")
        ids = [kf.id for kf in keyframes]
        if any(b <= a for a, b in zip(ids, ids[1:])):
            raise ResumeError(f"keyframe ids must increase, got {ids[:10]}{'...' if len(ids) > 10 else ''}")
        for kf in keyframes:
            try:
                validate_keyframe(kf)
            except KeyframeFormatError as exc:
                raise ResumeError(f"cannot restore: {exc}") from None
        last = keyframes[-1]
        anchor = last
        if last_left is not None:
            for side, image in (("left", last_left), ("right", last_right)):
                problem = None if image is None else self.tracker.image_problem(image)
                if problem is not None:
                    raise ResumeError(f"last keyframe's {side} image cannot be used: {problem}")
            disparity = np.zeros(len(last.keypoints), np.float32)
            self.tracker.set_reference(last.pose, StereoFeatures(last.keypoints, last.descriptors,
                                                                 last.points_cam, disparity), last_left)
            if last_right is not None:
                every = extract_stereo_features(last_left, last_right, self.camera, self.tracker.extractor,
                                                self.config.resume.stereo)
                if len(every) > len(last.points_cam):
                    anchor = Keyframe(last.id, last.frame_index, last.timestamp, last.pose, every.keypoints,
                                      every.descriptors, every.points_cam, last.thumbnail, last.distance,
                                      last.prev_id, dict(last.extra))
        self.keyframes = list(keyframes)
        self._reference_id = last.id
        self._resume = _Resume(anchor)

    @property
    def resuming(self) -> bool:
        """True from :meth:`restore` until the camera is relocalised (or a new chain started)."""
        return self._resume is not None

    # ---------------------------------------------------------------------------------------------
    def process(self, index: int, timestamp: float, left: Any, right: Any) -> FrameResult:
        """Track one stereo frame, insert a keyframe when the policy says so, feed the back end.

        Never raises on bad images: they come back as ``TrackingState.LOST`` with warnings (a bad right
        image alone still lets the left one be tracked, but delays keyframes). The distance since the last
        keyframe also adds the predicted motion of LOST frames.
        """
        start = time.perf_counter()
        if self._resume is not None:
            return self._process_resuming(index, timestamp, left, right, start)
        outcome = self.tracker.track(left, right)
        if self._last_pose is not None:
            self._distance += float(np.linalg.norm(outcome.pose[:3, 3] - self._last_pose[:3, 3]))
        self._last_pose = outcome.pose
        self._since_keyframe += 1
        warnings = list(outcome.warnings)

        keyframe = None
        if outcome.reinitialised and outcome.features is not None:
            reason = "initial" if not self.keyframes else "reinitialised"
            keyframe = self._insert_keyframe(index, timestamp, outcome.pose, outcome.features, left, reason)
            keyframe.extra["reinitialised"] = reason == "reinitialised"
        elif outcome.state is not TrackingState.LOST and self.keyframes:
            reason = self.config.keyframes.decide(self._stats(outcome.pose, outcome.inliers))
            right_problem = self.tracker.image_problem(right) if reason is not None else None
            if right_problem is not None:
                warnings.append(f"keyframe wanted ({reason}) but the right {right_problem}")
            elif reason is not None:
                features = self.tracker.stereo_features(left, right)
                if len(features) >= self.config.tracker.min_reinit_points:
                    # the reference's points as KLT saw them here: observations for the local BA
                    seen = (self._reference_id, *self.tracker.tracked_observations())
                    self.tracker.set_reference(outcome.pose, features, left)
                    keyframe = self._insert_keyframe(index, timestamp, outcome.pose, features, left, reason)
                    keyframe.extra["tracked_from"] = seen
                else:
                    warnings.append(f"keyframe wanted ({reason}) but only {len(features)} stereo points")
        if keyframe is not None:
            keyframe.extra.update(state=outcome.state.value, tracked=outcome.inliers)
            warnings += self._feed_backend(keyframe)
        warnings += self._poll_backend()

        result = FrameResult(
            index=index,
            pose=outcome.pose,
            state=outcome.state,
            keyframe=keyframe,
            warnings=warnings,
            timestamp=float(timestamp),
            reference_id=self._reference_id,
            inliers=outcome.inliers,
            elapsed_ms=(time.perf_counter() - start) * 1e3,
        )
        self._frames.append(result)
        return result

    def finish(self, timeout: float = 60.0) -> SlamRun:
        """Close the back end (last optimisation), re-anchor frames to final keyframe poses, list edges."""
        final = self._close_backend(timeout)
        keyframe_poses = {kf.id: kf.pose for kf in self.keyframes}
        keyframe_poses.update({int(k): np.asarray(v, dtype=np.float64) for k, v in final.items()})
        tracked_kf = {kf.id: kf.pose for kf in self.keyframes}
        poses = []
        for frame in self._frames:
            kf_id = frame.reference_id
            if kf_id is None:
                poses.append(frame.pose)
                continue
            correction = keyframe_poses[kf_id] @ np.linalg.inv(tracked_kf[kf_id])
            poses.append(correction @ frame.pose)
        return SlamRun(
            frame_indices=np.array([f.index for f in self._frames], dtype=np.int64),
            timestamps=np.array([f.timestamp for f in self._frames]),
            poses=np.array(poses).reshape(-1, 4, 4),
            tracked_poses=np.array([f.pose for f in self._frames]).reshape(-1, 4, 4),
            states=[f.state for f in self._frames],
            keyframes=list(self.keyframes),
            keyframe_poses=keyframe_poses,
            edges=self.edges(),
            events=list(self.events),
            frame_ms=np.array([f.elapsed_ms for f in self._frames]),
            warnings=[(f.index, w) for f in self._frames for w in f.warnings]
            + [(-1, w) for w in self.finish_warnings],
        )

    def poll_backend(self) -> list[str]:
        """Collect back-end events that arrived (loops, optimised poses); returns back-end error messages.

        :meth:`process` already polls after each frame; call this between frames (e.g. while the camera is
        idle) to pick up late events. Not thread-safe with :meth:`process`.
        """
        return self._poll_backend()

    def edges(self) -> list[Edge]:
        """Odometry edges between consecutive keyframes plus the loops the back end accepted."""
        edges = [
            Edge("odometry", kf.prev_id, kf.id, kf.distance)
            for kf in self.keyframes
            if kf.prev_id is not None
        ]
        edges += [Edge("loop", int(e.a), int(e.b), float(e.distance)) for e in self.loops]
        return edges

    # ---------------------------------------------------------------------------------------------
    def _process_resuming(self, index: int, timestamp: float, left: Any, right: Any, start: float) -> FrameResult:
        """A frame after :meth:`restore`: relocalise against the last keyframe, or count a failure."""
        resume, limit = self._resume, self.config.resume.max_failed_frames
        anchor = resume.anchor
        problem = self.tracker.image_problem(left) or self.tracker.image_problem(right)
        keyframe, state, inliers, pose, warnings = None, TrackingState.LOST, 0, anchor.pose, []
        if problem is None:
            found = relocalise(left, anchor, self.tracker.extractor, self.camera.K, self.config.resume)
            why = found.reason
            if found.pose is not None:
                features = self.tracker.stereo_features(left, right)
                if len(features) >= self.config.tracker.min_reinit_points:
                    gap = float(np.linalg.norm(found.pose[:3, 3] - anchor.pose[:3, 3]))
                    self.tracker.set_reference(found.pose, features, left)
                    keyframe = self._insert_keyframe(index, timestamp, found.pose, features, left, "resumed",
                                                     distance=gap)
                    keyframe.extra.update(resumed_after=anchor.id, straight_line_m=gap, inliers=found.inliers)
                    state, inliers, pose = TrackingState.RECOVERED, found.inliers, found.pose
                    warnings.append(f"resumed after a restart: relocalised against keyframe {anchor.id} with "
                                    f"{found.inliers} inliers; the camera moved {gap:.2f} m (straight line) "
                                    f"while SLAM was down, which becomes the length of edge "
                                    f"{anchor.id} -> {keyframe.id}")
                else:
                    why = f"relocalised, but only {len(features)} stereo points for a keyframe"
        else:
            why = f"frame unusable: {problem}"
        if keyframe is None:
            # only usable frames count: a covered lens says nothing about where the camera is
            resume.failures += problem is None
            warnings.append(f"relocalisation after a restart failed against keyframe {anchor.id} ({why}); "
                            f"{resume.failures} of {limit} usable frames")
            if resume.failures >= limit and problem is None:
                outcome = self.tracker.initialise(left, right, anchor.pose)
                if outcome.reinitialised:
                    keyframe = self._insert_keyframe(index, timestamp, outcome.pose, outcome.features, left,
                                                     "new_chain", chain=False)
                    keyframe.extra.update(map_split=True, after=anchor.id)
                    state, pose = TrackingState.RECOVERED, outcome.pose
                    warnings.append(f"map split: no relocalisation in {resume.failures} frames; a new chain "
                                    f"starts at keyframe {keyframe.id} with no edge to keyframe {anchor.id} "
                                    "(its pose is a guess until a loop joins the two parts)")
        if keyframe is not None:
            self._resume = None
            self._last_pose = pose
            keyframe.extra.update(state=state.value, tracked=inliers)
            warnings += self._feed_backend(keyframe)
        warnings += self._poll_backend()
        result = FrameResult(index=index, pose=np.array(pose, dtype=np.float64), state=state, keyframe=keyframe,
                             warnings=warnings, timestamp=float(timestamp), reference_id=self._reference_id,
                             inliers=inliers, elapsed_ms=(time.perf_counter() - start) * 1e3)
        self._frames.append(result)
        return result

    def _stats(self, pose: np.ndarray, inliers: int) -> KeyframeStats:
        last_kf = self.keyframes[-1]
        relative = np.linalg.inv(last_kf.pose) @ pose
        return KeyframeStats(
            frames_since_keyframe=self._since_keyframe,
            tracked=inliers,
            reference_points=self.tracker.reference_initial_count,
            distance=self._distance,
            rotation_deg=rotation_angle_deg(relative),
        )

    def _insert_keyframe(
        self, index: int, timestamp: float, pose: np.ndarray, features: StereoFeatures, left: Any, reason: str,
        *, chain: bool = True, distance: float | None = None,
    ) -> Keyframe:
        """Append a keyframe; ``chain`` False starts a new chain (no ``prev_id``); ``distance`` overrides
        the distance travelled since the previous keyframe (the straight line after a restart)."""
        prev = self.keyframes[-1] if self.keyframes and chain else None
        keyframe = Keyframe(
            id=self.keyframes[-1].id + 1 if self.keyframes else 0,
            frame_index=int(index),
            timestamp=float(timestamp),
            pose=np.array(pose, dtype=np.float64),
            keypoints=features.keypoints,
            descriptors=features.descriptors,
            points_cam=features.points_cam,
            thumbnail=make_thumbnail(left),
            distance=(self._distance if distance is None else float(distance)) if prev is not None else 0.0,
            prev_id=None if prev is None else prev.id,
            extra={"reason": reason},
        )
        self.keyframes.append(keyframe)
        self._reference_id = keyframe.id
        self._since_keyframe = 0
        self._distance = 0.0
        return keyframe

    def _feed_backend(self, keyframe: Keyframe) -> list[str]:
        """Hand a keyframe to the back end; a failing back end is reported, never fatal to tracking."""
        if self.backend is None:
            return []
        try:
            if hasattr(self.backend, "add_keyframe"):
                return self._collect(self.backend.add_keyframe(keyframe) or [])
            self.backend.submit(keyframe)
        except Exception as exc:  # noqa: BLE001 - the front end keeps tracking without a back end
            return [f"back end rejected keyframe {keyframe.id}: {type(exc).__name__}: {exc}"]
        return []

    def _poll_backend(self) -> list[str]:
        if self.backend is None or not hasattr(self.backend, "poll"):
            return []
        return self._collect(self.backend.poll() or [])

    def _collect(self, events: list[Any]) -> list[str]:
        """Store back-end events; returns warnings for error events."""
        warnings = []
        for event in events:
            self.events.append(event)
            if hasattr(event, "T_a_b"):
                self.loops.append(event)
            elif hasattr(event, "poses") and hasattr(event, "version"):
                self.latest_optimised = dict(event.poses)
            elif hasattr(event, "error_type"):
                warnings.append(f"back end error: {event.error_type}: {getattr(event, 'message', '')}")
        return warnings

    def _close_backend(self, timeout: float) -> dict[int, np.ndarray]:
        """Final optimisation; on a back-end failure the tracked poses stand and a warning says why."""
        if self.backend is None:
            return {}
        try:
            if hasattr(self.backend, "close"):
                final = self.backend.close(timeout=timeout)
                self._poll_remaining()
            else:
                final = self.backend.final_poses()
        except Exception as exc:  # noqa: BLE001 - keep the front-end result when the back end fails
            self.finish_warnings.append(f"back end failed to finish: {type(exc).__name__}: {exc}")
            return {}
        return dict(final or {})

    def _poll_remaining(self) -> None:
        try:
            self._poll_backend()
        except Exception:  # noqa: BLE001 - a closed back end may refuse polling; its events are optional
            pass


def run_sequence(
    seq: KittiSequence,
    backend: Any | None = None,
    progress: bool = True,
    config: SlamConfig | None = None,
    rate_hz: float | None = None,
    timeout: float = 60.0,
) -> SlamRun:
    """Run SLAM over a :class:`~shared.kitti.KittiSequence` and return the finished :class:`SlamRun`.

    ``rate_hz`` paces the frames like a live camera (None: back to back). Image decoding is not counted in
    :attr:`SlamRun.frame_ms`. ``progress`` shows a tqdm bar with rate and ETA on stderr.
    """
    from tqdm import tqdm

    system = SlamSystem(StereoCamera.from_calibration(seq.calibration), config=config, backend=backend)
    positions = tqdm(range(len(seq)), desc=f"slam {seq.sequence}", unit="frame", disable=not progress)
    t0 = time.perf_counter()
    for i in positions:
        if rate_hz:
            delay = t0 + i / rate_hz - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        left, right = seq.read(i)
        result = system.process(int(seq.frame_indices[i]), float(seq.timestamps[i]), left, right)
        if progress:
            positions.set_postfix(kf=len(system.keyframes), state=result.state.value, refresh=False)
    return system.finish(timeout=timeout)
