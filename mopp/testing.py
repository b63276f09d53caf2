"""A real MOPP stack for tests and benchmarks: router + services as OS processes on a free port.

Built on the product's own Supervisor, so the tests exercise what ``mopp up`` runs. It lives in the
package (not under ``tests/``) so that ``bench/`` can use it without editing ``sys.path``.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TypeVar

from mopp.client import PlannerClient
from mopp.supervisor import Supervisor
from shared.bus import Bus, BusReply
from shared.config import BusConfig
from shared.keys import DEFAULT, KeySpace

T = TypeVar("T")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picked it)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Stack:
    """Processes of one test; ``call`` runs a coroutine with a client Bus connected to them."""

    def __init__(self, services: list[str], endpoint: str, log_dir: Path,
                 extra_args: dict[str, list[str]] | None = None, env: dict[str, str] | None = None,
                 keys: KeySpace = DEFAULT) -> None:
        self.endpoint = endpoint
        self.log_dir = log_dir
        self.keys = keys  # the stack's namespace: every service gets it, its router declares itself there
        child_env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint, **(env or {}))
        self.supervisor = Supervisor.for_services(services, endpoint, logging.getLogger("test.stack"),
                                                  extra_args=extra_args, env=child_env, restart=False,
                                                  log_dir=str(log_dir), keys=keys)

    def start(self, timeout: float = 60.0) -> set[str]:
        self.supervisor.start_all()
        alive = asyncio.run(self.supervisor.wait_alive(timeout))
        missing = {c.name for c in self.supervisor.children} - alive
        if missing:
            self.stop()
            raise RuntimeError(f"services not up after {timeout} s: {sorted(missing)}\n{self.logs()}")
        return alive

    def stop(self) -> None:
        self.supervisor.stop_all()

    def child(self, name: str):
        return next(c for c in self.supervisor.children if c.name == name)

    def logs(self, name: str | None = None) -> str:
        files = [self.log_dir / f"{name}.log"] if name else sorted(self.log_dir.glob("*.log"))
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')}" for f in files if f.exists())

    def call(self, work: Callable[[Bus], Awaitable[T]]) -> T:
        async def run() -> T:
            bus = await Bus.open(BusConfig(connect=[self.endpoint], connect_timeout_ms=5000))
            try:
                return await work(bus)
            finally:
                bus.close()

        return asyncio.run(run())

    def get(self, selector: str, timeout: float = 10.0, **kwargs) -> list[BusReply]:
        return self.call(lambda bus: bus.get(selector, timeout=timeout, **kwargs))


    # --- the planner client (mopp/client.py) over a fresh session ------------------------------

    def with_client(self, work: Callable[[PlannerClient], Awaitable[T]]) -> T:
        return self.call(lambda bus: work(PlannerClient(bus, self.keys)))

    def plan(self, request: dict[str, object], timeout: float = 30.0) -> dict:
        """The planner's JSON reply to ``request``, as it sent it; raises mopp.client.PlanError."""
        reply = self.with_client(lambda client: client.plan(request, timeout_s=timeout))
        return reply.as_sent()

    def graph(self, timeout: float = 10.0) -> dict | None:
        """The planner's map (None: no planner answered)."""
        reply = self.with_client(lambda client: client.graph(timeout_s=timeout))
        return None if reply is None else reply.body

    def stats(self, service: str, timeout: float = 5.0) -> dict:
        """The JSON counters one service answers (an empty dict when it did not)."""
        replies = self.with_client(lambda client: client.stats(service, timeout_s=timeout))
        return replies[service].to_json() if service in replies else {}


async def open_bus(endpoint: str) -> Bus:
    """A client session on ``endpoint`` (5 s to find the router)."""
    return await Bus.open(BusConfig(connect=[endpoint], connect_timeout_ms=5000))


def wait_for_line(process, text: str, max_lines: int = 50) -> str:
    """Read the process's output until a line containing ``text``; on failure, kill it and show its output."""
    seen = []
    for _ in range(max_lines):
        line = process.stdout.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return line
    process.kill()
    raise AssertionError(f"never printed {text!r}:\n{''.join(seen)}{process.stdout.read()}")


def slowness() -> float:
    """How much slower than a quiet machine a process runs now: the runnable processes per core, at least 1.

    A deadline in a test that waits for real processes is scaled by it: with 8 runnable processes on 2 cores a
    service gets about a quarter of a core, and a start-up that takes 3 s on a quiet machine takes 12. The
    1-minute load average counts the runnable processes (Linux: and those in uninterruptible sleep).

    >>> slowness() >= 1.0
    True
    """
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available on this platform: assume quiet
        return 1.0
    return max(1.0, load / (os.cpu_count() or 1))
