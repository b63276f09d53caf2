"""Rebuilding the planner's map from its state file, consistently even when some rows are lost.

A row that no longer decodes is skipped (shared/store.py). Losing a keyframe row must not leave
what depended on it half in the map: the next keyframe's odometry edge would then hang from a node
that does not exist, and plans across it would answer "goal unreachable" although the road is
known. So what refers to a lost keyframe is held back (the edge from it, loops to it) and the
planner's catch-up from ``mopp/slam/graph`` restores the keyframe together with those edges.
Counts are kept: they only ever attach to an odometry edge that exists.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field

from shared.messages import EdgeCounts, GnssFix, KeyframeEvent, LoopEvent, Message, MessageError, PosesEvent, decode

STORED_KINDS: dict[str, type[Message]] = {"keyframe": KeyframeEvent, "loop": LoopEvent, "poses": PosesEvent,
                                          "counts": EdgeCounts, "gnss": GnssFix}


@dataclass
class StoredMap:
    """The decodable messages of a state file (in write order) and what had to be left out."""

    messages: list[Message] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)  # slots whose row no longer decodes
    held_back: list[str] = field(default_factory=list)  # what depended on an unreadable keyframe


def read_stored_map(items: Iterable[tuple[str, bytes]]) -> StoredMap:
    """Decode (slot, payload) rows and drop every reference to a keyframe that is not among them."""
    stored = StoredMap()
    for slot, payload in items:
        cls = STORED_KINDS.get(slot.split("/", 1)[0])
        try:
            if cls is None:
                raise MessageError(f"unknown slot {slot}")
            stored.messages.append(decode(cls, payload))
        except MessageError:
            stored.unreadable.append(slot)
    known = {m.id for m in stored.messages if isinstance(m, KeyframeEvent)}
    consistent: list[Message] = []
    for message in stored.messages:
        if isinstance(message, KeyframeEvent) and message.prev_id is not None and message.prev_id not in known:
            stored.held_back.append(f"odometry {message.prev_id}-{message.id}")
            message = dataclasses.replace(message, prev_id=None, prev_frame_index=None, distance=0.0)
        elif isinstance(message, LoopEvent) and not {message.a, message.b} <= known:
            stored.held_back.append(f"loop {message.a}-{message.b}")
            continue
        consistent.append(message)
    stored.messages = consistent
    return stored
