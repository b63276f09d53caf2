"""What every MOPP service process shares, written once: start-up, liveliness, counters, validated
subscriptions, recovery and catch-up counting, the end of the camera stream, and a clean shutdown on
SIGINT/SIGTERM.

A service is a bus-free state object (its handlers take decoded messages, it writes through an
:class:`Outbox`) plus a :class:`ServiceSpec` that says what the runtime does for it:

- ``listen``: control topics; every valid message goes to its handler, in order, never dropped;
- ``streams``: high-rate topics (camera frames) through a drop-oldest inbox;
- ``answers``: queryables (snapshots for late joiners, plans);
- ``catch_up``: what it queries at start-up and again whenever a peer or the router returns
  (Zenoh keeps no history: what was sent while a peer was down is fetched from its snapshot);
- ``end``: what it does when its camera sequence ends (:class:`EndOfStream`); the runtime drains the
  frames the end overtook, runs it once, and asks for an end this process missed;
- ``recovered``: what the state got back from its store (``--state-dir``), reported here;
- ``publishes``: the keys it sends on, declared as publishers with their priority.

``build(ctx) -> ServiceSpec`` makes the state and the spec; :func:`run_service` executes it. Every key
comes from ``ctx.keys``, the :class:`~shared.keys.KeySpace` of ``--namespace``. The "decode each stored
or caught-up item, count the bad ones" loop is :func:`apply_items`, used by every service for its store
and its catch-up.

One module per job: ``spec`` (the declaration), ``context`` (what ``build`` gets), ``execute`` (doing what
a spec says), ``catch_up``, ``end_of_stream``, ``items`` (decode and count), ``counters``,
``frame_journal``, ``arguments`` (the common options), ``main`` (the process) and ``tools`` (what the
command-line tools share).
"""

from shared.runtime.arguments import (
    ENV_NAMESPACE,
    ENV_STATE_DIR,
    add_runtime_arguments,
    add_state_argument,
    keyspace_of,
    open_store,
)
from shared.runtime.calls import every
from shared.runtime.catch_up import answer_snapshot, catch_up, on_peer_return
from shared.runtime.context import ServiceContext
from shared.runtime.counters import Outbox, Stats
from shared.runtime.end_of_stream import EndGuard
from shared.runtime.execute import execute
from shared.runtime.frame_journal import FrameRecord, read_frame_journal, to_intervals
from shared.runtime.items import Applied, Items, apply_items, recover_store
from shared.runtime.main import Build, ServiceConfigError, live_twin, run_service, twin_refusal
from shared.runtime.spec import CONTROL, CatchUp, EndOfStream, Handler, Listen, Publish, ServiceSpec, Stream
from shared.runtime.tools import open_tool_bus, run_async, stop_on_signals

__all__ = [
    "CONTROL", "ENV_NAMESPACE", "ENV_STATE_DIR", "Applied", "Build", "CatchUp", "EndGuard", "EndOfStream",
    "FrameRecord", "Handler", "Items", "Listen", "Outbox", "Publish", "ServiceConfigError", "ServiceContext",
    "ServiceSpec", "Stats", "Stream", "add_runtime_arguments", "add_state_argument", "answer_snapshot", "apply_items",
    "catch_up", "every", "execute", "keyspace_of", "live_twin", "on_peer_return", "open_store", "open_tool_bus",
    "read_frame_journal", "recover_store", "run_async", "run_service", "stop_on_signals", "to_intervals",
    "twin_refusal",
]
