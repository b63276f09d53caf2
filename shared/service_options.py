"""The command line of a service process, buildable without the runtime: ``mopp <service> --help``.

A service's parser is made here from light pieces only (argparse, the bus flags, the runtime's common
flags and the service's own ``add_arguments``), so that ``mopp planner --help`` prints without importing
Zenoh, numpy or the service itself (mopp/cli.py builds it straight from the service's ``options`` module).
:func:`shared.runtime.run_service` builds the same parser for the real run.

>>> parser = service_parser("demo-service", lambda p: p.add_argument("--speed", type=float), "A service.")
>>> args = parser.parse_args(["--speed", "2", "--namespace", "car1"])
>>> args.speed, args.namespace, parser.prog
(2.0, 'car1', 'mopp demo-service')
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable

from shared.config import add_bus_arguments
from shared.keys import ENV_NAMESPACE, PREFIX, namespace_argument

ENV_STATE_DIR = "MOPP_STATE_DIR"
AddArguments = Callable[[argparse.ArgumentParser], None]


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` and ``--namespace`` (env ``MOPP_NAMESPACE``): every key of the service lives under the
    namespace, so that two stacks with two namespaces share one router without colliding."""
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING, ERROR")
    parser.add_argument("--namespace", type=namespace_argument, default=os.environ.get(ENV_NAMESPACE, PREFIX),
                        help=f"key prefix of this stack: a vehicle or fleet name (default %(default)s; "
                             f"env {ENV_NAMESPACE})")


def add_state_argument(parser: argparse.ArgumentParser) -> None:
    """``--state-dir`` (env ``MOPP_STATE_DIR``): where the service keeps what survives a restart."""
    parser.add_argument("--state-dir", default=os.environ.get(ENV_STATE_DIR),
                        help=f"persist state in this folder and recover it on restart (env {ENV_STATE_DIR}; "
                             "default: memory only)")


def service_parser(name: str, add_arguments: AddArguments | None = None, description: str | None = None,
                   epilog: str | None = None) -> argparse.ArgumentParser:
    """The parser of service ``name``: the bus flags, the runtime's flags, then the service's own."""
    parser = argparse.ArgumentParser(prog=f"mopp {name}", description=description, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(parser)
    add_runtime_arguments(parser)
    if add_arguments:
        add_arguments(parser)
    return parser
