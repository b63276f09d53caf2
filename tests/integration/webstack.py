"""Helpers of the interface tests (the ``map_stack`` fixture is in conftest.py)."""

from __future__ import annotations

from mopp.testing import Stack
from shared.bus import Bus
from shared.config import BusConfig


async def open_bus(endpoint: str) -> Bus:
    return await Bus.open(BusConfig(connect=[endpoint], connect_timeout_ms=5000))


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




def wait_for_line(process, text: str, max_lines: int = 50) -> str:
    """Read the process's output until a line containing ``text``; on failure, kill it and show its output."""
    seen = []
    for _ in range(max_lines):
        line = process.stdout.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return line
    process.kill()
    raise AssertionError(f"never printed {text!r}:\n{''.join(seen)}{process.stdout.read()}")
