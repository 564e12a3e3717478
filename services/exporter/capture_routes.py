"""REST routes of the captures (added to the HTTP app through ``http_app.ROUTE_HOOKS``).

``GET /api/v1/captures``                 {"recording": name | null, "captures": [manifest, ...]}
``GET /api/v1/captures/{name}``          one capture's manifest (while it records: ``frames`` on
                                         disk and ``frames_received`` so far)
``POST /api/v1/captures``                start one; body (optional) ``{"name": str, "users": [id]}``
                                         -> 201 and its manifest
``POST /api/v1/captures/{name}/stop``    stop it -> 200 and its final manifest (frames,
                                         duration_s, per user the BVH file and its frames)

Errors are ``{"error": ...}``: 400 for a malformed body (naming the field), 404 for an unknown
capture, 409 while another capture records, for a name in use or stopping one that is not
recording, 503 when the exporter runs without captures (``--no-captures``).
"""

from __future__ import annotations

from typing import Any

import orjson
from aiohttp import web

from .api_v1 import json_error, json_reply
from .capture import CaptureError, CaptureOutput
from .state import ExporterState

__all__ = ["add_capture_routes", "parse_start"]

#: At most this many user ids in a start request.
MAX_USERS = 64


def parse_start(body: bytes) -> tuple[str | None, frozenset[int] | None]:
    """A start request's body -> (name or None, user ids or None); ValueError naming the field."""
    if not body.strip():
        return None, None
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        raise ValueError('body: not JSON; expected {"name": str, "users": [id, ...]}') from None
    if type(data) is not dict:
        raise ValueError('body: expected a JSON object {"name": str, "users": [id, ...]}')
    unknown = sorted(set(data) - {"name", "users"})
    if unknown:
        names = ", ".join(map(repr, unknown[:4]))
        raise ValueError(f"unknown field(s) {names}; known: name, users")
    name = data.get("name")
    if name is not None and type(name) is not str:
        raise ValueError(f"name: expected a string, got {type(name).__name__}")
    users = data.get("users")
    if users is None:
        return name, None
    if type(users) is not list or len(users) > MAX_USERS:
        raise ValueError(f"users: expected a list of at most {MAX_USERS} user ids")
    for i, u in enumerate(users):
        if type(u) is not int or u < 0:
            raise ValueError(f"users[{i}]: expected a user id (an integer >= 0), got {u!r}")
    return name, frozenset(users)


def _output(state: ExporterState) -> CaptureOutput | None:
    return next((o for o in state.outputs if isinstance(o, CaptureOutput)), None)


def add_capture_routes(app: web.Application, state: ExporterState) -> None:
    """The routes above, on the exporter's HTTP app."""

    def captures() -> CaptureOutput:
        out = _output(state)
        if out is None:
            raise CaptureError(503, "captures are off (the exporter runs with --no-captures)")
        return out

    async def reply(work) -> web.Response:
        try:
            data, status = await work()
        except CaptureError as exc:
            return json_error(exc.status, str(exc))
        return json_reply(data, status)

    async def list_all(_request: web.Request) -> web.Response:
        async def work() -> tuple[Any, int]:
            out = captures()
            return {"recording": out.recording, "captures": out.list_captures()}, 200

        return await reply(work)

    async def one(request: web.Request) -> web.Response:
        async def work() -> tuple[Any, int]:
            return captures().capture(request.match_info["name"]), 200

        return await reply(work)

    async def start(request: web.Request) -> web.Response:
        async def work() -> tuple[Any, int]:
            out = captures()
            try:
                name, users = parse_start(await request.read())
            except ValueError as exc:
                raise CaptureError(400, str(exc)) from None
            return await out.start_capture(name, users), 201

        return await reply(work)

    async def stop(request: web.Request) -> web.Response:
        async def work() -> tuple[Any, int]:
            return await captures().stop_capture(request.match_info["name"]), 200

        return await reply(work)

    app.router.add_get("/api/v1/captures", list_all)
    app.router.add_post("/api/v1/captures", start)
    app.router.add_get("/api/v1/captures/{name}", one)
    app.router.add_post("/api/v1/captures/{name}/stop", stop)
