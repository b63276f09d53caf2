"""A service process from start to exit: arguments, bus, one-per-bus check, liveliness, stats, shutdown."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from collections.abc import Awaitable, Callable
from typing import Any

import zenoh

from shared.bus import Bus, Request, router_unreachable
from shared.config import BusConfig, bus_config_from_args
from shared.keys import DEFAULT, KeySpace
from shared.log import fields, setup_logging
from shared.runtime.arguments import keyspace_of, state_dir_problem
from shared.runtime.calls import call
from shared.runtime.context import ServiceContext
from shared.runtime.execute import execute
from shared.runtime.spec import ServiceSpec
from shared.runtime.tools import run_async
from shared.service_options import service_parser

Build = Callable[[ServiceContext], "ServiceSpec | Awaitable[ServiceSpec]"]
TWIN_STATS_TIMEOUT_S = 2.0  # how long a live twin has to answer its stats query (it answers in ms when alive)


class ServiceConfigError(ValueError):
    """Configuration a service cannot run with; ``mopp <service>`` prints it in one line and exits 2."""


def run_service(name: str, build: Build, argv: list[str] | None = None,
                add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                description: str | None = None,
                check: Callable[[argparse.Namespace], Any] | None = None, epilog: str | None = None,
                one_per_bus: bool = False, parser: Callable[[], argparse.ArgumentParser] | None = None) -> int:
    """Parse arguments, join the bus, build the service and run its spec until SIGINT/SIGTERM.

    ``check(args)`` runs before the bus is joined (a bad dataset is reported before anything starts);
    it raises :class:`ServiceConfigError` and may return something ``build`` finds in ``ctx.prepared``.
    With ``one_per_bus`` the service refuses to start (one line, exit code 2) while another live instance
    of it answers in its namespace (:func:`live_twin`). ``parser``, when given, makes the whole command line
    (the service's ``options.parser``, which ``mopp <name> --help`` builds without importing the service);
    otherwise it is :func:`~shared.service_options.service_parser` of the other arguments. Returns an exit code.
    """
    made = parser() if parser is not None else service_parser(name, add_arguments, description, epilog)
    args = made.parse_args(argv)
    log = setup_logging(name, args.log_level)
    try:
        problem = state_dir_problem(args)  # a file there crash-looped the planner with FileExistsError
        if problem:
            raise ServiceConfigError(problem)
        args.prepared = check(args) if check else None
    except ServiceConfigError as exc:
        print(f"mopp {name}: {exc}", file=sys.stderr, flush=True)
        return 2
    # Services wait for the router forever: start order must not matter. A finite job (the replay run by
    # hand) may set ``--router-timeout`` and fail in one line instead.
    wait_s = getattr(args, "router_timeout", None)
    config = bus_config_from_args(args, connect_timeout_ms=-1 if wait_s is None or wait_s < 0 else int(1000 * wait_s))
    return run_async(_service_main(name, build, args, config, log, one_per_bus))


async def live_twin(bus: Bus, name: str, timeout: float = TWIN_STATS_TIMEOUT_S,
                    keys: KeySpace = DEFAULT) -> dict | None:
    """The stats of another live instance of service ``name`` in namespace ``keys``, or None.

    MOPP runs one instance of each stateful service per namespace: two planners would both answer every
    plan query (Zenoh keeps one reply), two detectors would publish every edge twice. A liveliness token
    alone is no proof of a live twin: the token of a process killed with -9 lingers until the router
    notices its session is gone, and the supervisor restarts a killed service at once. So the twin must
    also answer its stats queryable within ``timeout``; a dead one cannot.
    """
    if not await bus.alive_keys(keys.alive(name), timeout=1.0):
        return None
    for reply in await bus.get(keys.stats(name), timeout=timeout):
        if not reply.ok:
            continue
        try:
            body = reply.json()
        except ValueError:
            continue
        if isinstance(body, dict) and body.get("service") == name:
            return body
    return None


def twin_refusal(name: str, twin: dict, config: BusConfig, keys: KeySpace = DEFAULT) -> str:
    """The one line a service prints when it refuses to start next to a live twin."""
    pid, uptime = twin.get("pid", "?"), twin.get("uptime_s", "?")
    return (f"mopp {name}: another {name} is already running on this bus ({config.describe()}, namespace "
            f"{keys.namespace}; pid {pid}, up {uptime} s): refusing to start a second one (one {name} per "
            "namespace; stop the other first, or give this stack its own --namespace)")


async def _first_of(*aws: Awaitable) -> None:
    tasks = [asyncio.ensure_future(a) for a in aws]
    _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()


async def _serve(ctx: ServiceContext, build: Build) -> None:
    spec = await call(build, ctx)
    await execute(ctx, spec)


async def _service_main(name: str, build: Build, args: argparse.Namespace, config: BusConfig,
                        log: logging.Logger, one_per_bus: bool = False) -> int:
    keys = keyspace_of(args)
    log.info("starting", extra=fields(bus=config.describe(), namespace=keys.namespace))
    try:
        bus = await Bus.open(config)
    except zenoh.ZError as exc:
        print(f"mopp {name}: {router_unreachable(config, exc)}", file=sys.stderr, flush=True)
        return 1
    if one_per_bus and not getattr(args, "replica", False):  # a replica (the planner's --replica) may have twins
        twin = await live_twin(bus, name, keys=keys)
        if twin is not None:
            print(twin_refusal(name, twin, config, keys), file=sys.stderr, flush=True)
            bus.close()
            return 2
    ctx = ServiceContext(name=name, bus=bus, args=args, log=log, keys=keys)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, ctx.stop.set)

    async def answer_stats(request: Request) -> None:
        request.reply_json(ctx.stats_snapshot())

    bus.serve(keys.stats(name), answer_stats)
    try:
        main_task = ctx.spawn(_serve(ctx, build), f"{name} serve")
        await _first_of(ctx.ready.wait(), ctx.stop.wait())
        if ctx.ready.is_set() and not ctx.stop.is_set():
            bus.declare_alive(keys.alive(name))
            log.info("ready")
        await ctx.stop.wait()
        with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError, Exception):
            # let the spec's close() run (it is in the serve task's finally)
            main_task.cancel()
            await asyncio.wait_for(asyncio.shield(main_task), 10)
    finally:
        log.info("stopping")
        with contextlib.suppress(Exception):
            await ctx.close()
        bus.close()
        log.info("stopped")
    return ctx.exit_code
