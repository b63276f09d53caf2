"""The detector service: Zenoh wiring only (model, tracking and counting live beside it)."""

from __future__ import annotations

from shared.runtime import ServiceContext, run_service


async def serve(ctx: ServiceContext) -> None:
    ctx.ready.set()
    await ctx.stop.wait()


def main(argv: list[str] | None = None) -> int:
    return run_service("detector", serve, argv, description="Vehicle detector and per-edge counter service.")
