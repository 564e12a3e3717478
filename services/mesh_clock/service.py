"""The mesh clock service's coroutine (see the package docstring)."""

from __future__ import annotations

from fusionkit.mesh.clock import clock_handler
from fusionkit.mesh.service import ServiceContext

SERVICE = "mesh-clock"


async def main(ctx: ServiceContext) -> None:
    ctx.queryable(ctx.keys.clock(), clock_handler(ctx.keys))
    ctx.log.info("answering mesh time", extra={"fields": {"key": ctx.keys.clock()}})
    await ctx.stop.wait()
