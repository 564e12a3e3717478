"""The per-sensor port's images (``"t"`` threshold, ``"d"`` depth): subscribed only while asked.

One exposure's IR + depth is 848 kB and a sensor sends 30 a second, so the exporter does not
subscribe ``{p}/sensors/{id}/images`` until a client of the per-sensor port asks for an image
of that sensor, and drops the subscription when the last such client has gone. The newest
frame is kept undecoded; each reply (a PNG, base64) is made once per frame, when first asked.
"""

from __future__ import annotations

import asyncio
import contextlib

import orjson

from fusionkit.export.compat import (
    DEPTH_IMAGE,
    THRESHOLD_IMAGE,
    depth_png,
    error_reply,
    image_reply,
    threshold_png,
)
from fusionkit.mesh.bridge import AsyncSubscriber
from fusionkit.mesh.messages import MessageError
from fusionkit.mesh.messages.images import ImageFrameMsg

from .state import ExporterState, RawFrame

__all__ = ["ImageFeeds"]


class ImageFeeds:
    """Image subscriptions per sensor, reference-counted by the connections that asked."""

    def __init__(self, state: ExporterState):
        self.state = state
        self.latest: dict[str, RawFrame] = {}
        self._feeds: dict[str, tuple[AsyncSubscriber, asyncio.Task, int]] = {}

    def acquire(self, sensor: str) -> None:
        """A connection wants ``sensor``'s images (subscribes on the first)."""
        if sensor in self._feeds:
            sub, task, n = self._feeds[sensor]
            self._feeds[sensor] = (sub, task, n + 1)
            return
        sub = AsyncSubscriber(self.state.session, self.state.keys.sensor_images(sensor), maxlen=2)
        task = asyncio.ensure_future(self._keep(sensor, sub))
        self._feeds[sensor] = (sub, task, 1)

    def release(self, sensor: str) -> None:
        """A connection that acquired ``sensor`` has gone (the last one unsubscribes)."""
        sub, task, n = self._feeds[sensor]
        if n > 1:
            self._feeds[sensor] = (sub, task, n - 1)
            return
        del self._feeds[sensor]
        task.cancel()
        sub.close()
        self.latest.pop(sensor, None)

    def close(self) -> None:
        for sensor in list(self._feeds):
            while sensor in self._feeds:
                self.release(sensor)

    async def _keep(self, sensor: str, sub: AsyncSubscriber) -> None:
        with contextlib.suppress(asyncio.CancelledError):
            async for r in sub:
                self.latest[sensor] = RawFrame(r.payload, 0)

    def reply(self, sensor: str, letter: str) -> str:
        """The ``"t"`` or ``"d"`` reply of ``sensor``'s newest image frame, or an error reply."""
        raw = self.latest.get(sensor)
        what = "threshold" if letter == "t" else "depth"
        if raw is None:
            return orjson.dumps(
                error_reply(f"no {what} image from sensor {sensor!r} yet (ask again)", letter)
            ).decode()
        if raw.decoded is None:
            raw.decoded = {}
        cache: dict = raw.decoded
        if letter not in cache:
            try:
                msg = ImageFrameMsg.decode(raw.payload)
            except MessageError as exc:
                self.state.stats.count("decode_errors")
                return orjson.dumps(
                    error_reply(f"sensor {sensor!r} sent a malformed image: {exc}", letter)
                ).decode()
            if letter == "t":
                reply = image_reply(THRESHOLD_IMAGE, threshold_png(msg.ir))
            else:
                reply = image_reply(DEPTH_IMAGE, depth_png(msg.depth))
            cache[letter] = orjson.dumps(reply).decode()
        return cache[letter]
