"""``mopp router``: a Zenoh router in a Python session.

No ``zenohd`` ships on PyPI or Debian; a session opened in ``router`` mode routes for every
client that connects to it. Routers of several hosts mesh by naming each other's endpoints
(``--connect tcp/<other host>:7447``, gossip off); ``--mesh-interface`` keeps camera frames off those links
(shared/mesh_policy.py, docs/mesh.md). It also declares ``<namespace>/alive/router`` in each namespace it routes for
(``--namespace a,b``; default ``mopp``), so that ``mopp status`` sees it and the services of each stack
catch up when it returns.
"""

from __future__ import annotations

import argparse
import os

from shared.config import add_bus_arguments, bus_config_from_args
from shared.keys import ENV_NAMESPACE, PREFIX, KeySpace, check_namespace
from shared.log import fields, setup_logging


def namespaces(text: str) -> list[KeySpace]:
    """``--namespace a,b``: the key spaces of every stack this router serves (argparse error if one is bad)."""
    try:
        return [KeySpace(check_namespace(part.strip())) for part in text.split(",") if part.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp router", description="Run the MOPP Zenoh router.")
    add_bus_arguments(parser)
    parser.add_argument("--log-level", default=None)
    parser.add_argument("--namespace", type=namespaces, default=os.environ.get(ENV_NAMESPACE, PREFIX),
                        help=f"comma-separated namespaces of the stacks it routes for (default %(default)s; env "
                             f"{ENV_NAMESPACE})")
    parser.add_argument("--mesh-interface", action="append", metavar="IFACE",
                        help="the network interface of this router's links to other hosts' routers (--connect): "
                             "camera frames never cross it (repeatable; docs/mesh.md)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.mesh_interface and not all(0 < len(i.strip()) <= 15 for i in ",".join(args.mesh_interface).split(",")):
        parser.error(f"--mesh-interface takes network interface names (1-15 characters), got {args.mesh_interface}")
    from shared.runtime import run_async  # after parsing: `mopp router --help` loads neither it nor Zenoh

    log = setup_logging("router", args.log_level)
    config = bus_config_from_args(args, mode="router")
    return run_async(_serve(config, log, args.namespace or [KeySpace()]))


async def _serve(config, log, spaces: list[KeySpace]) -> int:
    import asyncio  # here, not at the top: `mopp router --help` needs neither asyncio nor Zenoh
    import signal

    import zenoh

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        session = await loop.run_in_executor(None, zenoh.open, config.to_zenoh())
    except zenoh.ZError as exc:
        log.error("cannot start the router", extra=fields(bus=config.describe(), reason=str(exc)))
        return 2
    tokens = [session.liveliness().declare_token(space.alive("router")) for space in spaces]
    log.info("ready", extra=fields(bus=config.describe(), zid=str(session.zid()),
                                   namespaces=",".join(space.namespace for space in spaces)))
    await stop.wait()
    log.info("stopping")
    for token in tokens:
        token.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
