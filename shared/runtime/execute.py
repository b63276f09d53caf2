"""Executing a :class:`ServiceSpec`: everything it declares, in the order that loses nothing."""

from __future__ import annotations

from functools import partial

from shared.log import fields
from shared.runtime.calls import call
from shared.runtime.catch_up import catch_up, watch_and_catch_up
from shared.runtime.context import ServiceContext
from shared.runtime.end_of_stream import EndGuard
from shared.runtime.items import Applied
from shared.runtime.spec import ServiceSpec


def report_recovery(ctx: ServiceContext, recovered: Applied) -> None:
    """Count and log what the state got back from its store."""
    if recovered.applied:
        ctx.stats.count("recovered_items", recovered.applied)
    if recovered.bad:
        ctx.stats.count("unreadable_stored_items", recovered.bad)
        ctx.stats.error(f"store: {recovered.bad} unreadable item(s), e.g. {recovered.errors[-1]}")
    if recovered.applied or recovered.bad:
        ctx.log.info("state recovered from disk", extra=fields(items=recovered.applied, unreadable=recovered.bad))


async def execute(ctx: ServiceContext, spec: ServiceSpec) -> None:
    """Do what ``spec`` declares, in the order that loses nothing; returns when the service stops."""
    if spec.recovered is not None:
        report_recovery(ctx, spec.recovered)
    ctx.declare_publishers(spec.publishes)
    end = EndGuard(ctx, spec.end) if spec.end is not None else None
    for listen in [*spec.listen, *([end.listen()] if end else [])]:
        ctx.listen(listen)
    for key, answer in spec.answers.items():
        ctx.bus.serve(key, partial(call, answer))
    if spec.stats is not None:
        ctx.stats_sources.append(spec.stats)
    if spec.start is not None:
        await spec.start()
    for stream in spec.streams:
        ctx.stream(stream)
    for name, task in spec.tasks.items():
        ctx.spawn(task(), name)
    # the missed end last: it closes the books on what the other catch-ups brought back
    for item in [*spec.catch_up, *([end.catch_up()] if end else [])]:
        await catch_up(ctx, item)
        watch_and_catch_up(ctx, item)
    ctx.ready.set()
    try:
        if spec.main is not None:
            ctx.exit_code = await spec.main()
            ctx.stop.set()
        await ctx.stop.wait()
    finally:
        if spec.close is not None:
            spec.close()
