"""The options every service accepts (``--log-level``, ``--namespace``) and the state directory's."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from shared.keys import ENV_NAMESPACE, PREFIX, KeySpace, namespace_argument
from shared.store import MessageStore

ENV_STATE_DIR = "MOPP_STATE_DIR"


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` and ``--namespace`` (env ``MOPP_NAMESPACE``): every key of the service lives under the
    namespace, so that two stacks with two namespaces share one router without colliding."""
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING, ERROR")
    parser.add_argument("--namespace", type=namespace_argument, default=os.environ.get(ENV_NAMESPACE, PREFIX),
                        help=f"key prefix of this stack: a vehicle or fleet name (default %(default)s; "
                             f"env {ENV_NAMESPACE})")


def keyspace_of(args: argparse.Namespace) -> KeySpace:
    """The keys of the namespace ``args`` names (the default ``mopp`` when it names none)."""
    return KeySpace(getattr(args, "namespace", None) or PREFIX)


def add_state_argument(parser: argparse.ArgumentParser) -> None:
    """``--state-dir`` (env ``MOPP_STATE_DIR``): where the service keeps what survives a restart."""
    parser.add_argument("--state-dir", default=os.environ.get(ENV_STATE_DIR),
                        help=f"persist state in this folder and recover it on restart (env {ENV_STATE_DIR}; "
                             "default: memory only)")


def state_dir_problem(args: argparse.Namespace) -> str | None:
    """Why ``--state-dir`` cannot hold state (it names a file, not a folder), or None."""
    state_dir = getattr(args, "state_dir", None)
    if state_dir and Path(state_dir).exists() and not Path(state_dir).is_dir():
        return f"--state-dir {str(state_dir)[:200]!r} is a file, not a folder: give a folder (it is created if missing)"
    return None


def open_store(args: argparse.Namespace, service: str) -> MessageStore | None:
    """The service's durable store under ``--state-dir``, or None when state is kept in memory."""
    if not getattr(args, "state_dir", None):
        return None
    return MessageStore.open(Path(args.state_dir) / f"{service}.sqlite", logging.getLogger(f"mopp.{service}"))

