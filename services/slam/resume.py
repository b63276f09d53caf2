"""Resuming a stored map after a restart: relocalise against its last keyframe, or split the map.

The camera moved while no SLAM ran, so tracking cannot simply continue. :func:`prepare_resume` checks the
stored keyframes and re-makes the last one's 3-D points at every depth from its stored stereo pair;
:class:`Resume` then relocalises each new frame against it (:func:`relocalise`) until one succeeds (that
frame becomes a keyframe with a straight-line odometry edge) or ``max_failed_frames`` usable frames failed
(a new chain starts: the map is split). :func:`resume_status` words what happened for ``mopp/slam/status``.

Why not the tracker's own relocalisation (``Tracker._relocalise``): that one recovers from a few lost frames
with a motion prior (the predicted pose gates the result, single-scale ORB against the tracker's reference).
After a restart there is no prior: the gap is unknown (metres to tens of metres), so this one describes the
query at several scales and verifies with the loop closer's geometric check instead of a motion gate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from services.slam.keyframes import Keyframe
from services.slam.loop_closing import KeyframeFormatError, LoopConfig, validate_keyframe, verify_loop_geometry
from services.slam.options import DEFAULT_MAX_FAILED_FRAMES
from services.slam.stereo import OrbExtractor, StereoConfig, StereoFeatures, extract_stereo_features
from services.slam.tracking import Tracker, TrackerConfig, TrackingState
from shared.camera import StereoCamera
from shared.messages import KeyframeEvent, SlamStatus

__all__ = ["Relocalisation", "Resume", "ResumeConfig", "ResumeError", "ResumeStep", "ResumingSystem", "prepare_resume",
           "relocalise", "resume_status"]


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

    max_failed_frames: int = DEFAULT_MAX_FAILED_FRAMES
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


class _ResumingConfig(Protocol):
    tracker: TrackerConfig
    resume: ResumeConfig


class ResumingSystem(Protocol):
    """What a resume needs of the SLAM system: its tracker, camera and configuration, and a way to add a
    keyframe. :class:`services.slam.system.SlamSystem` is one; this module does not import it (the system
    imports this module: the dependency points one way)."""

    tracker: Tracker
    camera: StereoCamera
    config: _ResumingConfig

    def insert_keyframe(self, index: int, timestamp: float, pose: np.ndarray, features: StereoFeatures, left: Any,
                        reason: str, *, chain: bool = True, distance: float | None = None) -> Keyframe: ...


def prepare_resume(system: ResumingSystem, keyframes: list[Keyframe], last_left: np.ndarray | None,
                   last_right: np.ndarray | None) -> Resume:
    """Check the stored ``keyframes`` and make the :class:`Resume` of ``system`` (see SlamSystem.restore)."""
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
            problem = None if image is None else system.tracker.image_problem(image)
            if problem is not None:
                raise ResumeError(f"last keyframe's {side} image cannot be used: {problem}")
        disparity = np.zeros(len(last.keypoints), np.float32)
        system.tracker.set_reference(last.pose, StereoFeatures(last.keypoints, last.descriptors,
                                                               last.points_cam, disparity), last_left)
        if last_right is not None:
            every = extract_stereo_features(last_left, last_right, system.camera, system.tracker.extractor,
                                            system.config.resume.stereo)
            if len(every) > len(last.points_cam):
                anchor = Keyframe(last.id, last.frame_index, last.timestamp, last.pose, every.keypoints,
                                  every.descriptors, every.points_cam, last.thumbnail, last.distance,
                                  last.prev_id, dict(last.extra))
    return Resume(anchor)


@dataclass
class ResumeStep:
    """What one frame of a resume gave: a keyframe (the map continues or is split) or a failure."""

    keyframe: Keyframe | None
    state: TrackingState
    pose: np.ndarray
    inliers: int
    warnings: list[str]


@dataclass
class Resume:
    """A restored system that has not yet found its place: relocalise against ``anchor`` (the last keyframe)."""

    anchor: Keyframe
    failures: int = 0

    def step(self, system: ResumingSystem, index: int, timestamp: float, left: Any, right: Any) -> ResumeStep:
        """A frame after a restore: relocalise against the last keyframe, or count a failure."""
        resume, limit, anchor = self, system.config.resume.max_failed_frames, self.anchor
        problem = system.tracker.image_problem(left) or system.tracker.image_problem(right)
        keyframe, state, inliers, pose, warnings = None, TrackingState.LOST, 0, anchor.pose, []
        if problem is None:
            found = relocalise(left, anchor, system.tracker.extractor, system.camera.K, system.config.resume)
            why = found.reason
            if found.pose is not None:
                features = system.tracker.stereo_features(left, right)
                if len(features) >= system.config.tracker.min_reinit_points:
                    gap = float(np.linalg.norm(found.pose[:3, 3] - anchor.pose[:3, 3]))
                    system.tracker.set_reference(found.pose, features, left)
                    keyframe = system.insert_keyframe(index, timestamp, found.pose, features, left, "resumed",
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
                outcome = system.tracker.initialise(left, right, anchor.pose)
                if outcome.reinitialised:
                    keyframe = system.insert_keyframe(index, timestamp, outcome.pose, outcome.features, left,
                                                      "new_chain", chain=False)
                    keyframe.extra.update(map_split=True, after=anchor.id)
                    state, pose = TrackingState.RECOVERED, outcome.pose
                    warnings.append(f"map split: no relocalisation in {resume.failures} frames; a new chain "
                                    f"starts at keyframe {keyframe.id} with no edge to keyframe {anchor.id} "
                                    "(its pose is a guess until a loop joins the two parts)")
        return ResumeStep(keyframe, state, np.array(pose, dtype=np.float64), inliers, warnings)


def resume_status(kf: Keyframe, prev: KeyframeEvent | None) -> SlamStatus | None:
    """After a restart: how the map was continued (straight-line edge) or that it is split; None otherwise."""
    reason = kf.extra.get("reason")
    if reason == "resumed" and prev is not None:
        return SlamStatus(kf.frame_index, "resumed", (
            f"SLAM was down between frames {prev.frame_index} and {kf.frame_index}: relocalised against "
            f"keyframe {prev.id}; edge {prev.id} -> {kf.id} gets the straight-line distance "
            f"{kf.distance:.2f} m (the path driven meanwhile is unknown)"))
    if reason == "new_chain" and kf.extra.get("map_split"):
        return SlamStatus(kf.frame_index, "map_split", (
            f"SLAM could not relocalise against keyframe {kf.extra.get('after')} after a restart: keyframe "
            f"{kf.id} (frame {kf.frame_index}) starts a new chain with no edge to the earlier map"))
    return None
