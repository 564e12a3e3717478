"""``/api/v1/stream``: every fused frame pushed to each WebSocket client, latest-frame per client.

A client connects to ``ws://HOST:8083/api/v1/stream[?users=1,3][&joints=Head,HandLeft]`` and
gets one text message ``{"type": "frame", ...the v1 frame}`` per fused frame. Each client has
a :class:`~.output.LatestSlot` and a sender task of its own: a client that reads slowly (or
never) only blocks its own sender, which skips to the newest frame when it can send again; the
frames it missed are counted (``ws_dropped``). Frames are encoded once per filter, not per
client. A bad query is refused before the upgrade (400, JSON error); text the client sends is
ignored, a binary message gets an error message back, a message over 4 KiB closes that
connection (1009; documented in docs/exporter.md); the number of clients is bounded
(``--max-clients``; 503 beyond).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket

import orjson
from aiohttp import WSMsgType, web

from fusionkit.export.frame_v1 import FrameFilter
from fusionkit.mesh.messages import FusedFrameMsg

from .output import LatestSlot
from .state import ExporterState

__all__ = ["StreamHub", "add_stream_routes"]

#: Bytes a client's connection may hold unsent before its sender waits (aiohttp's buffer; the
#: kernel's send buffer is set to the same): what a slow client costs at most, about 25
#: frames of one user.
WRITE_BUFFER = 64 * 1024

#: The key of the hub in the aiohttp app.
HUB = web.AppKey("stream_hub", "StreamHub")


class _Client:
    def __init__(self, ws: web.WebSocketResponse, select: FrameFilter):
        self.ws, self.select = ws, select
        self.slot: LatestSlot[FusedFrameMsg] = LatestSlot()
        self.sent = 0


class StreamHub:
    """The stream's clients as one output (``name`` "ws"): ``offer`` hands the frame to every
    client's slot."""

    name = "ws"

    def __init__(self, state: ExporterState, max_clients: int = 256):
        self.state, self.max_clients = state, max_clients
        self.clients: set[_Client] = set()
        self.connected = 0
        self.refused = 0
        self._dropped_gone = 0  # drops of clients that have left
        self._sent_gone = 0

    async def start(self) -> None:
        pass

    def offer(self, frame: FusedFrameMsg) -> None:
        for c in self.clients:
            c.slot.put(frame)

    async def stop(self) -> None:
        for c in list(self.clients):
            with contextlib.suppress(Exception):
                await c.ws.close(code=1001, message=b"exporter stopping")

    def stats(self) -> dict[str, int | float]:
        return {
            "clients": len(self.clients),
            "connected": self.connected,
            "refused": self.refused,
            "sent": self._sent_gone + sum(c.sent for c in self.clients),
            "dropped": self._dropped_gone + sum(c.slot.dropped for c in self.clients),
        }

    def payload(self, frame: FusedFrameMsg, select: FrameFilter) -> str:
        """The stream message of ``frame`` for ``select`` (encoded once per frame and filter)."""
        return self.state.encoded(
            frame,
            ("stream", select.key),
            lambda: orjson.dumps({"type": "frame", **self.state.frame_v1(frame, select)}).decode(),
        )

    async def _send(self, c: _Client) -> None:
        try:
            while True:
                frame = await c.slot.get()
                # send_str waits while the client's socket buffer is full: only this task waits
                await c.ws.send_str(self.payload(frame, c.select))
                c.sent += 1
        except (ConnectionError, RuntimeError):  # the client went away mid-send
            await c.ws.close()

    async def handle(self, request: web.Request) -> web.StreamResponse:
        try:
            select = FrameFilter.parse(request.query)
        except ValueError as exc:
            self.state.stats.count("bad_requests")
            raise web.HTTPBadRequest(
                text=orjson.dumps({"error": str(exc)}).decode(), content_type="application/json"
            ) from None
        if len(self.clients) >= self.max_clients:
            self.refused += 1
            raise web.HTTPServiceUnavailable(
                text=orjson.dumps(
                    {"error": f"too many stream clients ({self.max_clients}; --max-clients)"}
                ).decode(),
                content_type="application/json",
            )
        # no per-message deflate: it would compress every frame once per client
        ws = web.WebSocketResponse(
            heartbeat=20.0, max_msg_size=4096, compress=False, writer_limit=WRITE_BUFFER
        )
        _bound_send_buffer(request)
        await ws.prepare(request)
        c = _Client(ws, select)
        self.clients.add(c)
        self.connected += 1
        if self.state.frame is not None:
            c.slot.put(self.state.frame)  # the newest frame at once, not at the next tick
        sender = asyncio.ensure_future(self._send(c))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.BINARY:
                    self.state.stats.count("bad_requests")
                    await ws.send_str('{"type":"error","error":"binary messages are not accepted"}')
                # text from the client is ignored (the stream takes no commands)
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
            self.clients.discard(c)
            self._dropped_gone += c.slot.dropped
            self._sent_gone += c.sent
        return ws


def _bound_send_buffer(request: web.Request) -> None:
    """A small kernel send buffer for this client (loopback's default grows to megabytes): a
    client that stops reading is noticed within a second, not after a minute of frames."""
    sock = None if request.transport is None else request.transport.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, WRITE_BUFFER)


def add_stream_routes(app: web.Application, state: ExporterState) -> None:
    """``GET /api/v1/stream`` (WebSocket) on the hub that ``state.outputs`` holds."""
    hub = next((o for o in state.outputs if isinstance(o, StreamHub)), None)
    if hub is None:
        return
    app[HUB] = hub

    async def close_clients(_app: web.Application) -> None:
        await hub.stop()  # the server's shutdown waits for open handlers: close them first

    app.on_shutdown.append(close_clients)
    app.router.add_get("/api/v1/stream", hub.handle)
