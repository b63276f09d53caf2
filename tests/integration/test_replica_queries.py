"""``Bus.get(every_replica=True)`` and ``PlannerClient.plan`` against two answerers of one key, one of them hung.

No network namespaces needed (the mesh version with real planners is tests/integration/test_mesh.py): one real
router, and two real sessions serving ``<ns>/plan`` as two replicas would; one of them holds every query and
never answers (a replica frozen, or behind a silent link).
"""

from __future__ import annotations

import asyncio

import pytest

from mopp.client import PlannerClient
from mopp.testing import open_bus
from shared.keys import KeySpace

pytestmark = pytest.mark.integration

KEYS = KeySpace("mopp/car1")
PLAN = b'{"start": 0, "goal": 1, "objectives": ["distance"], "layer": "keyframes", "paths": [], "graph": {}}'


def test_the_first_good_answer_wins_and_a_hung_replica_costs_nothing(make_stack):
    stack = make_stack(["router"], keys=KEYS)

    async def run() -> tuple[list, int]:
        hung, good, asker = await open_bus(stack.endpoint), await open_bus(stack.endpoint), \
            await open_bus(stack.endpoint)

        async def hold(request) -> None:  # keeps the query, never replies, like a frozen replica
            await asyncio.sleep(30)

        async def answer(request) -> None:
            request.reply(PLAN)

        try:
            hung.serve(KEYS.plan, hold)
            good.serve(KEYS.plan, answer)
            good.declare_alive(KEYS.alive("planner"))
            await asyncio.sleep(0.5)  # both queryables reach the router
            plain = await asker.get(KEYS.plan, timeout=1.0)  # Zenoh's default query, as the client asked before
            reply = await PlannerClient(asker, KEYS).plan({"start": 0, "goal": 1}, timeout_s=1.0)
            return plain, len(reply.paths)
        finally:
            for bus in (asker, good, hung):
                bus.close()

    plain, paths = asyncio.run(run())
    # the default query: held by the hung replica until its timeout, which comes first as an error reply
    assert plain and not plain[0].ok and "Timeout" in plain[0].text(), plain
    assert paths == 0  # the client's query, asked of every replica within the same 1 s: the good answer
