"""Progress bars only where a person watches: on a terminal, never in a log file or a pipe.

A tqdm bar redraws itself with carriage returns; written to a file (``mopp up --log-dir``, CI, a
redirect) that is thousands of partial lines. So every bar in the project goes through
:func:`progress_bar`, which shows it only when asked for and when its stream is a terminal.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import IO, Any


def on_terminal(stream: IO[str] | None = None) -> bool:
    """Whether ``stream`` (default stderr, where the bars go) is an interactive terminal.

    >>> import io
    >>> on_terminal(io.StringIO())
    False
    """
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except (ValueError, OSError):  # a closed stream
        return False


def progress_bar(iterable: Iterable | None = None, *, enabled: bool = True, **options: Any):
    """A tqdm bar over ``iterable`` on stderr, disabled unless ``enabled`` and stderr is a terminal
    (a disabled tqdm still iterates and counts, so callers need no second code path)."""
    from tqdm import tqdm

    stream = options.pop("file", sys.stderr)
    return tqdm(iterable, file=stream, disable=not (enabled and on_terminal(stream)), **options)
