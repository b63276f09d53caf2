"""The planner service: Zenoh wiring only (search in pareto.py, graph in graph.py)."""

from __future__ import annotations

from shared import keys
from shared.bus import Request
from shared.runtime import ServiceContext, run_service


async def serve(ctx: ServiceContext) -> None:
    async def answer_plan(request: Request) -> None:
        request.reply_err("the planner has no graph yet")

    ctx.bus.serve(keys.PLAN, answer_plan)
    ctx.ready.set()
    await ctx.stop.wait()


def main(argv: list[str] | None = None) -> int:
    return run_service("planner", serve, argv, description="Multi-objective planner service.")
