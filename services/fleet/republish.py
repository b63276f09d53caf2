"""The merged map in the planner's own schemas: each vehicle's messages renamed into the fleet's id space.

The fleet republishes into ``mopp/fleet`` exactly what one SLAM and one detector publish (KeyframeEvent,
LoopEvent, PosesEvent, EdgeCounts), so an unmodified planner started with ``--namespace mopp/fleet`` plans on
the merged map. Two renamings make several vehicles' messages one map's:

- **keyframe ids** carry the vehicle's label (shared/keyframe_id.py): vehicle ``b``'s keyframe 17 is
  ``labeled_id("b", 17)`` everywhere in the merged map (keyframes, loops, poses, edges, sightings);
- **frame indices** are moved into a range of their own per vehicle (``slot * FRAME_STRIDE + frame``), since
  the planner places each sighting with the pose track of all keyframes by frame index
  (services/planner/map/landmarks.py ``PoseTrack``); two vehicles' frame 120 must not be one instant.

Cross-vehicle landmarks and places then follow from the planner's own rules on the merged poses: a parked car
two vehicles passed is two sightings within the fuse radius, fused into one landmark, exactly as one vehicle's
two passes are; a street two vehicles drove gets proximity edges between their keyframes and one chain of
places. One rule for a revisit by one vehicle and by two (docs/fleet.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.keyframe_id import labeled_id
from shared.messages import MAX_FRAME_INDEX, EdgeCounts, KeyframeEvent, LoopEvent, Sighting, pose_to_list

FRAME_STRIDE = 10_000_000  # frames per vehicle: 11 days at 10 Hz; 52 labels x 1e7 stays under MAX_FRAME_INDEX
assert 53 * FRAME_STRIDE <= MAX_FRAME_INDEX


def slot(label: str) -> int:
    """1..52 for a..z, A..Z (0 is left to unlabelled frames)."""
    return (ord(label) - ord("a") + 1) if label.islower() else (ord(label) - ord("A") + 27)


def fleet_frame(label: str, frame: int) -> int:
    """A vehicle's frame index in the merged map's frame range; ValueError past ``FRAME_STRIDE`` frames."""
    if not 0 <= frame < FRAME_STRIDE:
        raise ValueError(f"frame {frame} is outside the 0..{FRAME_STRIDE - 1} a vehicle may have in a fleet map")
    return slot(label) * FRAME_STRIDE + frame


def keyframe(label: str, event: KeyframeEvent, pose: np.ndarray) -> KeyframeEvent:
    """``event`` of vehicle ``label`` as a merged-map keyframe, at merged pose ``pose``."""
    prev = None if event.prev_id is None else labeled_id(label, event.prev_id)
    prev_frame = None if event.prev_frame_index is None else fleet_frame(label, event.prev_frame_index)
    return KeyframeEvent(labeled_id(label, event.id), fleet_frame(label, event.frame_index), event.timestamp,
                         pose_to_list(pose), prev, prev_frame, event.distance, event.sequence)


def loop(label: str, event: LoopEvent) -> LoopEvent:
    """One vehicle's own loop in merged ids."""
    return LoopEvent(labeled_id(label, event.a), labeled_id(label, event.b), list(event.relative_pose),
                     event.inliers, event.distance)


def counts(label: str, event: EdgeCounts) -> EdgeCounts:
    """One vehicle's edge counts in merged ids and frames (its sightings' points too)."""
    frame = lambda f: f if f < 0 else fleet_frame(label, f)  # noqa: E731 - -1 means "not stated"
    sightings = [Sighting(s.track, s.cls, labeled_id(label, s.a), labeled_id(label, s.b),
                          [[fleet_frame(label, int(p[0])), p[1], p[2], p[3]] for p in s.points])
                 for s in event.sightings]
    return dataclasses.replace(event, a=labeled_id(label, event.a), b=labeled_id(label, event.b),
                               first_frame=frame(event.first_frame), last_frame=frame(event.last_frame),
                               sightings=sightings)


__all__ = ["FRAME_STRIDE", "counts", "fleet_frame", "keyframe", "loop", "slot"]
