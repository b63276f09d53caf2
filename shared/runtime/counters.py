"""What a service counts (:class:`Stats`) and what its state object writes to (:class:`Outbox`)."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

from shared.messages import Message


@dataclass
class Stats:
    """Counters a service reports on ``mopp/stats/<service>`` (received, rejected, dropped, ...)."""

    counters: Counter = field(default_factory=Counter)
    last_errors: list[str] = field(default_factory=list)
    started: float = field(default_factory=time.time)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def error(self, text: str) -> None:
        self.last_errors = (self.last_errors + [text])[-10:]

    def reject(self, key: str, reason: str) -> None:
        self.counters["rejected"] += 1
        self.counters[f"rejected:{key}"] += 1
        self.error(f"{key}: {reason}")

    def snapshot(self) -> dict:
        return {"uptime_s": round(time.time() - self.started, 3), "counters": dict(self.counters),
                "last_errors": list(self.last_errors)}



class Outbox(Protocol):
    """Where a state object sends its messages: the runtime's publishers, or a list in a unit test."""

    def send(self, key: str, message: Message) -> None: ...

    def has_listeners(self, key: str) -> bool: ...
