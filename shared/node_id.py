"""A node id of an edge file or a plan: a signed 64-bit integer in ASCII digits. Light to import (no numpy):
``mopp pareto``'s parser checks ``--plan`` with it before anything is read (shared/edgefile.py uses it too)."""

from __future__ import annotations

import re

__all__ = ["parse_node_id"]

_INT_TEXT = re.compile(r"-?[0-9]+")  # ASCII digits only: int() would also take "1_0" or "٣"
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def parse_node_id(text: str) -> int:
    """A node id field as an int; ValueError (with the reason) for anything but a 64-bit ASCII integer.

    >>> parse_node_id("42")
    42
    >>> parse_node_id("12345678901234567890")
    Traceback (most recent call last):
    ValueError: node id 12345678901234567890 does not fit in a signed 64-bit integer
    """
    if _INT_TEXT.fullmatch(text) is None:
        raise ValueError(f"node ids must be integers (ASCII digits), got {text[:40]!r}")
    value = int(text)
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise ValueError(f"node id {text[:40]} does not fit in a signed 64-bit integer")
    return value
