"""Catch-up: what a service re-reads from its peers' snapshot queryables at start-up, whenever a peer or the
router returns (Zenoh keeps no history: what was sent while a peer was down is fetched again), and whenever a
cheap periodic digest check finds this service's copy behind the peer's (docs/mesh.md, "A link back without a
catch-up").

Why three triggers: a liveliness put is one event, and on a mesh it can arrive while the peer's queryable is not
routed yet or while the peer is too busy to answer in time; then that catch-up brings nothing back and no second
put follows. So an unanswered catch-up after a peer's return is asked again a few times, and a service that
counts what it holds (``CatchUp.have``) compares it every few seconds with the peer's digest (``<key>?digest``:
its items counted by kind, a few dozen bytes) and catches up when it is still behind what the peer had one check
earlier: whatever the reason the items went missing.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from shared.bus import Request
from shared.keys import service_of_alive_key
from shared.log import fields
from shared.messages import MessageError, decode
from shared.runtime.calls import call
from shared.runtime.context import ServiceContext
from shared.runtime.items import Applied, apply_items
from shared.runtime.spec import CatchUp

DIGEST = "digest"  # the selector parameter that asks a snapshot queryable for its item counts only
RETRY_S = (0.5, 1.0, 2.0, 4.0)  # waits before asking again a snapshot nobody answered after a peer's return

Digest = dict[str, int]


async def catch_up(ctx: ServiceContext, item: CatchUp) -> Applied:
    """One catch-up query: bad replies are rejected, bad snapshot items counted (``bad_items``)."""
    return (await ask_snapshot(ctx, item))[0]


async def ask_snapshot(ctx: ServiceContext, item: CatchUp) -> tuple[Applied, bool]:
    """One catch-up query; also whether any peer answered it (False: nothing came back, not even an error)."""
    total = Applied()
    replies = await ctx.bus.get(item.key, timeout=item.timeout)
    for reply in replies:
        if not reply.ok:
            continue
        try:
            message = decode(item.cls, reply.payload)
        except MessageError as exc:
            ctx.stats.reject(item.key, str(exc))
            continue
        try:
            if item.items is None:
                if item.handler is not None:
                    await call(item.handler, message)
                total.applied += 1
                continue
            snapshot: Any = message  # a snapshot message (GraphSnapshot, CountsSnapshot): it has items()
            done = apply_items(snapshot.items(), item.items, unknown_is_bad=False)
        except Exception as exc:
            ctx.stats.count("handler_errors")
            ctx.stats.error(f"{item.key}: {exc!r}")
            ctx.log.exception("catch-up failed", extra=fields(key=item.key))
            continue
        total += done
        if done.bad:
            ctx.stats.count("bad_items", done.bad)
            ctx.stats.error(f"{item.key}: {done.bad} bad item(s), e.g. {done.errors[-1]}")
        ctx.log.info("caught up", extra=fields(key=item.key, items=done.applied, bad=done.bad))
    return total, any(reply.ok for reply in replies)


async def catch_up_answered(ctx: ServiceContext, item: CatchUp, waits: tuple[float, ...] = RETRY_S) -> bool:
    """Catch up, asking again after each of ``waits`` while nobody answers. True once a peer answered."""
    for wait in (*waits, None):
        if (await ask_snapshot(ctx, item))[1]:
            return True
        # The peer's liveliness came back but its queryable is not routed yet (or it is too busy to answer within
        # the timeout): the one event that triggered this would otherwise be spent for nothing.
        ctx.stats.count("catch_ups_unanswered")
        if wait is None:
            ctx.log.warning("catch-up got no answer", extra=fields(key=item.key, asked=len(waits) + 1))
            return False
        ctx.log.info("catch-up got no answer", extra=fields(key=item.key, again_in_s=wait))
        await asyncio.sleep(wait)
    return False


def on_peer_return(ctx: ServiceContext, services: tuple[str, ...], action: Callable[[], Awaitable[None]]) -> None:
    """Run ``action`` whenever one of ``services`` (or the router) declares its liveliness again, in this
    service's namespace.

    Messages sent while a peer or the router was down are lost (Zenoh keeps no history), so a
    service re-reads what it depends on from the peer's snapshot queryable when the peer returns.
    On a mesh the router's key never goes (every host's router declares ``<ns>/alive/router``), but its put
    still arrives when a far router links again: a cheap extra trigger.
    """
    watched = set(services) | {"router"}

    async def watch() -> None:
        async for change in ctx.bus.watch_alive(ctx.keys.alive_pattern):
            if change.is_put and service_of_alive_key(change.key) in watched:
                ctx.stats.count("catch_ups")
                ctx.log.info("peer returned, catching up", extra=fields(key=change.key))
                await action()

    ctx.spawn(watch(), "watch peers")


# --- the periodic digest check ----------------------------------------------------------------------


def snapshot_digest(snapshot: Any) -> Digest:
    """A snapshot's items counted by kind (``{"keyframe": 54, "loop": 2}``): what ``<key>?digest`` answers."""
    return dict(Counter(kind for kind, _ in snapshot.items()))


def answer_snapshot(make: Callable[[], Any], digest: Callable[[], Mapping[str, int]] | None = None
                    ) -> Callable[[Request], None]:
    """The queryable of a snapshot key: the whole snapshot, or with ``?digest`` its item counts by kind as JSON
    (``digest()`` when given, cheaper than building the snapshot to count it)."""

    def answer(request: Request) -> None:
        if DIGEST in request.parameters:
            request.reply_json(dict(digest() if digest is not None else snapshot_digest(make())))
        else:
            request.reply(make().encode())

    return answer


def digest_selector(key: str) -> str:
    return f"{key}{'&' if '?' in key else '?'}{DIGEST}"


def parse_digest(payload: bytes) -> Digest | None:
    """A digest reply, or None for anything else (a peer too old to know ``?digest`` answers its snapshot)."""
    import orjson

    try:
        value = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None
    if not isinstance(value, dict) or not all(isinstance(k, str) and type(n) is int for k, n in value.items()):
        return None
    return value


def shortfall(have: Mapping[str, int], digest: Mapping[str, int], allowed: Mapping[str, int]) -> Digest:
    """By kind, how many more items the peer's digest holds than this copy, beyond the ``allowed`` gap; only the
    kinds this service counts (``have``'s keys) and only those actually short.

    >>> shortfall({"keyframe": 30, "loop": 1}, {"keyframe": 54, "loop": 1, "poses": 1}, {})
    {'keyframe': 24}
    >>> shortfall({"keyframe": 53}, {"keyframe": 54}, {"keyframe": 1})
    {}
    """
    short = {kind: digest.get(kind, 0) - count - allowed.get(kind, 0) for kind, count in have.items()}
    return {kind: n for kind, n in short.items() if n > 0}


class DigestCheck:
    """Compares this service's copy with the peer's digest every ``check_s`` and catches up when it is behind.

    Behind means short of the digest of the *previous* check: what the peer held one period ago has had that long
    to arrive live, so a message still in flight never triggers a catch-up (on a busy drive the newest keyframe
    is always in flight). A gap that one catch-up did not close (a peer item this service refuses, say) is
    allowed from then on, so it cannot cost a snapshot every period.

    ``key`` is the snapshot key, ``have()`` what this service holds of it by kind, and ``catch_up()`` what to run
    when behind: the plain query of a :class:`CatchUp` (:func:`watch_and_catch_up`), or a service's own when its
    catch-up is more than one query (the fleet reads a vehicle's graph, then its place descriptors page by page).
    """

    def __init__(self, ctx: ServiceContext, key: str, have: Callable[[], Mapping[str, int]],
                 catch_up: Callable[[], Awaitable[object]], check_s: float = 5.0, timeout: float = 3.0) -> None:
        self.ctx, self.key, self.have, self.catch_up = ctx, key, have, catch_up
        self.check_s, self.timeout = check_s, timeout
        self.previous: Digest | None = None
        self.allowed: Digest = {}

    async def digest(self) -> Digest | None:
        for reply in await self.ctx.bus.get(digest_selector(self.key), timeout=self.timeout):
            if reply.ok and (digest := parse_digest(reply.payload)) is not None:
                return digest
        return None

    async def once(self) -> bool:
        """One check; True when it caught up."""
        digest = await self.digest()
        previous, self.previous = self.previous, digest
        if digest is None or previous is None:
            return False
        short = shortfall(self.have(), previous, self.allowed)
        if not short:
            return False
        self.ctx.stats.count("catch_ups_behind")
        self.ctx.log.warning("behind the peer, catching up", extra=fields(key=self.key, short=short))
        await self.catch_up()
        # what is still missing of that digest after a whole snapshot was applied is not a lost message
        still = shortfall(self.have(), previous, self.allowed)
        for kind, n in still.items():
            self.allowed[kind] = self.allowed.get(kind, 0) + n
        return True

    async def run(self) -> None:
        while True:
            await asyncio.sleep(self.check_s)
            try:
                await self.once()
            except Exception as exc:  # a check is a safety net: one that failed must not stop the service
                self.ctx.stats.count("handler_errors")
                self.ctx.log.error("digest check failed", extra=fields(key=self.key, error=repr(exc)))


def watch_and_catch_up(ctx: ServiceContext, item: CatchUp) -> None:
    """Re-run ``item`` whenever one of its peers (or the router) returns, and check its digest periodically."""
    async def again() -> None:
        if item.always_answered:
            await catch_up_answered(ctx, item)
        else:
            await catch_up(ctx, item)

    if item.peers:
        on_peer_return(ctx, item.peers, again)
    if item.have is not None and item.check_s > 0:
        check = DigestCheck(ctx, item.key, item.have, lambda: catch_up(ctx, item), item.check_s, item.timeout)
        ctx.spawn(check.run(), f"check {item.key}")
