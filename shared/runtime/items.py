"""The one decode-and-count loop: stored and caught-up items through their schemas.

Every service recovers its store and applies a peer's snapshot with :func:`apply_items`: an item that does
not decode is counted and skipped, never trusted.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from shared.messages import Message, MessageError, decode
from shared.store import MessageStore

# kind of item (a store slot's first part, e.g. "keyframe" of "keyframe/12") -> its schema and handler
Items = dict[str, tuple[type[Message], Callable[[Any], Any]]]


@dataclass
class Applied:
    """What :func:`apply_items` did: items handed to a handler, items that did not decode (with why)."""

    applied: int = 0
    bad: int = 0
    errors: list[str] = field(default_factory=list)

    def __iadd__(self, other: Applied) -> Applied:
        self.applied += other.applied
        self.bad += other.bad
        self.errors = (self.errors + other.errors)[-10:]
        return self


def apply_items(items: Iterable[tuple[str, bytes]], table: Items, *, unknown_is_bad: bool = True) -> Applied:
    """Decode each ``(kind, payload)`` with its schema from ``table`` and hand it to the handler.

    ``kind`` may be a whole store slot (``counts/3/4``): its first part picks the table entry. An item
    that does not decode is counted as bad and skipped, never trusted; so is one of an unknown kind when
    ``unknown_is_bad`` (a store holds only what its service wrote; a peer's snapshot may carry kinds this
    service does not need, which are skipped).

    Parameters
    ----------
    items : iterable of (str, bytes)
        Kind (or store slot) and encoded message, in the order they are to be applied.
    table : Items
        Kind -> (message class, handler).
    unknown_is_bad : bool
        Count an item of a kind the table lacks as bad (a store), or skip it silently (a peer's snapshot).

    Returns
    -------
    Applied
        How many items were handed to a handler, how many were bad, and the last ten reasons.

    Examples
    --------
    >>> from shared.messages import SlamStatus
    >>> seen = []
    >>> good = SlamStatus(7, "lost", "too few points").encode()
    >>> done = apply_items([("status", good), ("status", b"junk"), ("loop/1", good)],
    ...                    {"status": (SlamStatus, seen.append)})
    >>> done.applied, done.bad, [m.frame_index for m in seen]
    (1, 2, [7])
    >>> done.errors[-1]
    "unknown item 'loop/1'"
    """
    result = Applied()
    for kind, payload in items:
        entry = table.get(kind.split("/", 1)[0])
        if entry is None:
            if unknown_is_bad:
                result.bad += 1
                result.errors = (result.errors + [f"unknown item {kind!r}"])[-10:]
            continue
        cls, handler = entry
        try:
            message = decode(cls, payload)
        except MessageError as exc:
            result.bad += 1
            result.errors = (result.errors + [f"{kind}: {exc}"])[-10:]
            continue
        handler(message)
        result.applied += 1
    return result


def recover_store(store: MessageStore | None, table: Items) -> Applied:
    """Replay a service's store through ``table`` (nothing when state is kept in memory only)."""
    return Applied() if store is None else apply_items(store.items(), table)
