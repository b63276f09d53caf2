"""``mopp up``: start the router and the services as separate OS processes and supervise them.

Each child is an ordinary ``python -m <module>`` process. The supervisor waits until each has
declared its liveliness token, reports who came up, restarts a child that dies with an
exponential backoff (the event is logged), and on Ctrl-C/SIGTERM stops them all in reverse order
(SIGTERM, then SIGKILL after a grace period). Children get PR_SET_PDEATHSIG so that they never
outlive a supervisor killed with -9.

Before anything starts, :meth:`Supervisor.preflight` checks the endpoint: a router is started only
on an address that resolves and a port nobody holds (a second ``mopp up`` on a taken port is
refused, never quietly joined to the first stack's bus), and a service is started only if no
service of that name is alive in its namespace already: MOPP runs one instance of each service per
namespace (two planners would both answer ``<namespace>/plan`` and a client would keep one reply at random).

Every child gets the supervisor's ``--namespace``: two stacks with two namespaces share one router (the
second one started without ``router`` in its services; the router declares its token in each namespace it
is given). The supervisor is a tool: it names the services by module, so it lives above them.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from mopp.options.up import SERVICE_MODULES
from shared.bus import Bus
from shared.config import BusConfig
from shared.keys import DEFAULT, KeySpace, service_of_alive_key
from shared.log import fields


class StartupError(RuntimeError):
    """The stack cannot start as asked; the message names the endpoint or service and why."""


def endpoint_address(endpoint: str) -> tuple[str, str, int] | None:
    """(protocol, host, port) of a TCP/UDP-based Zenoh locator, or None for other kinds (unix sockets)."""
    protocol, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    if protocol not in ("tcp", "udp", "tls", "quic", "ws") or ":" not in address:
        return None
    host, _, port = address.rpartition(":")
    try:
        return protocol, host.strip("[]"), int(port)
    except ValueError:
        raise StartupError(f"endpoint {endpoint}: port {port!r} is not a number") from None


def check_can_listen(endpoint: str) -> None:
    """Raise StartupError unless a router could listen on ``endpoint`` now (host resolves, port free)."""
    parsed = endpoint_address(endpoint)
    if parsed is None:
        return
    protocol, host, port = parsed
    kind = socket.SOCK_DGRAM if protocol in ("udp", "quic") else socket.SOCK_STREAM
    try:
        family, _, _, _, address = socket.getaddrinfo(host, port, type=kind)[0]
    except socket.gaierror as exc:
        raise StartupError(f"cannot start the router on {endpoint}: host {host!r} does not resolve "
                           f"({exc.strerror})") from None
    with socket.socket(family, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT left by a past run is fine
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == 98:  # EADDRINUSE
                raise StartupError(
                    f"cannot start the router on {endpoint}: the port is already in use (another program, "
                    "or another MOPP stack). Stop it, choose another --listen endpoint, or leave 'router' out of "
                    "--services to join the router that listens there") from None
            raise StartupError(f"cannot start the router on {endpoint}: {exc.strerror}") from None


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
    keys: KeySpace = DEFAULT  # the namespace of the stack: its children's, and the one it watches

    @classmethod
    def for_services(cls, names: list[str], endpoint: str, log: logging.Logger,
                     extra_args: dict[str, list[str]] | None = None, keys: KeySpace = DEFAULT,
                     **kwargs) -> Supervisor:
        extra_args = extra_args or {}
        children = []
        for name in names:
            if name not in SERVICE_MODULES:
                raise ValueError(f"unknown service {name!r}; choose from {', '.join(SERVICE_MODULES)}")
            bus_flag = ["--listen", endpoint] if name == "router" else ["--connect", endpoint]
            argv = [sys.executable, "-m", SERVICE_MODULES[name], *bus_flag, "--namespace", keys.namespace,
                    *extra_args.get(name, [])]
            children.append(Child(name, argv))
        return cls(children, endpoint, log, keys=keys, **kwargs)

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

    def _bus_config(self, connect_timeout_ms: int) -> BusConfig:
        # With a secured router (ZENOH_CONFIG), the supervisor needs the same credentials as its children.
        return BusConfig(connect=[self.endpoint], connect_timeout_ms=connect_timeout_ms,
                         config_file=self.env.get("ZENOH_CONFIG"))

    async def preflight(self, timeout: float = 5.0) -> None:
        """Refuse, with a StartupError, what would run a broken or doubled stack (see the module doc)."""
        names = [c.name for c in self.children]
        if "router" in names:
            check_can_listen(self.endpoint)
            return
        bus = None
        deadline = time.monotonic() + timeout
        while bus is None and time.monotonic() < deadline:
            bus = await _open_bus(self._bus_config(1000))
        if bus is None:
            raise StartupError(f"no router answers on {self.endpoint} (start one with --services router,...)")
        try:
            alive = {service_of_alive_key(k) for k in await bus.alive_keys(self.keys.alive_pattern, 1.0)}
        finally:
            bus.close()
        # A planner started with --replica joins the one alive on purpose (docs/mesh.md, "Planner replicas").
        replicas = {c.name for c in self.children if "--replica" in c.argv}
        doubled = sorted(alive & (set(names) - replicas))
        if doubled:
            raise StartupError(f"{', '.join(doubled)} already alive on the bus at {self.endpoint} in namespace "
                               f"{self.keys.namespace}: MOPP runs one of each service per namespace ('mopp status' "
                               "lists them; give this stack its own --namespace)")

    def _router_failure(self) -> str | None:
        """Why the router child died before coming up, or None while it runs (it is not restarted then)."""
        router = next((c for c in self.children if c.name == "router"), None)
        if router is None or router.process is None or router.running():
            return None
        where = f"; its log: {os.path.join(self.log_dir, 'router.log')}" if self.log_dir else ""
        return f"the router exited with code {router.process.returncode} before it was up on {self.endpoint}{where}"

    async def wait_alive(self, timeout: float = 60.0) -> set[str]:
        """Wait until every child's liveliness token is seen (or the timeout); return who is alive.

        Raises StartupError at once when the router child dies before it is up: the other
        services could never join, and restarting it would only crash-loop.
        """
        wanted = {c.name for c in self.children}
        deadline = time.monotonic() + timeout
        bus = None
        while bus is None and time.monotonic() < deadline:
            if failure := self._router_failure():
                raise StartupError(failure)
            bus = await _open_bus(self._bus_config(1000))
            if bus is None:
                self.check_children()
                await asyncio.sleep(0.2)
        if bus is None:
            return set()
        try:
            alive: set[str] = set()
            while time.monotonic() < deadline:
                if "router" not in alive and (failure := self._router_failure()):
                    raise StartupError(failure)
                alive = {service_of_alive_key(k) for k in await bus.alive_keys(self.keys.alive_pattern, 1.0)}
                if wanted <= alive:
                    break
                self.check_children()
                await asyncio.sleep(0.2)
            return alive & wanted
        finally:
            bus.close()

    def stop_all(self, grace_s: float = 8.0) -> None:
        for child in reversed(self.children):
            if child.running() and child.process is not None:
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


async def _open_bus(config: BusConfig) -> Bus | None:
    """Open a session, or None when no router answers within ``config.connect_timeout_ms``.

    zenoh.open blocks in native code. It runs on a thread of its own rather than the loop's
    executor, and the callers keep the connect timeout short (1 s), so that a Ctrl-C or a deadline
    waits at most that long; the thread is not a daemon because the interpreter aborts at exit
    when a daemon thread is still inside zenoh.
    """
    loop = asyncio.get_running_loop()
    opened: asyncio.Future = loop.create_future()

    def work() -> None:
        result: zenoh.Session | Exception
        try:
            result = zenoh.open(config.to_zenoh())
        except Exception as exc:  # noqa: BLE001 - any failure to open means "no router yet"
            result = exc
        try:
            loop.call_soon_threadsafe(_settle, opened, result)
        except RuntimeError:  # the loop is gone already
            _close_late(result)

    threading.Thread(target=work, name="zenoh-open").start()
    try:
        result = await asyncio.shield(opened)
    except asyncio.CancelledError:
        opened.cancel()  # _settle then closes the session when it arrives
        raise
    return Bus(result, loop) if isinstance(result, zenoh.Session) else None


def _settle(opened: asyncio.Future, result: object) -> None:
    if opened.done():  # the waiter was cancelled (Ctrl-C): nobody will use this session
        _close_late(result)
    else:
        opened.set_result(result)


def _close_late(result: object) -> None:
    if isinstance(result, zenoh.Session):
        result.close()
