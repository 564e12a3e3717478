"""The marker-extract coroutine (see the package docstring). Work in progress: the mesh side
is wired once the marker core and the image message exist."""

from __future__ import annotations

from functools import partial

from fusionkit.mesh.service import ServiceContext

SERVICE = "marker-extract"


async def main(ctx: ServiceContext, sensors: str) -> None:
    ctx.log.warning("marker extraction is not wired yet; idle", extra={"fields": {"s": sensors}})
    await ctx.stop.wait()


def build(args) -> partial:
    return partial(main, sensors=args.sensors or "*")


def add_arguments(parser) -> None:
    g = parser.add_argument_group("marker-extract")
    g.add_argument("--sensors", help="which sensors: an id or '*' (all)")
