"""Both Foxglove WebSocket subprotocols on one port: a relay in front of foxglove-sdk's server.

foxglove-sdk's server accepts only the subprotocol ``foxglove.sdk.v1`` and answers HTTP 400 to
``foxglove.websocket.v1``, which the ``@foxglove/ws-protocol`` client, Lichtblick before 1.22 and
PlotJuggler still ask for. The two are one protocol under two names (Foxglove's stated position, which
Lichtblick relies on in accepting both), so this gateway accepts either name on the public port, answers
with the name the client asked for, and relays every frame unchanged to the SDK server on a private
loopback port, spoken as ``foxglove.sdk.v1``. A request with neither name gets the SDK's own answer,
HTTP 400, naming the two it accepts.
"""

from __future__ import annotations

import asyncio
import logging

from aiohttp import ClientSession, WSMsgType, web

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
CLASSIC_SUBPROTOCOL = "foxglove.websocket.v1"
SUBPROTOCOLS = (SDK_SUBPROTOCOL, CLASSIC_SUBPROTOCOL)  # in order of preference when a client offers both

log = logging.getLogger("mopp.foxglove")


def offered_subprotocols(request: web.Request) -> list[str]:
    """The subprotocols of a WebSocket upgrade request (``Sec-WebSocket-Protocol``, comma-separated)."""
    header = request.headers.get("Sec-WebSocket-Protocol", "")
    return [name.strip() for name in header.split(",") if name.strip()]


async def _relay(source, target) -> None:
    """Copy text and binary frames from ``source`` to ``target`` until ``source`` closes."""
    async for message in source:
        if message.type == WSMsgType.TEXT:
            await target.send_str(message.data)
        elif message.type == WSMsgType.BINARY:
            await target.send_bytes(message.data)
        elif message.type in (WSMsgType.ERROR, WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED):
            break


def make_gateway_app(upstream_url: str) -> web.Application:
    """An aiohttp app relaying each WebSocket client to the SDK server at ``upstream_url``."""
    session: dict[str, ClientSession] = {}

    async def handle(request: web.Request) -> web.StreamResponse:
        if not set(offered_subprotocols(request)) & set(SUBPROTOCOLS):
            return web.Response(status=400, text=f"expected the WebSocket subprotocol {' or '.join(SUBPROTOCOLS)}")
        client = web.WebSocketResponse(protocols=SUBPROTOCOLS, max_msg_size=0, autoping=True)
        await client.prepare(request)
        try:
            async with session["client"].ws_connect(upstream_url, protocols=(SDK_SUBPROTOCOL,),
                                                    max_msg_size=0) as upstream:
                relays = [asyncio.ensure_future(_relay(client, upstream)),
                          asyncio.ensure_future(_relay(upstream, client))]
                _, pending = await asyncio.wait(relays, return_when=asyncio.FIRST_COMPLETED)
                for task in pending:
                    task.cancel()
                await asyncio.gather(*relays, return_exceptions=True)
        except Exception as exc:  # the SDK server stopped or refused: this client is closed, the rest go on
            log.warning("foxglove relay of %s ended: %s", request.remote, exc)
        await client.close()
        return client

    async def open_session(_app: web.Application) -> None:
        session["client"] = ClientSession()

    async def close_session(_app: web.Application) -> None:
        await session["client"].close()

    app = web.Application()
    app.router.add_get("/", handle)
    app.on_startup.append(open_session)
    app.on_cleanup.append(close_session)
    return app


async def start_gateway(host: str, port: int, upstream_port: int) -> tuple[web.AppRunner, int]:
    """Serve the gateway on ``host:port`` (0: any free port); returns its runner and the bound port.
    Raises OSError when the port cannot be bound."""
    runner = web.AppRunner(make_gateway_app(f"ws://127.0.0.1:{upstream_port}/"), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    try:
        await site.start()
    except OSError:
        await runner.cleanup()
        raise
    return runner, runner.addresses[0][1]
