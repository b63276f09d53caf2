"""The fleet service: merges every vehicle's map and republishes it in ``mopp/fleet`` (docs/fleet.md).

Wiring only: the state is state.py, the merge core descriptors.py, recognition.py, verification.py,
fragments.py, merged_graph.py, republish.py. It finds vehicles by their SLAMs' liveliness tokens
(``mopp/<v>/alive/slam``; ``--vehicles`` names some in advance), listens to each one's keyframes, loops,
poses, place descriptors and edge counts, catches up from each one's ``slam/graph``, ``slam/places`` (the
descriptors of keyframes published before the fleet came) and ``detector/counts``,
asks the owner of each recognised candidate to verify it (``mopp/<owner>/slam/verify``), and every
``--merge-interval`` seconds, when anything changed, merges and publishes the new part of the merged map with
the planner's schemas in ``mopp/fleet``, where it also answers ``slam/graph`` and ``detector/counts``.
"""

from __future__ import annotations

import asyncio
import functools

from services.fleet import options
from services.fleet.merged_graph import merge
from services.fleet.state import Ask, FleetFull, FleetState
from shared.bus import Request
from shared.keys import FLEET, KeySpace, check_namespace, vehicle_namespace, vehicle_of_key
from shared.log import fields
from shared.messages import (
    CountsSnapshot,
    EdgeCounts,
    GraphSnapshot,
    KeyframeEvent,
    LoopEvent,
    MessageError,
    PlaceDescriptor,
    PlacesSnapshot,
    PosesEvent,
    VerifyReply,
    decode,
)
from shared.runtime import (
    CatchUp,
    Listen,
    Publish,
    ServiceContext,
    ServiceSpec,
    answer_snapshot,
    catch_up,
    every,
    run_service,
)
from shared.runtime.catch_up import DigestCheck, catch_up_answered

VERIFY_TIMEOUT_S = 5.0


def root_of(namespace: str) -> str:
    """The namespace the vehicles live under: ``mopp`` for the fleet's ``mopp/fleet`` (or a plain ``mopp``)."""
    parts = namespace.split("/")
    return check_namespace("/".join(parts[:-1])) if len(parts) > 1 and parts[-1] == FLEET else namespace


async def build(ctx: ServiceContext) -> ServiceSpec:
    root = root_of(ctx.keys.namespace)
    out = KeySpace(f"{root}/{FLEET}")
    if out != ctx.keys:
        ctx.log.info("publishing the merged map", extra=fields(namespace=out.namespace))
    state = FleetState(ctx.stats, ctx.log)
    listening: set[str] = set()
    loop = asyncio.get_running_loop()

    async def ask(item: Ask) -> None:
        keys = KeySpace(vehicle_namespace(item.owner, root))
        replies = await ctx.bus.get(keys.slam_verify, payload=item.request.encode(), timeout=VERIFY_TIMEOUT_S)
        good = [r for r in replies if r.ok]
        if not good:
            state.on_verify_reply(item, None, replies[0].text() if replies else "no answer")
            return
        try:
            reply = decode(VerifyReply, good[0].payload)
        except MessageError as exc:
            ctx.stats.reject(keys.slam_verify, str(exc))
            ctx.stats.count("relative_poses_refused")
            ctx.log.warning("verify reply refused", extra=fields(vehicle=item.owner, reason=str(exc)))
            return
        found = state.on_verify_reply(item, reply)
        if found is not None:
            ctx.log.info("inter-vehicle loop verified", extra=fields(owner=item.owner, query=item.query_vehicle,
                                                                     inliers=found.inliers))

    def on_descriptor(name: str, msg: PlaceDescriptor) -> None:
        for item in state.on_descriptor(name, msg):
            ctx.spawn(ask(item), f"verify {item.owner}")

    async def join(name: str, returned: bool = False) -> None:
        """Listen to vehicle ``name`` (once) and catch up with what it published before (each time its SLAM
        appears: a vehicle whose link was down sends nothing meanwhile). ``returned``: its SLAM's liveliness just
        came back, so an unanswered snapshot query is asked again (docs/mesh.md, "A link back without a
        catch-up")."""
        keys = KeySpace(vehicle_namespace(name, root))
        if name not in listening:
            try:
                state.vehicle(name)
            except FleetFull as exc:
                ctx.log.error("vehicle refused", extra=fields(vehicle=name, reason=str(exc)))
                return
            listening.add(name)
            listen_to(name, keys)
            check_digests(name, keys)
        await catch_up_with(name, keys, returned)

    def check_digests(name: str, keys: KeySpace) -> None:
        """Every ``--check-interval`` compare what the fleet holds of ``name`` with its SLAM's and detector's
        digests, and catch up what stays behind (the graph with its place descriptors, or the counts): on a mesh a
        link can come back without any liveliness event (docs/mesh.md), and the fleet is as far from a vehicle
        as a far planner is."""
        if ctx.args.check_interval <= 0:
            return
        for key, have, again in (
                (keys.slam_graph, state.vehicle_graph_digest, catch_up_graph),
                (keys.detector_counts, state.vehicle_counts_digest, catch_up_counts)):
            check = DigestCheck(ctx, key, functools.partial(have, name), functools.partial(again, name, keys),
                                ctx.args.check_interval)
            ctx.spawn(check.run(), f"check {key}")

    def listen_to(name: str, keys: KeySpace) -> None:
        on = {kind: handler for kind, (_cls, handler) in items_of(name).items()}
        for listen in (Listen(keys.slam_keyframe, KeyframeEvent, on["keyframe"]),
                       Listen(keys.slam_loop, LoopEvent, on["loop"]), Listen(keys.slam_poses, PosesEvent, on["poses"]),
                       Listen(keys.detector_edge_pattern, EdgeCounts, on["counts"]),
                       Listen(keys.slam_descriptor, PlaceDescriptor, functools.partial(on_descriptor, name))):
            ctx.listen(listen)

    def items_of(name: str) -> dict:
        """The snapshot item kinds of vehicle ``name`` and the fleet's handlers for them."""
        return {"keyframe": (KeyframeEvent, functools.partial(state.on_keyframe, name)),
                "loop": (LoopEvent, functools.partial(state.on_loop, name)),
                "poses": (PosesEvent, functools.partial(state.on_poses, name)),
                "counts": (EdgeCounts, functools.partial(state.on_counts, name))}

    async def catch_up_with(name: str, keys: KeySpace, returned: bool = False) -> None:
        await catch_up_graph(name, keys, returned)
        await catch_up_counts(name, keys, returned)

    async def catch_up_graph(name: str, keys: KeySpace, returned: bool = False) -> None:
        """Vehicle ``name``'s graph, then its place descriptors page by page (a keyframe lost on the way took its
        descriptor with it)."""
        items = items_of(name)
        query = catch_up_answered if returned else catch_up
        await query(ctx, CatchUp(keys.slam_graph, GraphSnapshot, items=items, peers=("slam",)))
        # Places after the graph (a loop they verify names keyframes already held), page by page.
        seen = [-1]  # the last keyframe id of the pages so far (refused places count: the next page is after)

        def place(msg: PlaceDescriptor) -> None:
            seen.append(max(seen[-1], msg.keyframe))
            on_descriptor(name, msg)

        pages = dict(items, descriptor=(PlaceDescriptor, place))
        after = None
        while after != seen[-1]:
            after = seen[-1]
            await catch_up(ctx, CatchUp(f"{keys.slam_places}?after={after}", PlacesSnapshot, items=pages))

    async def catch_up_counts(name: str, keys: KeySpace, returned: bool = False) -> None:
        query = catch_up_answered if returned else catch_up
        await query(ctx, CatchUp(keys.detector_counts, CountsSnapshot, items=items_of(name), peers=("detector",)))

    async def discover() -> None:
        for name in ctx.args.vehicles:
            await join(name)
        watch = ctx.bus.watch_alive(f"{root}/*/alive/slam")
        for key in await ctx.bus.alive_keys(f"{root}/*/alive/slam"):
            if (name := vehicle_of_key(key, root)) is not None:
                await join(name)
        async for change in watch:
            name = vehicle_of_key(change.key, root)
            if change.is_put and name is not None:
                await join(name, returned=True)

    async def publish() -> None:
        if not state.dirty:
            return
        inputs = state.merge_inputs()
        try:
            result = await loop.run_in_executor(None, lambda: merge(*inputs))
        except Exception as exc:  # noqa: BLE001 - a failed merge keeps the last merged map; the service goes on
            ctx.stats.count("merge_errors")
            ctx.stats.error(f"merge: {type(exc).__name__}: {exc}")
            ctx.log.error("merge failed; keeping the last merged map", extra=fields(error=f"{type(exc).__name__}: "
                                                                                         f"{str(exc)[:200]}"))
            return
        state.take(result)
        for kind, message in state.merged_messages():
            if kind == "counts":
                ctx.send(out.detector_edge(message.a, message.b), message)
            else:
                ctx.send({"keyframe": out.slam_keyframe, "loop": out.slam_loop, "poses": out.slam_poses}[kind], message)
        ctx.stats.count("merges")

    def answer_summary(request: Request) -> None:
        request.reply_json(state.summary())

    return ServiceSpec(
        publishes={key: Publish() for key in (out.slam_keyframe, out.slam_loop, out.slam_poses,
                                              out.detector_edge_pattern)},
        answers={out.slam_graph: answer_snapshot(state.graph_snapshot, state.graph_digest),
                 out.detector_counts: answer_snapshot(state.counts_snapshot, state.counts_digest),
                 out.fleet_summary: answer_summary},
        tasks={"discover vehicles": discover,
               "merge": lambda: every(ctx.args.merge_interval, publish)})


def main(argv: list[str] | None = None) -> int:
    return run_service(options.NAME, build, argv, parser=options.parser, one_per_bus=True)
