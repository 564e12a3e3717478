"""The original FusionKit's polling WebSockets: the fused output (``--fusionkit-port``, 8082,
the original's port 82) and one sensor's raw data (``--sensor-port``, 8081, the original
SensorServer's 81).

A client opens a WebSocket (any path on the fused port; ``/sensor/<id>`` or ``?sensor=<id>``
on the sensor port) and sends one-letter text requests; each is answered by one JSON text
message (:mod:`fusionkit.export.compat`). Fused port: ``"s"`` skeletons (32), ``"m"`` markers
(4). Sensor port: ``"s"`` the sensor's raw skeletons (32; rated with the predicted errors when
error-predict runs, else the bodies), ``"m"`` its marker candidates (4, camera space) and
``"b"`` their IR blobs (1024), both empty while the sensor publishes no markers, ``"t"`` /
``"d"`` the threshold / depth image (768 / 8, base64 PNG: a connection's first image request
subscribes the sensor's images, so it, and any before an image has arrived, gets an error
reply: ask again). Whitespace around a letter is ignored. Anything
else (another letter, longer text, a binary message) gets ``{"type": -1, "error": ...}`` and
the connection stays open; a message over 64 KiB closes that connection (1009), never the
server. Each port takes at most ``--max-clients`` connections (more get 503). A request
waits only for its own reply: a client that does not read blocks itself.
"""

from __future__ import annotations

import orjson
from aiohttp import WSMsgType, web

from fusionkit.export.compat import (
    blobs_reply,
    error_reply,
    markers_reply,
    raw_skeletons_reply,
    sensor_blobs,
    sensor_markers,
    skeletons_reply,
)
from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import BodyFrameMsg, MarkerFrameMsg, MessageError, RatedFrameMsg

from .api_v1 import json_error
from .images import ImageFeeds
from .state import ExporterState, RawFrame

__all__ = ["make_fused_app", "make_sensor_app"]

#: A client message larger than this closes its connection (aiohttp: 1009 message too big).
MAX_MESSAGE = 64 * 1024
#: A rated frame older than this is not used for ``"s"``: the bodies are newer.
RATED_FRESH_NS = 1_000_000_000


def _dumps(d: dict) -> str:
    return orjson.dumps(d).decode()


async def _poll_loop(ws: web.WebSocketResponse, state: ExporterState, answer) -> None:
    """Answer each request with ``answer(letter) -> str``; bad requests get an error reply."""
    async for msg in ws:
        if msg.type == WSMsgType.TEXT:
            letter = msg.data.strip()
            state.stats.count("compat_requests")
            try:
                reply = answer(letter) if len(letter) == 1 else None
            except Exception as exc:  # a bug costs this reply, not the connection
                state.stats.count("errors")
                state.log.exception("request %r failed", letter)
                reply = _dumps(error_reply(f"internal error: {exc!r:.200}", letter))
            if reply is None:
                state.stats.count("bad_requests")
                shown = letter if len(letter) <= 16 else letter[:16] + "..."
                reply = _dumps(error_reply(f"unknown request {shown!r}", letter))
        elif msg.type == WSMsgType.BINARY:
            state.stats.count("bad_requests")
            reply = _dumps(error_reply("binary messages are not requests: send a letter as text"))
        else:
            continue
        await ws.send_str(reply)


class _Connections:
    """The open WebSockets of one port: at most ``limit`` (another gets 503), closed (1001)
    when the exporter stops."""

    def __init__(self, state: ExporterState, limit: int, counter: str):
        self.state, self.limit, self.counter = state, limit, counter
        self.open: set[web.WebSocketResponse] = set()

    async def accept(self, request: web.Request, hint: str) -> web.StreamResponse:
        """The prepared WebSocket, or the JSON error reply to send instead."""
        ws = web.WebSocketResponse(max_msg_size=MAX_MESSAGE, heartbeat=20.0)
        if not ws.can_prepare(request).ok:
            return json_error(400, f"this port speaks WebSocket: connect and send {hint}")
        if len(self.open) >= self.limit:
            self.state.stats.count("refused")
            return json_error(503, f"too many connections ({self.limit}; --max-clients)")
        await ws.prepare(request)
        self.state.stats.count(self.counter)
        self.open.add(ws)
        return ws

    async def close_all(self, _app: web.Application) -> None:
        for ws in list(self.open):
            await ws.close(code=1001, message=b"exporter stopping")


def make_fused_app(state: ExporterState, max_clients: int = 256) -> web.Application:
    """The fused compat port: ``"s"`` and ``"m"`` on a WebSocket at any path."""
    conns = _Connections(state, max_clients, "compat_clients")

    def answer(letter: str) -> str | None:
        f = state.frame
        if letter == "s":
            return state.encoded(f, "compat_s", lambda: _dumps(skeletons_reply(f)))
        if letter == "m":
            return state.encoded(f, "compat_m", lambda: _dumps(markers_reply(state.markers_for(f))))
        return None

    async def handle(request: web.Request) -> web.StreamResponse:
        ws = await conns.accept(request, "'s' or 'm'")
        if not isinstance(ws, web.WebSocketResponse):
            return ws
        try:
            await _poll_loop(ws, state, answer)
        finally:
            conns.open.discard(ws)
        return ws

    app = web.Application()
    app.on_shutdown.append(conns.close_all)
    app.router.add_get("/{tail:.*}", handle)
    return app


def _raw_skeletons(state: ExporterState, sensor: str) -> str:
    """The sensor's newest rated frame (with errors) if fresh, else its newest bodies."""
    rated, bodies = state.rated.get(sensor), state.bodies.get(sensor)
    use_rated = rated is not None and (
        bodies is None or bodies.t_received_ns - rated.t_received_ns < RATED_FRESH_NS
    )
    raw: RawFrame | None = rated if use_rated else bodies
    if raw is None:
        known = ", ".join(sorted(set(state.bodies) | set(state.rated))) or "none yet"
        return _dumps(error_reply(f"no frame from sensor {sensor!r} yet (sensors: {known})", "s"))

    def build(payload: bytes) -> str:
        if use_rated:
            m = RatedFrameMsg.decode(payload)
            return _dumps(raw_skeletons_reply(m.frame, m.errors_cm))
        return _dumps(raw_skeletons_reply(BodyFrameMsg.decode(payload).frame))

    try:
        return state.decode_raw(raw, build)
    except MessageError as exc:
        return _dumps(error_reply(f"sensor {sensor!r} sent a malformed frame: {exc}", "s"))


def _sensor_markers(state: ExporterState, sensor: str, letter: str) -> str:
    """``"m"`` (markers, camera space) or ``"b"`` (their IR blobs) of the sensor's newest marker
    frame; empty lists while the sensor has published none."""
    raw = state.sensor_markers.get(sensor)
    if raw is None:
        return _dumps(markers_reply() if letter == "m" else blobs_reply())

    def build(payload: bytes) -> dict[str, str]:
        m = MarkerFrameMsg.decode(payload)
        return {
            "m": _dumps(markers_reply(sensor_markers(m))),
            "b": _dumps(blobs_reply(sensor_blobs(m))),
        }

    try:
        return state.decode_raw(raw, build)[letter]
    except MessageError as exc:
        return _dumps(error_reply(f"sensor {sensor!r} sent malformed markers: {exc}", letter))


def make_sensor_app(state: ExporterState, max_clients: int = 256) -> web.Application:
    """The per-sensor compat port: ``/sensor/<id>`` or ``/?sensor=<id>``."""
    images = ImageFeeds(state)
    conns = _Connections(state, max_clients, "sensor_clients")

    def answer(sensor: str, letter: str, wants_images: list[bool]) -> str | None:
        if letter == "s":
            return _raw_skeletons(state, sensor)
        if letter in ("m", "b"):
            return _sensor_markers(state, sensor, letter)
        if letter in ("t", "d"):
            if not wants_images[0]:  # this connection asks for images: subscribe them
                wants_images[0] = True
                images.acquire(sensor)
            return images.reply(sensor, letter)
        return None

    async def handle(request: web.Request) -> web.StreamResponse:
        sensor = request.match_info.get("sensor") or request.query.get("sensor")
        if not sensor:
            known = ", ".join(sorted(set(state.bodies) | set(state.rated))) or "none yet"
            return json_error(
                400, f"choose a sensor: /sensor/<id> or ?sensor=<id> (sensors: {known})"
            )
        try:
            validate_id("sensor", sensor)
        except ValueError as exc:
            return json_error(400, str(exc))
        ws = await conns.accept(request, "'s'")
        if not isinstance(ws, web.WebSocketResponse):
            return ws
        wants_images = [False]
        try:
            await _poll_loop(ws, state, lambda letter: answer(sensor, letter, wants_images))
        finally:
            conns.open.discard(ws)
            if wants_images[0]:
                images.release(sensor)
        return ws

    async def close_images(_app: web.Application) -> None:
        images.close()

    app = web.Application()
    app.on_shutdown.append(conns.close_all)
    app.on_cleanup.append(close_images)
    app.router.add_get("/sensor/{sensor}", handle)
    app.router.add_get("/", handle)
    return app
