"""The merged pose graph of the fleet: every vehicle's keyframes, their own loops, and the inter-vehicle
loops, optimised in gtsam with graduated non-convexity (GNC, Yang et al. 2020, as Kimera-Multi does).

One graph per fragment (fragments.py): a fragment of one vehicle is that vehicle's map as it published it;
a fragment of several is optimised together:

- **Anchor.** The fragment's first vehicle's first keyframe is held where that vehicle has it, so the merged
  map stays in the first vehicle's frame (and a one-vehicle fleet's map is exactly its SLAM's).
- **Each vehicle's own map** enters as between-factors of consecutive keyframes and of its own loops,
  measured from the poses it published last (already optimised by its SLAM); noise grows with the distance
  of the step as in services/slam/pose_graph.py. These are known inliers: GNC never down-weights them.
- **Inter-vehicle loops**, every verified one between two vehicles of the fragment, are the only factors
  GNC may turn off (truncated least squares loss). A wrong loop that survived verification costs far more
  than the odometry it would bend, and GNC drives its weight to 0: it is reported ``rejected`` and does not
  move the map.
- **Start.** GNC needs a start near the answer: each vehicle is moved into the fragment's frame by the
  loop with most inliers of the consistent set that joined it.

Fragments not merged with the first one are published displaced by ``FRAGMENT_OFFSET_M`` each along x, so
that no planner proximity edge can join two maps that have not met (their own frames both start at 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from services.fleet.fragments import ConsistencyConfig, Fragments, fragments, oriented
from services.fleet.verification import InterLoop
from shared.keyframe_id import label_of, labeled_id, split_id

FRAGMENT_OFFSET_M = 100_000.0


@dataclass
class VehicleTrack:
    """One vehicle's map as it published it: poses (its own ids, 4x4 in its own frame), odometry links
    (``prev[id]``: the keyframe before, None at a chain start) and its own loops ``(a, b, T_a_b)``."""

    label: str
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    prev: dict[int, int | None] = field(default_factory=dict)
    loops: list[tuple[int, int, np.ndarray]] = field(default_factory=list)

    def fleet_id(self, local: int) -> int:
        return labeled_id(self.label, local)


@dataclass(frozen=True)
class MergeConfig:
    odom_sigma_rot_min: float = 0.001
    odom_sigma_rot_per_m: float = 0.0005
    odom_sigma_trans_min: float = 0.01
    odom_sigma_trans_per_m: float = 0.02
    loop_sigma_rot: float = 0.01
    loop_sigma_trans: float = 0.2
    chain_start_sigma_trans: float = 100.0  # a chain after a tracking loss floats until a loop ties it
    chain_start_sigma_rot: float = 1.0
    inlier_weight: float = 0.5  # GNC weight above which an inter-vehicle loop counts as accepted
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)


@dataclass
class MergeResult:
    """Merged poses (fleet ids -> 4x4, in the published frame), the fragments, and the inter-vehicle loops
    the back end kept or turned off."""

    poses: dict[int, np.ndarray]
    fragments: Fragments
    accepted: list[InterLoop]
    rejected: list[InterLoop]

    def fragment_of(self, label: str) -> str:
        return self.fragments.root[label]


def _noise(sigma_rot: float, sigma_trans: float) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [sigma_trans] * 3))


def merge(tracks: dict[str, VehicleTrack], loops: list[InterLoop], config: MergeConfig = MergeConfig()) -> MergeResult:
    """Merge the vehicles' maps (module docstring). ``loops`` are verified inter-vehicle loops in fleet ids."""

    def pose_of(fleet_id: int) -> np.ndarray:
        label, local = split_id(fleet_id)
        return tracks[str(label)].poses[local]

    known = [lp for lp in loops if _known(lp, tracks)]
    groups = fragments(sorted(tracks), known, pose_of, config.consistency)
    poses: dict[int, np.ndarray] = {}
    accepted: list[InterLoop] = []
    rejected: list[InterLoop] = []
    for k, root in enumerate(groups.roots()):
        members = groups.members(root)
        inside = [oriented(lp) for lp in known if {str(label_of(lp.a)), str(label_of(lp.b))} <= set(members)]
        if len(members) == 1:
            merged, kept, dropped = _alone(tracks[root]), [], []
        else:
            merged, kept, dropped = _optimise([tracks[m] for m in members], inside, groups, pose_of, config)
        shift = np.eye(4)
        shift[0, 3] = k * FRAGMENT_OFFSET_M
        poses.update({i: shift @ p for i, p in merged.items()})
        accepted += kept
        rejected += dropped
    rejected += [lp for lp in loops if not _known(lp, tracks)]
    return MergeResult(poses, groups, accepted, rejected)


def _known(loop: InterLoop, tracks: dict[str, VehicleTrack]) -> bool:
    """Both ends are keyframes the fleet holds (a loop may arrive before a keyframe it names)."""
    for end in (loop.a, loop.b):
        label, local = split_id(end)
        if str(label) not in tracks or local not in tracks[str(label)].poses:
            return False
    return label_of(loop.a) != label_of(loop.b)


def _alone(track: VehicleTrack) -> dict[int, np.ndarray]:
    return {track.fleet_id(i): np.asarray(p, float) for i, p in track.poses.items()}


def _alignments(members: list[VehicleTrack], groups: Fragments, pose_of) -> dict[str, np.ndarray]:
    """World-from-vehicle transform of each member, walking the joins from the fragment's first vehicle."""
    world = {members[0].label: np.eye(4)}
    joins = [(pair, max(found, key=lambda lp: lp.inliers)) for pair, found in groups.joins.items()]
    changed = True
    while changed:
        changed = False
        for (first, second), loop in joins:
            # T_world_second = T_world_first @ P_first(a) @ T_a_b @ inv(P_second(b)), and the reverse
            if first in world and second not in world:
                world[second] = world[first] @ pose_of(loop.a) @ loop.T_a_b @ np.linalg.inv(pose_of(loop.b))
                changed = True
            elif second in world and first not in world:
                world[first] = world[second] @ pose_of(loop.b) @ np.linalg.inv(loop.T_a_b) @ np.linalg.inv(
                    pose_of(loop.a))
                changed = True
    return world


def _optimise(members: list[VehicleTrack], inside: list[InterLoop], groups: Fragments, pose_of,
              config: MergeConfig) -> tuple[dict[int, np.ndarray], list[InterLoop], list[InterLoop]]:
    world = _alignments(members, groups, pose_of)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    known_inliers: list[int] = []

    def add(factor) -> None:
        known_inliers.append(graph.size())
        graph.add(factor)

    for track in members:
        frame = world[track.label]
        for local in sorted(track.poses):
            values.insert(track.fleet_id(local), gtsam.Pose3(frame @ track.poses[local]))
        for local in sorted(track.poses):
            key, prev = track.fleet_id(local), track.prev.get(local)
            pose = gtsam.Pose3(frame @ track.poses[local])
            if prev is not None and prev in track.poses:
                step = np.linalg.inv(track.poses[prev]) @ track.poses[local]
                d = float(np.linalg.norm(step[:3, 3]))
                noise = _noise(config.odom_sigma_rot_min + config.odom_sigma_rot_per_m * d,
                               config.odom_sigma_trans_min + config.odom_sigma_trans_per_m * d)
                add(gtsam.BetweenFactorPose3(track.fleet_id(prev), key, gtsam.Pose3(step), noise))
            elif track is members[0] and local == min(track.poses):
                add(gtsam.PriorFactorPose3(key, pose, _noise(1e-6, 1e-6)))
            else:
                add(gtsam.PriorFactorPose3(key, pose, _noise(config.chain_start_sigma_rot,
                                                             config.chain_start_sigma_trans)))
        loop_noise = _noise(config.loop_sigma_rot, config.loop_sigma_trans)
        for a, b, T in track.loops:
            if a in track.poses and b in track.poses:
                add(gtsam.BetweenFactorPose3(track.fleet_id(a), track.fleet_id(b), gtsam.Pose3(T), loop_noise))
    first_inter = graph.size()
    loop_noise = _noise(config.loop_sigma_rot, config.loop_sigma_trans)
    for loop in inside:
        graph.add(gtsam.BetweenFactorPose3(loop.a, loop.b, gtsam.Pose3(loop.T_a_b), loop_noise))
    params = gtsam.GncLMParams()
    params.setKnownInliers(known_inliers)
    params.setLossType(gtsam.GncLossType.TLS)
    optimizer = gtsam.GncLMOptimizer(graph, values, params)
    result = optimizer.optimize()
    weights = np.asarray(optimizer.getWeights())[first_inter:]
    kept = [lp for lp, w in zip(inside, weights) if w >= config.inlier_weight]
    dropped = [lp for lp, w in zip(inside, weights) if w < config.inlier_weight]
    poses = {track.fleet_id(i): result.atPose3(track.fleet_id(i)).matrix() for track in members for i in track.poses}
    return poses, kept, dropped


__all__ = ["FRAGMENT_OFFSET_M", "MergeConfig", "MergeResult", "VehicleTrack", "merge"]
