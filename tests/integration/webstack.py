"""Helpers of the interface tests (the ``map_stack`` fixture is in conftest.py)."""

from __future__ import annotations

from mopp.testing import Stack, open_bus, wait_for_line

__all__ = ["open_bus", "pick_query", "plan_of", "wait_for_line"]


def plan_of(stack: Stack, start: int, goal: int) -> dict:
    return stack.plan({"start": start, "goal": goal})


def pick_query(stack: Stack, candidates: range) -> tuple[int, int, dict]:
    """The two keyframes of ``candidates`` furthest apart whose Pareto set has at least two routes."""
    best = None
    ids = list(candidates)
    for a in ids:
        for b in ids:
            if b <= a + 4:
                continue
            plan = plan_of(stack, a, b)
            score = (len(plan["paths"]) >= 2, b - a)
            if best is None or score > best[0]:
                best = (score, a, b, plan)
    assert best is not None and best[0][0], "the test map offers no pair with two Pareto routes"
    return best[1], best[2], best[3]
