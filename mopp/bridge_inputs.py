"""The bus inputs of a bridge (ROS 2, Foxglove): decode each sample, hand it on, refuse what is malformed.

Both bridges listen to the same kinds of messages (keyframes, poses, frames, the planner's announced plans)
and must survive a malformed one with one log line and a counter, never a traceback.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

import orjson

from shared.bus import Bus
from shared.messages import MessageError, decode
from shared.plan import PlanAnnouncement, ReplyError


def decode_input(cls: type, payload: bytes) -> object:
    """``payload`` as a ``cls`` message (announced plans are JSON; the rest msgpack schemas)."""
    if cls is PlanAnnouncement:
        return PlanAnnouncement.from_json(orjson.loads(payload))
    return decode(cls, payload)


async def pump(bus: Bus, key: str, cls: type, handler: Callable, maxsize: int,
               on_rejected: Callable[[], None], log: logging.Logger) -> None:
    """Feed every sample on ``key`` to ``handler`` (awaited when it returns a coroutine); a malformed one
    is logged in one line and counted through ``on_rejected``."""
    async for sample in bus.subscribe(key, maxsize=maxsize):
        try:
            message = decode_input(cls, sample.payload)
        except (MessageError, ReplyError, orjson.JSONDecodeError) as exc:
            on_rejected()
            log.warning("rejected message on %s: %s", sample.key, exc)
            continue
        result = handler(message)
        if asyncio.iscoroutine(result):
            await result
