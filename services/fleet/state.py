"""The fleet's state, bus-free: every vehicle's map as received, the place index, the verified inter-vehicle
loops, and the merged map's messages for ``mopp/fleet``.

Handlers take decoded messages (the runtime has validated them) plus the vehicle they came from; what must
go out (verify questions to owners, merged-map messages) is returned, so tests drive it without Zenoh.
Refusals (a descriptor or a relative pose the fleet does not take) are counted and logged in one line each,
and never reach the merged map.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from services.fleet import republish
from services.fleet.descriptors import PlaceRefused, place_from_message
from services.fleet.merged_graph import MergeConfig, MergeResult, VehicleTrack, merge
from services.fleet.recognition import PlaceIndex, RecognitionConfig
from services.fleet.verification import InterLoop, RelativePoseRefused, inter_loop, verify_request
from shared.keyframe_id import labeled_id
from shared.log import fields
from shared.messages import (
    CountsSnapshot,
    EdgeCounts,
    GraphSnapshot,
    KeyframeEvent,
    LoopEvent,
    PlaceDescriptor,
    PosesEvent,
    VerifyReply,
    VerifyRequest,
    pose_from_list,
    pose_to_list,
)
from shared.runtime import Stats

LABELS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"


class FleetFull(ValueError):
    """More vehicles than keyframe labels (52)."""


@dataclass(frozen=True)
class Ask:
    """A verify question for ``owner``: does its keyframe ``candidate`` show ``query``'s place?"""

    owner: str
    candidate: int  # the owner's own keyframe id
    query_vehicle: str
    query: int  # the query vehicle's own keyframe id
    request: VerifyRequest


@dataclass
class Vehicle:
    name: str
    label: str
    track: VehicleTrack
    keyframes: dict[int, KeyframeEvent] = field(default_factory=dict)
    loops: dict[tuple[int, int], LoopEvent] = field(default_factory=dict)
    edges: dict[tuple[int, int], EdgeCounts] = field(default_factory=dict)
    poses_version: int = 0


@dataclass
class Published:
    """What the merged map has sent so far (so each cycle sends only what is new or changed)."""

    keyframes: set[int] = field(default_factory=set)
    loops: set[tuple[int, int]] = field(default_factory=set)
    edges: dict[tuple[int, int], int] = field(default_factory=dict)  # edge -> revision sent
    version: int = 0


class FleetState:
    """See the module docstring."""

    def __init__(self, stats: Stats, log: logging.Logger, recognition: RecognitionConfig | None = None,
                 config: MergeConfig | None = None) -> None:
        self.stats, self.log, self.config = stats, log, config or MergeConfig()
        self.vehicles: dict[str, Vehicle] = {}
        self.index = PlaceIndex(recognition or RecognitionConfig())
        self.inter_loops: dict[tuple[int, int], InterLoop] = {}
        self.asked: set[tuple[int, int]] = set()
        self.result: MergeResult | None = None
        self.dirty = False
        self.published = Published()

    # --- vehicles ------------------------------------------------------------------------------

    def vehicle(self, name: str) -> Vehicle:
        """The vehicle ``name``, given the next free label on first sight."""
        if name not in self.vehicles:
            if len(self.vehicles) >= len(LABELS):
                raise FleetFull(f"a fleet map holds at most {len(LABELS)} vehicles; {name!r} is one too many")
            label = LABELS[len(self.vehicles)]
            self.vehicles[name] = Vehicle(name, label, VehicleTrack(label))
            self.log.info("vehicle joined", extra=fields(vehicle=name, label=label))
        return self.vehicles[name]

    def on_keyframe(self, name: str, msg: KeyframeEvent) -> None:
        v = self.vehicle(name)
        v.keyframes[msg.id] = msg
        v.track.poses[msg.id] = pose_from_list(msg.pose)
        v.track.prev[msg.id] = msg.prev_id
        self.dirty = True

    def on_loop(self, name: str, msg: LoopEvent) -> None:
        v = self.vehicle(name)
        if (msg.a, msg.b) not in v.loops:
            v.loops[(msg.a, msg.b)] = msg
            v.track.loops.append((msg.a, msg.b, pose_from_list(msg.relative_pose)))
            self.dirty = True

    def on_poses(self, name: str, msg: PosesEvent) -> None:
        v = self.vehicle(name)
        if msg.version <= v.poses_version:
            return
        v.poses_version = msg.version
        for kf_id, pose in zip(msg.ids, msg.poses):
            if kf_id in v.keyframes:
                v.track.poses[kf_id] = pose_from_list(pose)
        self.dirty = True

    def on_counts(self, name: str, msg: EdgeCounts) -> None:
        v = self.vehicle(name)
        held = v.edges.get((msg.a, msg.b))
        if held is None or msg.revision >= held.revision:
            v.edges[(msg.a, msg.b)] = msg
            self.dirty = True

    # --- place recognition and verification -------------------------------------------------

    def on_descriptor(self, name: str, msg: PlaceDescriptor) -> list[Ask]:
        """Hold the place; the verify questions its best candidates among the other vehicles raise."""
        try:
            place = place_from_message(msg, name)
        except PlaceRefused as exc:
            self.stats.reject(f"{name}/slam/descriptor", str(exc))
            self.stats.count("descriptors_refused")
            self.log.warning("descriptor refused", extra=fields(vehicle=name, reason=str(exc)))
            return []
        self.vehicle(name)
        if not self.index.add(place):
            return []
        self.stats.count("descriptors")
        asks = []
        query_id = labeled_id(self.vehicles[name].label, msg.keyframe)
        for candidate in self.index.candidates(place):
            owner = self.vehicles[candidate.vehicle]
            pair = (labeled_id(owner.label, candidate.keyframe), query_id)
            if pair not in self.asked:
                self.asked.add(pair)
                asks.append(Ask(candidate.vehicle, candidate.keyframe, name, msg.keyframe,
                                verify_request(candidate.keyframe, msg)))
        self.stats.count("verify_asked", len(asks))
        return asks

    def on_verify_reply(self, ask: Ask, reply: VerifyReply | None, error: str | None = None) -> InterLoop | None:
        """Take the owner's answer to ``ask`` (None with ``error``: no valid reply came)."""
        if reply is None:
            self.stats.count("verify_failed")
            self.stats.error(f"{ask.owner}/slam/verify: {error}")
            return None
        a = labeled_id(self.vehicles[ask.owner].label, ask.candidate)
        b = labeled_id(self.vehicles[ask.query_vehicle].label, ask.query)
        try:
            found = inter_loop(reply, ask.candidate, ask.query, a, b)
        except RelativePoseRefused as exc:
            self.stats.reject(f"{ask.owner}/slam/verify", str(exc))
            self.stats.count("relative_poses_refused")
            self.log.warning("relative pose refused", extra=fields(vehicle=ask.owner, reason=str(exc)))
            return None
        if found is None:
            self.stats.count("verify_refused")
            return None
        self.add_inter_loop(found)
        return found

    def add_inter_loop(self, loop: InterLoop) -> None:
        self.inter_loops[(loop.a, loop.b)] = loop
        self.stats.count("inter_loops")
        self.dirty = True

    # --- the merged map ----------------------------------------------------------------------

    def merge_inputs(self) -> tuple[dict[str, VehicleTrack], list[InterLoop], MergeConfig]:
        """A copy of what the merge reads, so that it can run in a worker thread while messages keep coming."""
        tracks = {v.label: VehicleTrack(v.label, dict(v.track.poses), dict(v.track.prev), list(v.track.loops))
                  for v in self.vehicles.values() if v.track.poses}
        self.dirty = False
        return tracks, list(self.inter_loops.values()), self.config

    def merge(self) -> MergeResult:
        """Merge now (in this thread) and take the result."""
        return self.take(merge(*self.merge_inputs()))

    def take(self, result: MergeResult) -> MergeResult:
        """Hold the merge ``result`` (computed from :meth:`merge_inputs`) as the merged map."""
        self.result = result
        self.stats.counters["fragments"] = len(self.result.fragments.roots())
        self.stats.counters["inter_loops_accepted"] = len(self.result.accepted)
        self.stats.counters["inter_loops_rejected"] = len(self.result.rejected)
        return self.result

    def merged_messages(self, only_new: bool = True) -> list[tuple[str, object]]:
        """``(kind, message)`` of the merged map for ``mopp/fleet``: keyframes, loops (each vehicle's own and
        the accepted inter-vehicle ones), the merged poses, edge counts. ``only_new``: what was not sent yet."""
        result = self.result or self.merge()
        out: list[tuple[str, object]] = []
        sent = self.published
        for v in self.vehicles.values():
            for kf_id in sorted(v.keyframes):
                fid = labeled_id(v.label, kf_id)
                if fid in result.poses and (not only_new or fid not in sent.keyframes):
                    out.append(("keyframe", republish.keyframe(v.label, v.keyframes[kf_id], result.poses[fid])))
                    sent.keyframes.add(fid)
            for (a, b), lp in v.loops.items():
                key = (labeled_id(v.label, a), labeled_id(v.label, b))
                if not only_new or key not in sent.loops:
                    out.append(("loop", republish.loop(v.label, lp)))
                    sent.loops.add(key)
        for lp in result.accepted:
            if not only_new or (lp.a, lp.b) not in sent.loops:
                distance = float(np.linalg.norm(lp.T_a_b[:3, 3]))
                out.append(("loop", LoopEvent(lp.a, lp.b, pose_to_list(lp.T_a_b), lp.inliers, distance)))
                sent.loops.add((lp.a, lp.b))
        ids = sorted(i for i in result.poses if i in sent.keyframes)
        if ids:
            sent.version += 1
            out.append(("poses", PosesEvent(sent.version, ids, [pose_to_list(result.poses[i]) for i in ids])))
        for v in self.vehicles.values():
            for (a, b), edge in v.edges.items():
                key = (labeled_id(v.label, a), labeled_id(v.label, b))
                if not only_new or sent.edges.get(key, -1) < edge.revision:
                    out.append(("counts", republish.counts(v.label, edge)))
                    sent.edges[key] = edge.revision
        return out

    def graph_snapshot(self) -> GraphSnapshot:
        """``mopp/fleet/slam/graph``: the whole merged map for a planner that joins late."""
        saved = self.published
        self.published = Published(version=saved.version)
        try:
            items = self.merged_messages(only_new=False)
        finally:
            self.published = saved
        poses = [m for kind, m in items if kind == "poses"]
        return GraphSnapshot([m.encode() for kind, m in items if kind == "keyframe"],
                             [m.encode() for kind, m in items if kind == "loop"],
                             PosesEvent(saved.version, poses[0].ids, poses[0].poses).encode() if poses else None)

    def graph_digest(self) -> dict[str, int]:
        """``mopp/fleet/slam/graph?digest``: what the merged map has published, by kind. Counted from what was
        sent, not from a snapshot built to count it: a ``mopp/fleet`` planner asks every few seconds, and the
        snapshot re-encodes the whole map (and would merge it first when nothing was merged yet)."""
        return {"keyframe": len(self.published.keyframes), "loop": len(self.published.loops)}

    def counts_digest(self) -> dict[str, int]:
        """``mopp/fleet/detector/counts?digest``: the edges whose counts were published."""
        return {"counts": len(self.published.edges)}

    def vehicle_graph_digest(self, name: str) -> dict[str, int]:
        """What the fleet holds of vehicle ``name``'s ``slam/graph`` items, by kind (compared with its digest)."""
        v = self.vehicles.get(name)
        return {"keyframe": len(v.keyframes) if v else 0, "loop": len(v.loops) if v else 0}

    def vehicle_counts_digest(self, name: str) -> dict[str, int]:
        """What the fleet holds of vehicle ``name``'s ``detector/counts`` items (its edges' counts)."""
        v = self.vehicles.get(name)
        return {"counts": len(v.edges) if v else 0}

    def counts_snapshot(self) -> CountsSnapshot:
        """``mopp/fleet/detector/counts``: every vehicle's edge counts in merged ids."""
        return CountsSnapshot([republish.counts(v.label, e).encode() for v in self.vehicles.values()
                               for e in v.edges.values()])

    def summary(self) -> dict:
        result = self.result
        return {"vehicles": {v.name: {"label": v.label, "keyframes": len(v.keyframes),
                                      "fragment": result.fragment_of(v.label) if result and v.label in
                                      result.fragments.root else v.label} for v in self.vehicles.values()},
                "places": len(self.index), "inter_loops": len(self.inter_loops),
                "inter_loops_rejected": [[lp.a, lp.b] for lp in result.rejected] if result else [],
                "refused": {name: self.stats.counters.get(name, 0)
                            for name in ("descriptors_refused", "relative_poses_refused", "verify_refused")},
                # messages the runtime refused before they reached the state (malformed, non-finite), per key
                "rejected": {k: n for k, n in self.stats.counters.items() if k.startswith("rejected")}}


__all__ = ["LABELS", "Ask", "FleetFull", "FleetState"]
