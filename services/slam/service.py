"""The slam service: Zenoh wiring only (the SLAM itself lives in system.py and friends)."""

from __future__ import annotations

from shared.runtime import ServiceContext, run_service


async def serve(ctx: ServiceContext) -> None:
    ctx.ready.set()
    await ctx.stop.wait()


def main(argv: list[str] | None = None) -> int:
    return run_service("slam", serve, argv, description="Stereo visual SLAM service.")
