"""``mopp demo``: the whole system, end to end, on the embedded synthetic town.

1. renders (or reuses, from the cache) the default synthetic sequence: a drive through a procedural
   town that revisits its streets, with parked cars and trucks;
2. starts the router, the planner, the detector and the SLAM service as separate processes;
3. replays the sequence over the bus at camera rate;
4. waits until SLAM has delivered every keyframe (and its final optimisation) and the detector
   every edge count;
5. asks the planner (over Zenoh, like any client) for the Pareto set between two far-apart
   keyframes that have alternatives, prints it as a table and writes a picture;
6. stops everything (with ``--web``: first keeps the live page of ``mopp web`` open until Ctrl-C).

With ``--web`` the page's URL is the first line printed: its port (8321, or the next free one; mopp/web/port.py)
is bound before anything else, and the page is served from the moment the router is up, so the drive can be
watched live: the map growing, the vehicle's pose and its camera.

Also runs on a recorded camera source, its kind detected (a KITTI sequence folder, an EuRoC folder, a ROS 2
bag: docs/sources.md): ``mopp demo --source PATH``, or ``mopp demo --kitti ROOT --sequence NN``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from mopp.cli import format_plan_table
from mopp.client import PlanError, PlannerClient
from mopp.options.demo import build_parser
from mopp.options.vocabulary import plan_ends
from mopp.supervisor import StartupError, Supervisor
from services.planner.map.graph import cost_graph_from_json
from shared.bus import Bus
from shared.config import BusConfig
from shared.log import fields, setup_logging
from shared.runtime import run_async

NO_EDGE_GRACE_S = 3.0  # SLAM finished, the graph stable this long and still without an edge: no map to plan on


def default_cache() -> Path:
    return Path(os.environ.get("MOPP_CACHE", Path.home() / ".cache" / "mopp"))


def free_endpoint() -> str:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    ends = plan_ends(parser, args, required=False)
    args.start, args.goal = ends if ends is not None else (None, None)
    if args.vehicles is not None and not 1 <= args.vehicles <= 52:
        parser.error(f"--vehicles must be 1-52 (one keyframe label each), got {args.vehicles}")
    if args.vehicles is not None and (args.source or args.kitti):
        parser.error("--vehicles drives the synthetic town; it does not take --source or --kitti")
    log = setup_logging("demo")
    if args.source:
        from shared.camera_source import SourceError
        from shared.sources.detect import source_kind

        try:
            source_kind(args.source)
        except SourceError as exc:  # one line naming the path, before anything starts
            print(f"mopp demo: {exc}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    page = open_page_port(args.web_port) if args.web else None
    if args.web and page is None:
        return 1
    timings: dict[str, float] = {}
    started = time.perf_counter()
    # numba compiles the planner's core on the very first run (tens of seconds, then cached on disk):
    # do it alongside the rendering instead of inside the planner's start-up.
    warm_up = "from services.planner.search.compiled import warm_up; warm_up()"
    compiling = subprocess.Popen([sys.executable, "-c", warm_up])
    synthetic = None if args.source or args.kitti else synthesise(args, log)
    source = replay_source(args, *(synthetic or ()))
    timings["synthesis_s"] = time.perf_counter() - started
    compiling.wait()
    timings["planner_compile_wait_s"] = time.perf_counter() - started - timings["synthesis_s"]
    if args.vehicles is not None and synthetic is not None:
        from mopp.fleet_demo import run_fleet_demo
        from shared.kitti import KittiSequence

        frames = len(KittiSequence.open(synthetic[0], synthetic[1]).frame_indices)
        code = run_async(run_fleet_demo(synthetic[0], synthetic[1], frames, args, out, log, timings))
    else:
        if args.rate is None:
            args.rate = 1.0
        code = run_async(run_demo(source, args, out, log, timings, page))
    timings["total_s"] = time.perf_counter() - started
    print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    (out / "timings.json").write_text(json.dumps(timings, indent=2))
    return code


def replay_source(args: argparse.Namespace, root: Path | None = None, sequence: str | None = None) -> list[str]:
    """The replay's source arguments: ``--source`` (with a bag's topics), ``--kitti`` or the rendered town."""
    if args.source:
        topics = [arg for flag, value in (("--left-topic", args.left_topic), ("--right-topic", args.right_topic))
                  if value for arg in (flag, value)]
        return ["--source", str(args.source), *topics]
    return ["--kitti", str(root or args.kitti), "--sequence", sequence or args.sequence]


def synthesise(args: argparse.Namespace, log) -> tuple[Path, str]:
    from mopp.synth import cli as synth_cli

    poses = getattr(args, "poses", None)
    target = default_cache() / (f"synth-seed{args.seed}" + ("" if args.frames is None else f"-{args.frames}")
                                + ("" if poses is None else f"-{Path(poses).stem}"))
    argv = ["--out", str(target), "--sequence", args.sequence, "--seed", str(args.seed)]
    if args.frames is not None:
        argv += ["--frames", str(args.frames)]
    if poses is not None:
        argv += ["--poses", str(poses)]
    log.info("synthetic town", extra=fields(folder=target))
    if synth_cli.main(argv) != 0:
        raise SystemExit("mopp demo: rendering the synthetic town failed")
    return target, args.sequence


def open_page_port(port: int | None):
    """With ``--web``: the page's listening socket, its URL printed at once; None (and one line) when no port."""
    from mopp.web.port import PortError, listen, url_of

    try:
        sock = listen("127.0.0.1", port)
    except PortError as exc:
        print(f"mopp demo: the web page cannot start: {exc}", file=sys.stderr)
        return None
    print(f"live page: {url_of(sock)}  (served as soon as the services are up; Ctrl-C stops everything)",
          flush=True)
    return sock


async def run_demo(source: list[str], args: argparse.Namespace, out: Path, log,
                   timings: dict[str, float], page=None) -> int:
    endpoint = free_endpoint()
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint)
    supervisor = Supervisor.for_services(["router", "planner", "detector", "slam"], endpoint, log, env=env,
                                         restart=False, log_dir=str(out / "logs"),
                                         extra_args={"detector": ["--classes", args.classes]})
    t0 = time.perf_counter()
    web: tuple[asyncio.Event, asyncio.Task] | None = None
    supervisor.start_all()
    try:
        try:
            alive = await supervisor.wait_alive(90.0)
        except StartupError as exc:
            print(f"mopp demo: {exc}", file=sys.stderr)
            return 1
        if len(alive) < 4:
            print(f"mopp demo: services did not come up: {sorted(alive)}; logs in {out / 'logs'}", file=sys.stderr)
            return 1
        timings["services_up_s"] = time.perf_counter() - t0
        web = start_web(endpoint, page) if page is not None else None
        recording = await start_recording(endpoint, args.record) if args.record else None
        t1 = time.perf_counter()
        replay = [sys.executable, "-m", "services.replay", *source, "--rate", str(args.rate), "--connect", endpoint]
        result = await asyncio.to_thread(subprocess.run, replay, env=env)
        if result.returncode != 0:
            print("mopp demo: the replay failed (see above)", file=sys.stderr)
            return 1
        timings["replay_s"] = time.perf_counter() - t1
        bus = await Bus.open(BusConfig(connect=[endpoint]))
        client = PlannerClient(bus)
        by_passes = None
        try:
            t2 = time.perf_counter()
            graph = await wait_for_complete_map(client, log, args.timeout)
            timings["map_complete_after_replay_s"] = time.perf_counter() - t2
            (out / "graph.json").write_text(json.dumps(graph, indent=1))
            start, goal = (args.start, args.goal) if args.start is not None and args.goal is not None \
                else choose_query(graph)
            t3 = time.perf_counter()
            reply = await client.plan({"start": start, "goal": goal}, timeout_s=30.0)
            timings["plan_round_trip_s"] = time.perf_counter() - t3
            with contextlib.suppress(PlanError):
                by_passes = await client.plan({"start": start, "goal": goal, "layer": "keyframes"}, timeout_s=60.0)
            detector_stats = (await client.stats("detector", timeout_s=5.0)).get("detector")
        except PlanError as exc:
            print(f"mopp demo: the planner did not answer: {exc}", file=sys.stderr)
            return 1
        finally:
            bus.close()
        plan = reply.as_sent()
        (out / "plan.json").write_text(json.dumps(plan, indent=1))
        print(format_plan_table(plan))
        if by_passes is not None:
            (out / "plan-keyframes.json").write_text(json.dumps(by_passes.as_sent(), indent=1))
            print(f"(the keyframe log of passes, layer=keyframes, gives {len(by_passes.paths)} Pareto paths "
                  f"for the same query; the place map gives {len(plan['paths'])})")
        print(map_summary(graph))
        print("\n".join(detector_timing_lines({} if detector_stats is None else detector_stats.extra)))
        from mopp.plot import draw_plan

        picture = draw_plan(graph, plan, out / "demo-plan.png")
        print(f"picture: {picture}")
        if recording is not None:
            await finish_recording(recording)
        if web is not None:
            await keep_web_open(*web)
        return 0 if plan["paths"] else 1
    finally:
        if web is not None:
            web[0].set()
            await asyncio.gather(web[1], return_exceptions=True)
        elif page is not None:
            page.close()
        supervisor.stop_all()


async def start_recording(endpoint: str, path: str):
    """A Recorder (mopp/record.py) on its own bus session, running; None when foxglove-sdk is missing."""
    from mopp.foxglove_bridge import require_foxglove

    if not require_foxglove("mopp demo --record"):
        return None
    from mopp.record import Recorder

    bus = await Bus.open(BusConfig(connect=[endpoint]))
    recorder = Recorder(bus, path)
    await recorder.__aenter__()
    return recorder, bus


async def finish_recording(recording) -> None:
    """Close the recording. The demo's plans are in it already: the planner announced each (mopp/planner/plans)
    and the recorder logged the announcements (waited for here, in case one is still on its way)."""
    from mopp.record import summary

    recorder, bus = recording
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and recorder.bridge.counts.get("/plan/result", 0) == 0:
        await asyncio.sleep(0.1)
    await recorder.__aexit__(None, None, None)
    bus.close()
    print(summary(recorder.bridge, recorder.path))


def start_web(endpoint: str, sock) -> tuple[asyncio.Event, asyncio.Task]:
    """Serve the live page on the demo's bus from the already bound ``sock``, in the background, until the
    returned event is set; a page that fails says so in one line and the drive goes on."""
    from mopp.web.server import serve_web

    stop = asyncio.Event()

    async def serve() -> None:
        try:
            await serve_web(BusConfig(connect=[endpoint]), "127.0.0.1", None, stop, sock=sock)
        except Exception as exc:
            print(f"mopp demo: the web page stopped: {exc}", file=sys.stderr)

    return stop, asyncio.ensure_future(serve())


async def keep_web_open(stop: asyncio.Event, task: asyncio.Task) -> None:
    """After the drive: keep the page (and the services) up until Ctrl-C or SIGTERM."""
    import signal

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if not task.done():
        print("the drive is done; the live page stays up (Ctrl-C stops everything)", flush=True)
    await task


async def wait_for_complete_map(client: PlannerClient, log, timeout: float) -> dict:
    """Poll ``mopp/graph`` until SLAM's final poses arrived and every odometry edge has counts."""
    deadline = time.monotonic() + timeout
    graph: dict | None = None
    version, stable_since = None, time.monotonic()
    while True:
        changed = await client.changed_graph(version)
        if changed is not None:
            graph, version, stable_since = changed.body, changed.version, time.monotonic()
        if graph is not None:
            odometry = [e for e in graph["edges"] if e["kind"] == "odometry"]
            pending = sum(not e["counts_known"] for e in odometry)
            final = await slam_finished(client)
            if final and odometry and pending == 0 and time.monotonic() - stable_since > 1.0:
                log.info("map complete", extra=fields(keyframes=len(graph["nodes"]), edges=len(graph["edges"])))
                return graph
            if final and not odometry and time.monotonic() - stable_since > NO_EDGE_GRACE_S:
                raise SystemExit(f"mopp demo: SLAM finished with {len(graph['nodes'])} keyframe(s) and no edge: "
                                 "nothing to plan on (the camera moved less than one keyframe spacing)")
        if time.monotonic() > deadline:
            raise SystemExit("mopp demo: the map did not complete in time (see the logs)")
        await asyncio.sleep(0.5)


async def slam_finished(client: PlannerClient) -> bool:
    stats = (await client.stats("slam", timeout_s=5.0)).get("slam")
    return stats is not None and stats.counters.get("sequences_finished", 0) > 0


def detector_timing_lines(stats: dict) -> list[str]:
    """The detector's per-frame times (p50/p95) and its queue, plus a warning line when frames were dropped."""
    timing = stats.get("frame_timing")
    if not timing:
        return ["detector: no per-frame timing reported"]
    detect, stereo = timing["detect_ms"], timing["stereo_ms"]
    lines = [f"detector ({stats.get('network', '?').split(';')[0]}): detect p50 {detect['p50']} / p95 "
             f"{detect['p95']} ms, stereo p50 {stereo['p50']} / p95 {stereo['p95']} ms over {detect['n']} frames; "
             f"queue max {timing['queue_max']}, frames dropped {timing['frames_dropped']}"]
    if timing["frames_dropped"]:
        lines.append(f"WARNING: the detector dropped {timing['frames_dropped']} frames (it fell behind the camera: "
                     f"the machine is loaded or the input too large); their vehicles are not counted")
    return lines


def map_summary(graph: dict) -> str:
    """One line: keyframes against places, segments and the objects counted once."""
    places = graph.get("places") or {}
    vehicles = graph.get("vehicles") or []
    by_class: dict[str, int] = {}
    for v in vehicles:
        by_class[v["class"]] = by_class.get(v["class"], 0) + 1
    counted = ", ".join(f"{n} {c}" for c, n in sorted(by_class.items())) or "none"
    return (f"map: {len(graph['nodes'])} keyframes -> {len(places.get('nodes', []))} places, "
            f"{len(places.get('segments', []))} segments; landmarks (each counted once): {counted}")


def choose_query(graph: dict) -> tuple[int, int]:
    """Two keyframes far apart between which the map offers real alternatives.

    Works on the place layer when the graph has one (the keyframes returned are the places'
    representatives). Prefers pairs whose Pareto set holds routes of clearly different length (another
    way round the block), then more paths, then a longer distance.
    """
    import math

    from services.planner.search.pareto import pareto_paths

    layer = graph.get("places") or graph
    cost_graph = cost_graph_from_json(layer)
    representative = {n["id"]: n.get("keyframe", n["id"]) for n in layer["nodes"]}
    position = {n["id"]: n["position"] for n in layer["nodes"]}
    ids = sorted(position)
    candidates = []
    step = max(1, len(ids) // 12)
    for a in ids[::step]:
        for b in ids[::step]:
            if a < b:
                candidates.append((a, b))
    best = None
    for a, b in candidates:
        result = pareto_paths(cost_graph, a, b)
        lengths = [p.cost[0] for p in result.paths] or [0.0]
        spread = (max(lengths) - min(lengths)) / max(min(lengths), 1e-9)
        score = (len(result.paths) >= 2, spread >= 0.15, min(len(result.paths), 6), math.dist(position[a], position[b]))
        if best is None or score > best[0]:
            best = (score, a, b)
    return representative[best[1]], representative[best[2]]
