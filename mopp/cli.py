"""The ``mopp`` command: one thin entry point over the services and tools.

Each sub-command is a ``main(argv) -> int`` in the module that owns it; this file only
dispatches. Imports are lazy, here and in the command modules: a command loads only what it uses
(``mopp pareto`` needs neither Zenoh nor torch, ``mopp status`` not torch), which is most of a short
command's run time.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time

from mopp.options.vocabulary import DEFAULT_ROUTES  # rows of the plan table unless --all-routes

# name -> (module, function, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("mopp.demo", "main", "end-to-end demo on the embedded synthetic town"),
    "up": ("mopp.cli", "up_main", "start the router and the services, supervise them"),
    "status": ("mopp.cli", "status_main", "list the live services and their counters"),
    "plan": ("mopp.cli", "plan_main", "ask the planner for the Pareto-optimal paths"),
    "router": ("shared.router", "main", "run the Zenoh router"),
    "planner": ("services.planner.service", "main", "run the planner service"),
    "detector": ("services.detector.service", "main", "run the detector service"),
    "slam": ("services.slam.service", "main", "run the SLAM service (with --kitti: slam-offline)"),
    "slam-offline": ("mopp.slam_offline", "main", "offline SLAM over a recorded source: trajectory, edges"),
    "replay": ("services.replay.service", "main", "publish a recorded source (KITTI, EuRoC, ROS 2 bag) on the bus"),
    "ros2cam": ("services.ros2cam.service", "main", "a live ROS 2 stereo camera (rmw_zenoh) as the source"),
    "fleet": ("services.fleet.service", "main", "merge several vehicles' maps into mopp/fleet (docs/fleet.md)"),
    "synth": ("mopp.synth.cli", "main", "render the synthetic town as a KITTI sequence"),
    "detect": ("mopp.detect", "main", "detect vehicles in image files"),
    "pareto": ("mopp.pareto_cli", "main", "Pareto paths on an edges.csv file, offline"),
    "plot": ("mopp.plot", "main", "draw the map, the Pareto paths and the front"),
    "export": ("mopp.export", "main", "the map and plans as GeoJSON or GraphML"),
    "web": ("mopp.web.server", "main", "live map and planning page in the browser (loopback)"),
    "foxglove": ("mopp.foxglove_bridge", "main", "Foxglove WebSocket bridge (images, poses, map, paths)"),
    "record": ("mopp.record", "main", "record the bus's channels into an MCAP file"),
    "ros2": ("mopp.ros2", "main", "publish plans and the map as ROS 2 topics over rmw_zenoh"),
}

# name -> "module:function" making the command's whole parser from light modules only: ``mopp NAME --help``
# builds it without importing the command (numpy, Zenoh, torch, OpenCV), and the command itself parses with
# the same function, so the help cannot drift from what is accepted. Commands not listed here are light
# already (their module imports nothing heavy before parse_args).
PARSERS: dict[str, str] = {
    "planner": "services.planner.options:parser",
    "detector": "services.detector.options:parser",
    "slam": "services.slam.options:parser",
    "replay": "services.replay.options:parser",
    "ros2cam": "services.ros2cam.options:parser",
    "fleet": "services.fleet.options:parser",
    "up": "mopp.options.up:build_parser",
    "plan": "mopp.options.plan:build_parser",
    "demo": "mopp.options.demo:build_parser",
    "slam-offline": "mopp.options.slam_offline:build_parser",
    "synth": "mopp.options.synth:build_parser",
    "pareto": "mopp.options.pareto:build_parser",
    "export": "mopp.options.export:build_parser",
    "web": "mopp.options.web:build_parser",
    "foxglove": "mopp.options.foxglove:build_parser",
    "record": "mopp.options.record:build_parser",
    "ros2": "mopp.options.ros2:build_parser",
    "router": "shared.router:build_parser",
}
HELP_FLAGS = ("-h", "--help")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-V", "--version"):
        print(f"mopp {version()}")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: mopp [--version] COMMAND [options]   (mopp COMMAND --help for its options)\n\ncommands:")
        for name, (_, _, text) in COMMANDS.items():
            print(f"  {name:<13} {text}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "slam" and ("--kitti" in rest or "--source" in rest):  # the service takes no dataset: offline SLAM
        name = "slam-offline"
    if name in COMMANDS:
        module, function, _ = COMMANDS[name]
    else:
        print(f"mopp: unknown command {name!r}; run 'mopp --help' for the list", file=sys.stderr)
        return 2
    if name in PARSERS and any(flag in rest for flag in HELP_FLAGS):
        code = help_only(name, rest)
        if code is not None:
            return code
    return int(getattr(importlib.import_module(module), function)(rest) or 0)


def help_only(name: str, rest: list[str]) -> int | None:
    """``mopp NAME ... --help`` from the command's light parser: argparse prints the help (or the usage
    error that comes first, as the command would) and exits; its exit code. None when the arguments parse
    without asking for help (``--help`` was a value, after ``--``): then the command runs."""
    owner, function = PARSERS[name].split(":")
    parser = getattr(importlib.import_module(owner), function)()
    try:
        parser.parse_args(rest)
    except SystemExit as exc:
        return int(exc.code or 0)
    return None


def version() -> str:
    """The installed package's version (pyproject.toml), or "unknown" outside an install."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as package_version

    try:
        return package_version("mopp")
    except PackageNotFoundError:
        return "unknown (not installed)"


# --- mopp up --------------------------------------------------------------------------------------


def up_main(argv: list[str]) -> int:
    """Start the router and the services as OS processes, supervise them until Ctrl-C."""
    started: list = []  # the supervisor, once made: stopped here when Ctrl-C comes before the loop's handler
    try:
        return _up_main(argv, started)
    except KeyboardInterrupt:  # Ctrl-C while the imports run, before the event loop handles SIGINT
        for supervisor in started:
            supervisor.stop_all()
        print("mopp up: interrupted while starting; stopping", file=sys.stderr, flush=True)
        return 130


def _up_main(argv: list[str], started: list) -> int:
    from mopp.options.up import build_parser as build_up_parser
    from mopp.supervisor import Supervisor
    from shared.keys import KeySpace
    from shared.log import setup_logging
    from shared.runtime import run_async

    parser = build_up_parser()
    args = parser.parse_args(argv)
    if args.endpoint:
        print("mopp up: --endpoint is deprecated; use --listen (or --connect) like every other command",
              file=sys.stderr)
    log = setup_logging("up")
    env = dict(os.environ, **({"MOPP_STATE_DIR": args.state_dir} if args.state_dir else {}))
    names = [n.strip() for n in args.services.split(",") if n.strip()]
    try:
        supervisor = Supervisor.for_services(names, up_endpoint(args), log, restart=not args.no_restart,
                                             log_dir=args.log_dir, env=env,
                                             extra_args={"replay": replay_args(args, names),
                                                         "ros2cam": ros2cam_args(args, names),
                                                         "planner": ["--replica"] if args.replica else []},
                                             keys=KeySpace(args.namespace))
    except ValueError as exc:
        print(f"mopp up: {exc}", file=sys.stderr)
        return 2
    started.append(supervisor)
    return run_async(_up(supervisor, args.timeout))


def up_endpoint(args: argparse.Namespace) -> str:
    """The one endpoint of the stack: where its router listens and the services connect (``--listen`` or
    ``--connect``, the same here; ``--endpoint`` is the old spelling)."""
    from shared.config import DEFAULT_ROUTER

    given = [*(args.listen or []), *(args.connect or []), *([args.endpoint] if args.endpoint else [])]
    return given[0].split(",")[0].strip() if given else DEFAULT_ROUTER


def replay_args(args: argparse.Namespace, names: list[str]) -> list[str]:
    """The replay's dataset as its configuration; it waits for the consumers this stack starts, and keeps
    serving after the last frame, so a supervisor that restarts what exits does not replay it again."""
    consumers = ",".join(n for n in names if n in ("slam", "detector"))
    extra = ["--keep-serving", "--no-progress", "--wait-for", consumers, "--router-timeout", "-1"]
    for flag, value in (("--source", args.source), ("--kitti", args.kitti), ("--sequence", args.sequence),
                        ("--rate", args.rate)):
        if value is not None:
            extra += [flag, str(value)]
    return extra


def ros2cam_args(args: argparse.Namespace, names: list[str]) -> list[str]:
    """The live camera's topics; it waits for the consumers this stack starts (a live camera never ends, so
    a supervisor restarting it is harmless).

    >>> ros2cam_args(argparse.Namespace(left_topic="/l/image", right_topic=None, compressed=True), ["slam", "ros2cam"])
    ['--wait-for', 'slam', '--left-topic', '/l/image', '--compressed']
    """
    extra = ["--wait-for", ",".join(n for n in names if n in ("slam", "detector"))]
    for flag, value in (("--left-topic", args.left_topic), ("--right-topic", args.right_topic)):
        if value is not None:
            extra += [flag, value]
    return extra + (["--compressed"] if args.compressed else [])


async def _up(supervisor, timeout: float) -> int:
    import asyncio
    import contextlib
    import signal

    from mopp.supervisor import StartupError

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    # The preflight may wait 5 s for a router (--connect): a Ctrl-C or SIGTERM meanwhile stops it at once.
    checking = asyncio.ensure_future(supervisor.preflight())
    stopping = asyncio.ensure_future(stop.wait())
    await asyncio.wait({checking, stopping}, return_when=asyncio.FIRST_COMPLETED)
    stopping.cancel()
    if not checking.done():
        checking.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await checking
        print("mopp up: interrupted while checking the bus; nothing was started", file=sys.stderr, flush=True)
        return 130
    try:
        checking.result()
    except StartupError as exc:
        print(f"mopp up: {exc}", file=sys.stderr, flush=True)
        return 2
    supervisor.start_all()
    try:
        # Ctrl-C and SIGTERM stop the stack while it is still coming up, too.
        waiting = asyncio.ensure_future(supervisor.wait_alive(timeout))
        stopping = asyncio.ensure_future(stop.wait())
        await asyncio.wait({waiting, stopping}, return_when=asyncio.FIRST_COMPLETED)
        stopping.cancel()
        if not waiting.done():
            waiting.cancel()
            print("mopp up: interrupted while starting; stopping", file=sys.stderr, flush=True)
            return 130
        try:
            alive = waiting.result()
        except StartupError as exc:
            print(f"mopp up: {exc}", file=sys.stderr, flush=True)
            return 2
        for child in supervisor.children:
            state = "up" if child.name in alive else "NOT UP"
            print(f"{child.name:<10} {state:<7} pid {child.process.pid}", flush=True)
        missing = [c.name for c in supervisor.children if c.name not in alive]
        print("all services up; Ctrl-C stops them" if not missing else f"not up: {', '.join(missing)}",
              flush=True)
        while not stop.is_set():
            supervisor.check_children()
            try:
                await asyncio.wait_for(stop.wait(), 0.5)
            except TimeoutError:
                pass
        return 0 if not missing else 1
    finally:
        supervisor.stop_all()


# --- mopp status ----------------------------------------------------------------------------------


def status_main(argv: list[str]) -> int:
    from mopp.options.vocabulary import add_namespace_argument
    from shared.config import add_bus_arguments

    parser = argparse.ArgumentParser(prog="mopp status", description="List the live MOPP services.")
    add_bus_arguments(parser)
    add_namespace_argument(parser)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--timeout", type=float, default=2.0)
    args = parser.parse_args(argv)
    from shared.runtime import run_async  # after parsing: --help needs neither Zenoh nor the runtime

    return run_async(_status(args))


async def _status(args) -> int:
    from mopp.client import PlannerClient, keyspace_from_args
    from shared.bus import Bus, router_unreachable
    from shared.config import bus_config_from_args

    config = bus_config_from_args(args)
    try:
        bus = await Bus.open(config)
    except Exception as exc:
        print(f"mopp status: {router_unreachable(config, exc)}", file=sys.stderr)
        return 1
    try:
        status = await PlannerClient(bus, keyspace_from_args(args)).status(args.timeout)
    finally:
        bus.close()
    for reason in status.skipped:
        print(f"mopp status: {reason}", file=sys.stderr)
    if args.json:
        print(json.dumps({"alive": status.alive, "stats": {k: v.to_json() for k, v in status.stats.items()}},
                         indent=2))
    else:
        if not status.alive:
            print("no MOPP service is alive")
        for name in status.alive:
            stats = status.stats.get(name)
            counters = stats.summary_counters() if stats is not None else {}
            summary = ", ".join(f"{k}={v}" for k, v in sorted(counters.items()))
            print(f"{name:<10} alive   {summary}")
    return 0 if status.alive else 1


# --- mopp plan ------------------------------------------------------------------------------------


def plan_request(start: str, goal: str, objectives: str | None = None, max_paths: int | None = None,
                 by_xy: bool = False, layer: str | None = None, thin: int | None = None,
                 by_latlon: bool = False) -> dict[str, object]:
    """The plan request of ``mopp plan``'s options (shared/plan.py writes its selector). ``by_xy``: start/goal
    are map ``X,Z``; ``by_latlon``: WGS84 ``LAT,LON`` (a georeferenced map, docs/georeference.md).

    >>> plan_request("1.5,2", "3,4", by_xy=True, layer="keyframes")
    {'start_xy': '1.5,2', 'goal_xy': '3,4', 'layer': 'keyframes'}
    >>> plan_request("49.0105,8.4233", "49.011,8.424", by_latlon=True)
    {'start_latlon': '49.0105,8.4233', 'goal_latlon': '49.011,8.424'}
    """
    suffix = "_latlon" if by_latlon else "_xy" if by_xy else ""
    names = (f"start{suffix}", f"goal{suffix}")
    request = {names[0]: start, names[1]: goal, "objectives": objectives,
               "max_paths": None if max_paths is None else int(max_paths), "layer": layer,
               "thin": None if thin is None else int(thin)}
    return {name: value for name, value in request.items() if value is not None}


def format_plan_table(plan: dict, routes: int | None = DEFAULT_ROUTES) -> str:
    """The Pareto set of a plan reply as a text table: at most ``routes`` clearly different routes
    (services/planner/search/thinning.py; None: every path), one row each."""
    from services.planner.search.thinning import thin_routes

    objectives = plan.get("objectives", [])
    paths = plan.get("paths", [])
    shown_paths = paths if routes is None else [paths[i] for i in thin_routes([p["cost"] for p in paths], routes)]
    layer = plan.get("layer", "keyframes")
    lines = [f"{len(paths)} Pareto-optimal path(s) from {plan.get('start')} to "
             f"{plan.get('goal')} on the {layer} layer ({'complete' if plan.get('complete') else 'INCOMPLETE'}; "
             f"graph v{plan.get('graph', {}).get('version', '?')}, {plan.get('elapsed_ms', 0):.1f} ms)"]
    if len(shown_paths) < len(paths):
        lines.append(f"showing {len(shown_paths)} clearly different routes (each other path is within 10 % of "
                     f"one of them on every objective; --all-routes or --json for all {len(paths)})")
    header = ["#", *objectives, "segments" if layer == "places" else "nodes", "keyframes"]
    rows = []
    for i, path in enumerate(shown_paths, 1):
        cost = [f"{c:.2f}" if isinstance(c, float) and not float(c).is_integer() else f"{c:g}"
                for c in path.get("cost", [])]
        nodes = path.get("nodes", [])
        shown = " ".join(map(str, nodes))
        if len(nodes) > 16:
            head, tail = " ".join(map(str, nodes[:7])), " ".join(map(str, nodes[-7:]))
            shown = f"{head} ... ({len(nodes) - 14} more) ... {tail}"
        segments = path.get("segments")
        rows.append([str(i), *cost, str(len(segments)) if segments is not None else str(len(nodes)), shown])
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header) - 1)]
    for row in [header, *rows]:
        lines.append("  ".join(cell.rjust(w) for cell, w in zip(row, widths)) + "  " + row[-1])
    if plan.get("reason"):
        lines.append(f"note: {plan['reason']}")
    return "\n".join(lines)


def plan_main(argv: list[str]) -> int:
    from mopp.options.plan import build_parser as build_plan_parser
    from mopp.options.vocabulary import plan_ends

    parser = build_plan_parser()
    args = parser.parse_args(argv)
    args.start, args.goal = plan_ends(parser, args)
    from shared.runtime import run_async  # after parsing: --help needs neither Zenoh nor the runtime

    return run_async(_plan(args))


async def _plan(args) -> int:
    from mopp.client import PlanError, PlannerClient, keyspace_from_args
    from shared.bus import Bus, router_unreachable
    from shared.config import bus_config_from_args
    from shared.plan import ReplyError

    config = bus_config_from_args(args)
    request = plan_request(args.start, args.goal, args.objectives, args.max_paths, args.xy, layer=args.layer,
                           thin=args.thin, by_latlon=args.latlon)
    try:
        bus = await Bus.open(config)
    except Exception as exc:
        print(f"mopp plan: {router_unreachable(config, exc)}", file=sys.stderr)
        return 1
    client = PlannerClient(bus, keyspace_from_args(args), timeout_s=args.timeout, plan_timeout_s=args.timeout)
    graph = None
    try:
        started = time.perf_counter()
        plan = await client.plan(request)
        if args.plot:
            graph = await client.graph()
    except (PlanError, ReplyError) as exc:
        print(f"mopp plan: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.close()
    if args.json:
        # the reply as the planner sent it, whatever fields it adds (the same JSON as a raw z_get)
        print(json.dumps(plan.as_sent(), indent=2))
    else:
        print(format_plan_table(plan.to_json(), None if args.all_routes else DEFAULT_ROUTES))
        print(f"(round trip {1000 * (time.perf_counter() - started):.1f} ms)")
    if args.plot:
        from mopp.plot import draw_plan

        if graph is None:
            print("mopp plan: no graph to plot (mopp/graph did not answer)", file=sys.stderr)
            return 1
        draw_plan(graph.body, plan.to_json(), args.plot)
        print(f"picture written to {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
