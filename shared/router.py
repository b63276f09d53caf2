"""``mopp router``: a Zenoh router in a Python session.

No ``zenohd`` ships on PyPI or Debian; a session opened in ``router`` mode routes for every
client that connects to it. It also declares ``mopp/alive/router`` so ``mopp status`` sees it.
"""

from __future__ import annotations

import argparse
import asyncio
import signal

import zenoh

from shared import keys
from shared.config import add_bus_arguments, bus_config_from_args
from shared.log import fields, setup_logging
from shared.runtime import run_async


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mopp router", description="Run the MOPP Zenoh router.")
    add_bus_arguments(parser)
    parser.add_argument("--log-level", default=None)
    args = parser.parse_args(argv)
    log = setup_logging("router", args.log_level)
    config = bus_config_from_args(args, mode="router")
    return run_async(_serve(config, log))


async def _serve(config, log) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        session = await loop.run_in_executor(None, zenoh.open, config.to_zenoh())
    except zenoh.ZError as exc:
        log.error("cannot start the router", extra=fields(bus=config.describe(), reason=str(exc)))
        return 2
    token = session.liveliness().declare_token(keys.alive("router"))
    log.info("ready", extra=fields(bus=config.describe(), zid=str(session.zid())))
    await stop.wait()
    log.info("stopping")
    token.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
