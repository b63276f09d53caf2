"""Calling a handler that may be a function or a coroutine function, once or periodically."""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Awaitable, Callable
from typing import Any


async def call(handler: Callable, *args) -> Any:
    """``handler(*args)``, awaited when it returns an awaitable."""
    result = handler(*args)
    return await result if inspect.isawaitable(result) else result


async def every(seconds: float, action: Callable[[], Awaitable[None] | None]) -> None:
    """Run ``action`` (a function or a coroutine function) every ``seconds``, for the life of the service."""
    while True:
        await asyncio.sleep(seconds)
        await call(action)
