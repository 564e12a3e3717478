"""The HTTP port's aiohttp application (``--http-port``, 8083): the REST API, the v1 stream,
``GET /frame`` and the viewer's static files.

Routes come from :data:`ROUTE_HOOKS`, each ``hook(app, state)`` adding its own: a new part of
the exporter (captures, ...) adds one line there. The viewer's files in
``services/exporter/static/`` are served at ``/`` (``/`` is its ``index.html``) once that
directory exists. An error anywhere is a JSON ``{"error": "..."}`` with its status, also for
unknown paths and methods.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from pathlib import Path

from aiohttp import web

from .api_v1 import add_v1_routes, json_error
from .capture_routes import add_capture_routes
from .state import ExporterState
from .stream import add_stream_routes

__all__ = ["ROUTE_HOOKS", "STATIC_DIR", "make_app"]

#: The viewer's files (created by the viewer's part of the exporter).
STATIC_DIR = Path(__file__).with_name("static")

RouteHook = Callable[[web.Application, ExporterState], None]

#: Every part that adds routes to the HTTP app, in order. The static files come last.
ROUTE_HOOKS: list[RouteHook] = [
    add_v1_routes,
    add_stream_routes,
    add_capture_routes,
]

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def json_errors(state: ExporterState) -> Callable:
    """The middleware that turns every error into JSON ``{"error": ...}``: HTTP errors with
    their status (one that already is JSON passes), a handler's bug into a 500 that is counted
    in ``errors`` and logged (the first few in full): the server keeps serving."""
    logged = [0]

    @web.middleware
    async def middleware(request: web.Request, handler: Handler) -> web.StreamResponse:
        try:
            return await handler(request)
        except web.HTTPException as exc:
            if exc.content_type == "application/json" or exc.status < 400:
                raise
            if exc.status == 404:
                return json_error(404, f"no such resource: {request.path[:200]}")
            if exc.status == 405:
                where = request.path[:200]
                return json_error(405, f"method {request.method} is not allowed on {where}")
            return json_error(exc.status, exc.reason)
        except Exception as exc:
            state.stats.count("errors")
            if logged[0] < 5:
                logged[0] += 1
                state.log.exception("%s %s failed", request.method, request.path[:200])
            return json_error(500, f"internal error on {request.path[:200]}: {exc!r:.200}")

    return middleware


def add_static_routes(app: web.Application, static_dir: Path = STATIC_DIR) -> None:
    """The viewer: ``/`` is ``index.html``, every other file of the directory at its relative
    path (one route per file, listed at start: nothing outside it can be asked for)."""
    if not (static_dir / "index.html").is_file():
        return

    def serve(path: Path) -> Handler:
        async def handler(_request: web.Request) -> web.StreamResponse:
            return web.FileResponse(path)

        return handler

    app.router.add_get("/", serve(static_dir / "index.html"))
    for path in sorted(static_dir.rglob("*")):
        if path.is_file() and not path.name.startswith("."):
            app.router.add_get("/" + path.relative_to(static_dir).as_posix(), serve(path))


def make_app(state: ExporterState, static_dir: Path = STATIC_DIR) -> web.Application:
    """The HTTP app: every hook's routes, then the viewer's files."""
    app = web.Application(middlewares=[json_errors(state)], client_max_size=64 * 1024)
    for hook in ROUTE_HOOKS:
        hook(app, state)
    add_static_routes(app, static_dir)
    return app
