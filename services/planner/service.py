"""The planner service: keeps the map from SLAM and detector messages and answers plans.

Zenoh wiring only: the map is services/planner/graph.py, requests/replies requests.py, the
search pareto.py. Subscribes to keyframes, loops, optimised poses and edge counts; on start it
catches up from ``mopp/slam/graph`` and ``mopp/detector/counts`` (a late or restarted planner).
Answers ``mopp/plan`` (JSON Pareto set, ``reply_err`` for bad requests) and ``mopp/graph``.
"""

from __future__ import annotations

import argparse
import asyncio
import time

from services.planner.graph import Counts, GraphSettings, Keyframe, MapGraph
from services.planner.pareto_core import warm_up
from services.planner.recovery import read_stored_map
from services.planner.requests import PlanRequestError, parse_plan_request, plan_reply, search, search_inputs
from shared import keys
from shared.bus import Request
from shared.log import fields
from shared.messages import (
    CountsSnapshot,
    EdgeCounts,
    GraphSnapshot,
    KeyframeEvent,
    LoopEvent,
    MessageError,
    PosesEvent,
    decode,
)
from shared.runtime import ServiceContext, add_state_argument, open_store, run_service
from shared.store import MessageStore


class PlannerState:
    """The map plus the message handlers that update it (bus-free, so tests can drive it).

    With a ``store`` every message that changed the map is persisted, and :meth:`recover` rebuilds
    the map from it after a restart (``--state-dir``).
    """

    def __init__(self, settings: GraphSettings | None = None, store: MessageStore | None = None) -> None:
        self.graph = MapGraph(settings or GraphSettings())
        self.store = store
        self.held_back: list[str] = []  # set by recover()

    def _keep(self, changed: bool, slot: str, message) -> None:
        if changed and self.store is not None:
            self.store.put(slot, message)

    def on_keyframe(self, msg: KeyframeEvent, _sample=None) -> None:
        kf = Keyframe(msg.id, msg.frame_index, msg.timestamp, list(msg.pose))
        self._keep(self.graph.add_keyframe(kf, msg.prev_id, msg.distance), f"keyframe/{msg.id}", msg)

    def on_loop(self, msg: LoopEvent, _sample=None) -> None:
        self._keep(self.graph.add_loop(msg.a, msg.b), f"loop/{msg.a}/{msg.b}", msg)

    def on_poses(self, msg: PosesEvent, _sample=None) -> None:
        self._keep(self.graph.set_poses(msg.version, dict(zip(msg.ids, msg.poses))), "poses", msg)

    def on_counts(self, msg: EdgeCounts, _sample=None) -> None:
        counts = Counts(dict(msg.counts), msg.revision, msg.rule, msg.frames_processed, msg.frames_skipped,
                        tuple(msg.sightings))
        self._keep(self.graph.set_counts(msg.a, msg.b, counts), f"counts/{msg.a}/{msg.b}", msg)

    def recover(self) -> tuple[int, int]:
        """Rebuild the map from the store; returns (items applied, items that no longer decode).

        What depended on an unreadable keyframe is held back (services/planner/recovery.py); the
        catch-up from SLAM's snapshot that follows restores it.
        """
        if self.store is None:
            return 0, 0
        stored = read_stored_map(self.store.items())
        self.held_back = stored.held_back
        handlers = {KeyframeEvent: self.on_keyframe, LoopEvent: self.on_loop, PosesEvent: self.on_poses,
                    EdgeCounts: self.on_counts}
        store, self.store = self.store, None  # replaying the file must not write it back
        try:
            for message in stored.messages:
                handlers[type(message)](message)
        finally:
            self.store = store
        return len(stored.messages), len(stored.unreadable)

    def apply_graph_snapshot(self, snapshot: GraphSnapshot) -> int:
        """Replay a SLAM snapshot; returns how many items were applied (bad items are skipped)."""
        applied = 0
        for cls, items, handler in ((KeyframeEvent, snapshot.keyframes, self.on_keyframe),
                                    (LoopEvent, snapshot.loops, self.on_loop)):
            for item in items:
                try:
                    handler(decode(cls, item))
                    applied += 1
                except MessageError:
                    continue
        if snapshot.poses:
            try:
                self.on_poses(decode(PosesEvent, snapshot.poses))
                applied += 1
            except MessageError:
                pass
        return applied

    def apply_counts_snapshot(self, snapshot: CountsSnapshot) -> int:
        applied = 0
        for item in snapshot.edges:
            try:
                self.on_counts(decode(EdgeCounts, item))
                applied += 1
            except MessageError:
                continue
        return applied


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = GraphSettings()
    parser.add_argument("--no-proximity", action="store_true", help="do not add proximity edges at revisits")
    parser.add_argument("--proximity-radius", type=float, default=defaults.proximity_radius,
                        help="metres (default %(default)s)")
    parser.add_argument("--proximity-min-separation", type=float, default=defaults.proximity_min_separation,
                        help="metres of route between the two keyframes (default %(default)s)")
    parser.add_argument("--closest-to-last", action="store_true",
                        help="the reference work's edge from the last keyframe to its closest keyframe")
    add_state_argument(parser)


async def catch_up(ctx: ServiceContext, state: PlannerState) -> None:
    """Fetch what SLAM and the detector already published (for a planner started late)."""
    for key, cls, apply in ((keys.SLAM_GRAPH, GraphSnapshot, state.apply_graph_snapshot),
                            (keys.DETECTOR_COUNTS, CountsSnapshot, state.apply_counts_snapshot)):
        for reply in await ctx.bus.get(key, timeout=3.0):
            if not reply.ok:
                continue
            try:
                applied = apply(decode(cls, reply.payload))
            except MessageError as exc:
                ctx.stats.reject(key, str(exc))
                continue
            ctx.log.info("caught up", extra=fields(key=key, items=applied))


async def serve(ctx: ServiceContext) -> None:
    args = ctx.args
    settings = GraphSettings(proximity=not args.no_proximity, proximity_radius=args.proximity_radius,
                             proximity_min_separation=args.proximity_min_separation,
                             closest_to_last=args.closest_to_last)
    state = PlannerState(settings, open_store(args, "planner"))
    applied, bad = state.recover()
    if applied or bad:
        ctx.stats.count("recovered_items", applied)
        ctx.log.info("map recovered from disk", extra=fields(items=applied, unreadable=bad,
                                                             keyframes=len(state.graph.keyframes),
                                                             held_back=len(state.held_back)))
    ctx.listen(keys.SLAM_KEYFRAME, KeyframeEvent, state.on_keyframe)
    ctx.listen(keys.SLAM_LOOP, LoopEvent, state.on_loop)
    ctx.listen(keys.SLAM_POSES, PosesEvent, state.on_poses)
    ctx.listen(keys.DETECTOR_EDGE_PATTERN, EdgeCounts, state.on_counts)
    ctx.extra_stats.append(lambda: {"graph": {"version": state.graph.version, **state.graph.size()}})
    loop = asyncio.get_running_loop()

    async def answer_plan(request: Request) -> None:
        ctx.stats.count("plan_queries")
        try:
            plan_request = parse_plan_request(request.parameters, state.graph)
        except PlanRequestError as exc:
            ctx.stats.count("plan_errors")
            ctx.log.info("plan refused", extra=fields(selector=request.raw_parameters, reason=str(exc)))
            request.reply_err(str(exc))
            return
        started = time.perf_counter()
        inputs = search_inputs(state.graph, plan_request)
        # The search runs off the loop so that the planner keeps taking messages meanwhile.
        result = await loop.run_in_executor(None, search, inputs, plan_request)
        request.reply_json(plan_reply(state.graph, plan_request, result, time.perf_counter() - started))

    async def answer_graph(request: Request) -> None:
        request.reply_json(state.graph.to_json())

    ctx.bus.serve(keys.PLAN, answer_plan)
    ctx.bus.serve(keys.GRAPH, answer_graph)
    # Compile (or load from numba's cache) the search core now, not on the first user's query.
    compile_s = await loop.run_in_executor(None, warm_up)
    ctx.log.info("search core ready", extra=fields(seconds=round(compile_s, 2)))
    await catch_up(ctx, state)
    ctx.on_peer_return(("slam", "detector"), lambda: catch_up(ctx, state))
    ctx.ready.set()
    await ctx.stop.wait()


def main(argv: list[str] | None = None) -> int:
    return run_service("planner", serve, argv, add_arguments, description="Multi-objective planner service.")
