"""``mopp up``: start the router and the services as separate OS processes and supervise them.

Each child is an ordinary ``python -m <module>`` process. The supervisor waits until each has
declared its liveliness token, reports who came up, restarts a child that dies with an
exponential backoff (the event is logged), and on Ctrl-C/SIGTERM stops them all in reverse order
(SIGTERM, then SIGKILL after a grace period). Children get PR_SET_PDEATHSIG so that they never
outlive a supervisor killed with -9.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.log import fields

# The module each service runs as; the order is the start order.
SERVICE_MODULES: dict[str, str] = {
    "router": "shared.router",
    "planner": "services.planner",
    "detector": "services.detector",
    "slam": "services.slam",
    "replay": "services.replay",
}
DEFAULT_SERVICES = ("router", "planner", "detector", "slam")


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    """One supervised process and its restart bookkeeping."""

    name: str
    argv: list[str]
    process: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0
    next_start: float = 0.0

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None


@dataclass
class Supervisor:
    """Starts, watches and stops a set of MOPP processes sharing one router endpoint."""

    children: list[Child]
    endpoint: str
    log: logging.Logger
    env: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    restart: bool = True
    log_dir: str | None = None
    max_backoff_s: float = 30.0
    events: list[str] = field(default_factory=list)

    @classmethod
    def for_services(cls, names: list[str], endpoint: str, log: logging.Logger,
                     extra_args: dict[str, list[str]] | None = None, **kwargs) -> Supervisor:
        extra_args = extra_args or {}
        children = []
        for name in names:
            if name not in SERVICE_MODULES:
                raise ValueError(f"unknown service {name!r}; choose from {', '.join(SERVICE_MODULES)}")
            bus_flag = ["--listen", endpoint] if name == "router" else ["--connect", endpoint]
            argv = [sys.executable, "-m", SERVICE_MODULES[name], *bus_flag, *extra_args.get(name, [])]
            children.append(Child(name, argv))
        return cls(children, endpoint, log, **kwargs)

    def start_child(self, child: Child) -> None:
        stdout = None
        if self.log_dir:
            os.makedirs(self.log_dir, exist_ok=True)
            stdout = open(os.path.join(self.log_dir, f"{child.name}.log"), "ab")  # noqa: SIM115 (kept by Popen)
        child.process = subprocess.Popen(child.argv, env=self.env, stdout=stdout, stderr=subprocess.STDOUT
                                         if stdout else None, preexec_fn=_die_with_parent,
                                         start_new_session=True)
        child.started_at = time.monotonic()
        self.log.info("started", extra=fields(service=child.name, pid=child.process.pid))

    def start_all(self) -> None:
        for child in self.children:
            self.start_child(child)

    def check_children(self) -> None:
        """Restart children that died (with backoff); call this periodically."""
        now = time.monotonic()
        for child in self.children:
            if child.process is None or child.running():
                if child.running() and now - child.started_at > 60:
                    child.restarts = 0  # a child that stayed up a minute starts its backoff afresh
                continue
            if child.next_start == 0.0:
                code = child.process.returncode
                delay = min(self.max_backoff_s, 0.5 * 2 ** child.restarts)
                child.next_start = now + delay
                event = f"{child.name} exited with code {code}; restarting in {delay:.1f} s"
                self.events.append(event)
                self.log.warning("child exited", extra=fields(service=child.name, code=code,
                                                              restart_in_s=round(delay, 1)))
            if self.restart and now >= child.next_start:
                child.restarts += 1
                child.next_start = 0.0
                self.start_child(child)

    async def wait_alive(self, timeout: float = 60.0) -> set[str]:
        """Wait until every child's liveliness token is seen (or the timeout); return who is alive."""
        wanted = {c.name for c in self.children}
        # With a secured router (ZENOH_CONFIG), the supervisor needs the same credentials as its children.
        bus = await Bus.open(BusConfig(connect=[self.endpoint], connect_timeout_ms=-1,
                                       config_file=self.env.get("ZENOH_CONFIG")))
        try:
            deadline = time.monotonic() + timeout
            alive: set[str] = set()
            while time.monotonic() < deadline:
                alive = {keys.service_of_alive_key(k) for k in await bus.alive_keys(keys.ALIVE_PATTERN, 1.0)}
                if wanted <= alive:
                    break
                self.check_children()
                await asyncio.sleep(0.2)
            return alive & wanted
        finally:
            bus.close()

    def stop_all(self, grace_s: float = 8.0) -> None:
        for child in reversed(self.children):
            if child.running():
                child.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in reversed(self.children):
            if child.process is None:
                continue
            try:
                child.process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.log.warning("killing", extra=fields(service=child.name))
                child.process.kill()
                child.process.wait()
        self.log.info("all stopped")
