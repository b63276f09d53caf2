"""The options every service accepts (``--log-level``, ``--namespace``; defined in shared/service_options.py,
which builds a service's parser without the runtime) and the state directory's."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from shared.keys import ENV_NAMESPACE, PREFIX, KeySpace
from shared.service_options import ENV_STATE_DIR, add_runtime_arguments, add_state_argument

if TYPE_CHECKING:
    from shared.store import MessageStore

__all__ = ["ENV_NAMESPACE", "ENV_STATE_DIR", "add_runtime_arguments", "add_state_argument", "keyspace_of",
           "open_store", "state_dir_problem"]


def keyspace_of(args: argparse.Namespace) -> KeySpace:
    """The keys of the namespace ``args`` names (the default ``mopp`` when it names none)."""
    return KeySpace(getattr(args, "namespace", None) or PREFIX)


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
    from shared.store import MessageStore

    return MessageStore.open(Path(args.state_dir) / f"{service}.sqlite", logging.getLogger(f"mopp.{service}"))

