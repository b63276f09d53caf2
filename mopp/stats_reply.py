"""One service's stats reply (``<namespace>/stats/<service>``), read defensively: ``mopp status``, the web page.

Any bus client may answer a stats query: a reply that is not UTF-8 JSON, not an object, nested deeper than
the JSON parser allows, or whose ``service`` or ``counters`` have the wrong type is skipped with a reason
instead of ending the tool in a traceback (issue 22).
"""

from __future__ import annotations

import orjson


class StatsReplyError(ValueError):
    """A stats reply that is not the object a MOPP service sends; the message says why."""


def parse_stats_reply(key: str, payload: bytes) -> tuple[str, dict]:
    """(service name, body) of a stats reply; ``counters`` is always a dict of plain values.

    >>> parse_stats_reply("mopp/stats/planner", b'{"service": "planner", "counters": {"plan_queries": 2}}')
    ('planner', {'service': 'planner', 'counters': {'plan_queries': 2}})
    >>> parse_stats_reply("mopp/stats/x", b'[1, 2]')
    Traceback (most recent call last):
    ...
    mopp.stats_reply.StatsReplyError: mopp/stats/x answered a JSON list, not an object
    """
    shown = str(key)[:120]
    try:
        body = orjson.loads(payload)
    except orjson.JSONDecodeError as exc:  # also non-UTF-8 and nesting past orjson's limit
        raise StatsReplyError(f"{shown} answered something that is not JSON ({str(exc)[:80]})") from None
    if not isinstance(body, dict):
        raise StatsReplyError(f"{shown} answered a JSON {type(body).__name__}, not an object")
    service = body.get("service", shown)
    if not isinstance(service, str):
        raise StatsReplyError(f"{shown} answered a 'service' that is not a string")
    counters = body.get("counters", {})
    if not isinstance(counters, dict):
        raise StatsReplyError(f"{shown} answered 'counters' that are not an object")
    plain = (int, float, str, bool, type(None))
    body["counters"] = {k: v for k, v in counters.items() if isinstance(v, plain)}
    return service[:120], body
