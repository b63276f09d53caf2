"""``mopp web``: the map as it grows, the live services, and Pareto plans from two clicks, in a browser.

A bus client like any other (no liveliness token, no queryable of its own): it polls the planner's
``mopp/graph`` and the services' liveliness and counters, and forwards plan requests to ``mopp/plan``.
Polling rather than subscribing keeps it within the compose security rules of the ``viewer`` user
(may query ``mopp/plan`` and ``mopp/graph`` and see liveliness, nothing else: counters then show as
"not permitted").

HTTP (aiohttp, inside the same uvloop loop as the bus), all GET, bound to loopback by default:

- ``/`` the page, ``/static/*`` its script and style (shipped in the package; no CDN, no build step);
- ``/api/graph`` the last graph (JSON), ``/api/status`` live services, counters, the vehicle's pose and
  the camera's newest frame number; ``/api/parameters`` the plan parameters, layers and ``thin`` range of
  shared/plan.py (the page builds its controls from them);
- ``/api/camera.jpg`` a small JPEG of the newest camera frame (mopp/web/vehicle.py: made on demand,
  throttled), 404 while there is none;
- ``/api/plan?start=S&goal=G[&objectives=..][&max_paths=N][&layer=..][&thin=N]`` (or ``start_xy``/``goal_xy``;
  any parameter of shared/plan.py ``PLAN_PARAMETERS``) the planner's reply unchanged, 400 with the planner's
  message for a bad request, 503 when no planner answers;
- ``/ws`` a WebSocket that pushes ``{"type": "graph", "graph": ...}`` whenever the map's version changes,
  ``{"type": "pose", "pose": ...}`` at each live keyframe and ``{"type": "status", ...}`` every poll. The
  page never writes anything to the bus.

The pose and the camera picture come from two subscriptions (mopp/web/vehicle.py) that the ``viewer`` user
is not granted; the page then shows the map's latest keyframe as the pose and says there is no picture.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import logging
import socket
import sys
import time
from collections.abc import Mapping
from importlib import resources

import orjson
from aiohttp import WSMsgType, web

from mopp.client import PlanError, PlannerClient, keyspace_from_args
from mopp.options.web import build_parser
from mopp.web.port import PortError, listen, url_of
from mopp.web.vehicle import LiveVehicle
from shared.bus import Bus, router_unreachable
from shared.config import BusConfig, bus_config_from_args
from shared.keys import KeySpace
from shared.log import setup_logging
from shared.plan import LAYERS, MAX_THIN, PLAN_PARAMETERS, GraphReply, ReplyError, plan_selector
from shared.runtime import run_async

log = logging.getLogger("mopp.web")
STATIC_TYPES = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".svg": "image/svg+xml"}


# Pushes that may wait for one page. The sends to a page run in its own task, so a page that stops reading
# (3-4 MB of pushes filled the socket buffers) once froze every page's updates (issue 22); now it is cut off
# when this many pushes are waiting, and the others carry on.
VIEWER_QUEUE_MESSAGES = 16


class Viewer:
    """One open page: its socket and the pushes waiting for it, sent by :meth:`pump` in the page's own task."""

    def __init__(self, socket: web.WebSocketResponse, transport: asyncio.BaseTransport | None) -> None:
        self.socket = socket
        self.transport = transport
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize=VIEWER_QUEUE_MESSAGES)

    def offer(self, text: str) -> bool:
        """Queue a push; False when the page is too far behind to take it."""
        try:
            self.queue.put_nowait(text)
        except asyncio.QueueFull:
            return False
        return True

    async def pump(self) -> None:
        while True:
            await self.socket.send_str(await self.queue.get())

    def cut_off(self) -> None:
        """Drop the connection now: a close handshake would wait on the very page that does not read."""
        if self.transport is not None:
            self.transport.abort()


class WebError(RuntimeError):
    """The page cannot be served (router unreachable, port taken); the message says which."""


def plan_selector_from_query(query: dict[str, str], keyspace: KeySpace | None = None) -> str:
    """``mopp/plan`` selector from the page's query string; unknown parameters are refused (ValueError)."""
    return plan_selector((keyspace or KeySpace()).plan, query)


def dumps(value: object) -> bytes:
    return orjson.dumps(value, option=orjson.OPT_NON_STR_KEYS)


class LiveView:
    """What the page shows, kept fresh from the bus; every WebSocket gets each change."""

    def __init__(self, bus: Bus, poll_s: float = 1.0, timeout_s: float = 5.0, keyspace: KeySpace | None = None) -> None:
        self.bus = bus
        self.client = PlannerClient(bus, keyspace, timeout_s=timeout_s, plan_timeout_s=max(timeout_s, 30.0))
        self.poll_s = poll_s
        self.timeout_s = timeout_s
        self.graph: dict | None = None
        self.version: int | None = None
        self.graph_bytes: bytes = b"null"
        self.status: dict = {"alive": [], "stats": {}, "stats_permitted": True, "updated": None}
        self.viewers: set[Viewer] = set()
        self.counters = {"graph_polls": 0, "graph_updates": 0, "plans": 0, "plan_errors": 0, "slow_pages_cut_off": 0}
        # Called with (plan, graph) for each plan the page got (the ROS 2 bridge of --ros2); failures are logged.
        self.plan_hooks: list = []
        self.skipped: set[str] = set()  # the unreadable stats replies already logged
        self.vehicle = LiveVehicle(bus, keyspace)
        self.vehicle.on_pose.append(self.on_pose)

    async def refresh_graph(self) -> bool:
        """Poll ``mopp/graph``; True (and a push to every page) when its version changed."""
        self.counters["graph_polls"] += 1
        try:
            graph = await self.client.changed_graph(self.version)
        except ReplyError as exc:
            log.warning("%s answered something that is not a graph (%s); ignored", self.client.keys.graph, exc)
            return False
        if graph is not None:
            await self.on_graph(graph)
        return graph is not None

    async def on_graph(self, graph: GraphReply) -> None:
        self.graph, self.version = graph.body, graph.version
        self.graph_bytes = graph.payload or dumps(graph.body)
        self.counters["graph_updates"] += 1
        await self.broadcast(b'{"type":"graph","graph":' + self.graph_bytes + b"}")
        if self.vehicle.keyframe is None:  # no live keyframes here: the map's latest is the pose
            await self.on_pose(self.vehicle.pose(self.graph))

    async def on_pose(self, pose: dict | None) -> None:
        await self.broadcast(dumps({"type": "pose", "pose": pose}))

    async def after_poll(self, _changed: bool) -> None:
        self.counters["graph_polls"] += 1
        await self.refresh_status()

    async def refresh_status(self) -> None:
        status = await self.client.status(self.timeout_s)
        for reason in set(status.skipped) - self.skipped:  # each unreadable stats answerer named once
            log.warning("%s", reason)
        self.skipped |= set(status.skipped)
        stats = {name: {"uptime_s": s.uptime_s, "counters": s.summary_counters()} for name, s in status.stats.items()}
        self.status = {"alive": status.alive, "stats": stats, "stats_permitted": status.stats_permitted,
                       "updated": time.time(), "web": {**self.counters, **self.vehicle.counters},
                       "pose": self.vehicle.pose(self.graph), "camera": self.vehicle.camera()}
        await self.broadcast(dumps({"type": "status", **self.status}))

    async def plan(self, query: Mapping[str, str]) -> tuple[int, bytes]:
        """(HTTP status, body) for a plan request forwarded to the planner."""
        try:
            self.client.plan_selector(query)
        except ValueError as exc:
            return 400, dumps({"error": str(exc)})
        self.counters["plans"] += 1
        try:
            plan = await self.client.plan(query)
        except PlanError as exc:
            self.counters["plan_errors"] += 1
            if exc.refused is not None:
                return 400, dumps({"error": exc.refused})
            return 503, dumps({"error": str(exc)})
        for hook in self.plan_hooks:
            try:
                hook(plan.to_json(), self.graph)
            except Exception:
                log.exception("plan hook failed")
        return 200, plan.payload or dumps(plan.to_json())

    async def broadcast(self, message: bytes) -> None:
        """Queue ``message`` for every page; never waits on one (a page too far behind is cut off)."""
        text = message.decode()
        for viewer in list(self.viewers):
            if not viewer.offer(text):
                self.viewers.discard(viewer)
                self.counters["slow_pages_cut_off"] += 1
                log.warning("a page stopped reading its updates (%d waiting); disconnected it",
                            VIEWER_QUEUE_MESSAGES)
                viewer.cut_off()

    async def run(self, stop: asyncio.Event) -> None:
        """Poll until ``stop`` (mopp/client.py ``watch``); a failed poll is logged and retried. The vehicle's
        pose and camera arrive alongside (mopp/web/vehicle.py)."""
        await asyncio.gather(self.client.watch(stop, on_graph=self.on_graph, after_poll=self.after_poll,
                                               poll_s=self.poll_s),
                             self.vehicle.run(stop))


# --- HTTP handlers ----------------------------------------------------------------------------


def _static_bytes(name: str) -> bytes | None:
    if "/" in name or "\\" in name or name.startswith(".") or not name:
        return None
    entry = resources.files("mopp.web") / "static" / name
    return entry.read_bytes() if entry.is_file() else None


def plan_controls() -> dict:
    """The plan parameters the page may send, from shared/plan.py: names, layers and the ``thin`` range."""
    return {"parameters": list(PLAN_PARAMETERS), "layers": list(LAYERS), "thin": [1, MAX_THIN]}


def make_app(view: LiveView) -> web.Application:
    routes = web.RouteTableDef()

    @routes.get("/")
    async def index(_request: web.Request) -> web.Response:
        return web.Response(body=_static_bytes("index.html"), content_type="text/html")

    @routes.get("/static/{name}")
    async def static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        body = _static_bytes(name)
        if body is None:
            raise web.HTTPNotFound(text=f"no such file: {name[:60]}")
        suffix = name[name.rfind("."):]
        return web.Response(body=body, content_type=STATIC_TYPES.get(suffix, "application/octet-stream"))

    @routes.get("/api/graph")
    async def graph(_request: web.Request) -> web.Response:
        return web.Response(body=view.graph_bytes, content_type="application/json")

    @routes.get("/api/status")
    async def status(_request: web.Request) -> web.Response:
        return web.Response(body=dumps(view.status), content_type="application/json")

    @routes.get("/api/parameters")
    async def parameters(_request: web.Request) -> web.Response:
        return web.Response(body=dumps(plan_controls()), content_type="application/json")

    @routes.get("/api/camera.jpg")
    async def camera(_request: web.Request) -> web.Response:
        jpeg = view.vehicle.thumbnail()
        if jpeg is None:
            raise web.HTTPNotFound(text="no camera frame has reached the page's server (none sent yet, or this "
                                        "bus user may not read the camera)")
        return web.Response(body=jpeg, content_type="image/jpeg", headers={"Cache-Control": "no-store"})

    @routes.get("/api/plan")
    async def plan(request: web.Request) -> web.Response:
        code, body = await view.plan(request.query)
        return web.Response(status=code, body=body, content_type="application/json")

    @routes.get("/ws")
    async def websocket(request: web.Request) -> web.WebSocketResponse:
        socket = web.WebSocketResponse(heartbeat=20.0)
        await socket.prepare(request)
        viewer = Viewer(socket, request.transport)
        viewer.offer('{"type":"graph","graph":' + view.graph_bytes.decode() + "}")
        viewer.offer(dumps({"type": "status", **view.status}).decode())
        viewer.offer(dumps({"type": "pose", "pose": view.vehicle.pose(view.graph)}).decode())
        view.viewers.add(viewer)
        sender = asyncio.ensure_future(viewer.pump())
        try:
            async for message in socket:  # read-only: anything the page sends is ignored
                if message.type == WSMsgType.ERROR:
                    break
        finally:
            view.viewers.discard(viewer)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError, RuntimeError):
                await sender
        return socket

    app = web.Application()
    app.add_routes(routes)
    return app


async def serve_web(config: BusConfig, host: str, port: int | None, stop: asyncio.Event, poll_s: float = 1.0,
                    ready: asyncio.Future | None = None, args: argparse.Namespace | None = None,
                    keyspace: KeySpace | None = None, sock: socket.socket | None = None) -> None:
    """Open the bus, serve the page on ``host:port`` (None: the default port or a free fallback, mopp/web/port.py)
    or on the already listening ``sock`` until ``stop``; ``ready`` gets the URL.

    Raises WebError (one line for the user) when the router or the port is not available.
    """
    if sock is None:
        try:
            sock = listen(host, port)
        except PortError as exc:
            raise WebError(str(exc)) from None
    try:
        bus = await Bus.open(config)
    except Exception as exc:
        sock.close()
        raise WebError(router_unreachable(config, exc)) from None
    keyspace = keyspace or (keyspace_from_args(args) if args is not None else None)
    view = LiveView(bus, poll_s, keyspace=keyspace)
    ros2 = attach_ros2(view, bus, args)
    runner = web.AppRunner(make_app(view), access_log=None)
    await runner.setup()
    try:
        await web.SockSite(runner, sock).start()
        url = url_of(sock)
        if ready is not None and not ready.done():
            ready.set_result(url)
        await asyncio.gather(view.run(stop), *([ros2.run(stop)] if ros2 else []))
    finally:
        closing = [viewer.socket.close() for viewer in view.viewers]
        with contextlib.suppress(Exception):  # a page that does not read must not hold up the exit
            await asyncio.wait_for(asyncio.gather(*closing, return_exceptions=True), 2.0)
        await runner.cleanup()
        bus.close()


def attach_ros2(view: LiveView, bus: Bus, args: argparse.Namespace | None):
    """With ``--ros2``: a ROS 2 bridge on the same bus. It publishes every plan the planner announces
    (``mopp/planner/plans``), those the page answers among them, so no hook is needed here."""
    from mopp.ros2 import bridge_from_args

    try:
        bridge = bridge_from_args(bus, args) if args is not None else None
    except ValueError as exc:
        bus.close()
        raise WebError(str(exc)) from None
    return bridge


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging("web")
    if not is_loopback(args.host):
        print(f"mopp web: serving on {args.host}, reachable from other machines; the page is read-only "
              "but shows the whole map", file=sys.stderr)
    return run_async(_main(args))


async def _main(args: argparse.Namespace) -> int:
    import signal

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    ready: asyncio.Future = loop.create_future()
    task = asyncio.ensure_future(serve_web(bus_config_from_args(args), args.host, args.port, stop, args.poll, ready,
                                           args))
    done, _ = await asyncio.wait([task, ready], return_when=asyncio.FIRST_COMPLETED)
    if task in done and task.exception() is not None:
        exc = task.exception()
        print(f"mopp web: {exc}" if isinstance(exc, WebError) else f"mopp web: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 1
    print(f"MOPP web page on {ready.result()} (Ctrl-C stops)", flush=True)
    await task
    return 0
