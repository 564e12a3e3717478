"""Publishers: streams that drop under congestion, control messages that block, latched state.

See `.bridge` for the threading model; a BLOCK put from asyncio goes through `put_blocking`.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any, Protocol, Self

import zenoh
import zenoh.ext as zext

from .entity import _key_expr

__all__ = [
    "LatchedPublisher",
    "control_publisher",
    "put_blocking",
    "stream_publisher",
    "wait_matching",
]

log = logging.getLogger(__name__)


def stream_publisher(
    session: zenoh.Session,
    key: str,
    *,
    encoding: zenoh.Encoding = zenoh.Encoding.APPLICATION_JSON,
) -> zenoh.Publisher:
    """Publisher for high-rate streams (body frames): CongestionControl.DROP,
    Priority.DATA_HIGH. `put` never blocks; under congestion samples are dropped after ~1 ms.
    Any thread; `undeclare()` when done.

    Not express: an express message takes a transmission batch of its own, and with the
    priority's few batch slots a burst of 4 sensors' frames on a loaded 2-core machine
    overflowed the queue and lost ~10 % of frames (measured here); without express, Zenoh
    batches only under back-pressure, so latency is the same when the link is idle.
    """
    return session.declare_publisher(
        _key_expr(key, "key"),
        encoding=encoding,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.DATA_HIGH,
        express=False,
    )


def control_publisher(
    session: zenoh.Session,
    key: str,
    *,
    encoding: zenoh.Encoding = zenoh.Encoding.APPLICATION_JSON,
) -> zenoh.Publisher:
    """Publisher for control messages / model uploads: CongestionControl.BLOCK (never drops;
    `put` may block while the link is congested — from asyncio use `put_blocking`).
    """
    return session.declare_publisher(
        _key_expr(key, "key"),
        encoding=encoding,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


async def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Loop thread: wait until ``publisher`` has a matching subscriber (True) or ``timeout_s``
    passes (False). A session that just joined learns the others' subscribers some time after
    its peers (declarations travel after the links): a one-shot put sent before that reaches
    no one, and nothing tells the sender."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    # a MatchingStatus whose truth value is always True (the stub says bool): read .matching
    while not _matching(publisher):
        if loop.time() >= deadline:
            return False
        await asyncio.sleep(0.02)
    return True


def _matching(publisher: zenoh.Publisher) -> bool:
    status: Any = publisher.matching_status
    return bool(status.matching)


class _Putter(Protocol):
    def put(self, payload: Any, *, attachment: Any = None) -> Any: ...


async def put_blocking(
    publisher: _Putter, payload: bytes, *, attachment: bytes | None = None
) -> None:
    """Loop thread: ``publisher.put(payload)`` in a worker thread, so a BLOCK put waiting on a
    congested link does not stall the event loop. Works for any publisher type here.
    """
    await asyncio.to_thread(publisher.put, payload, attachment=attachment)


class LatchedPublisher:
    """Publisher whose last value a late subscriber (`latched_subscriber`) gets at once.

    Built on zenoh.ext AdvancedPublisher with a 1-sample cache and publisher detection (so
    subscribers declared before this publisher also fetch it). Uses sequence numbers
    (sample-miss detection without heartbeat) rather than timestamps, so the session does not
    need ``timestamping/enabled``. Congestion control BLOCK by default (state, not streams):
    `put` may block under congestion — from asyncio use `put_blocking`. Any thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        encoding: zenoh.Encoding = zenoh.Encoding.APPLICATION_JSON,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
    ) -> None:
        self.key = key
        self._closed = False
        self._publisher = zext.declare_advanced_publisher(
            session,
            _key_expr(key, "key"),
            encoding=encoding,
            congestion_control=congestion_control,
            cache=zext.CacheConfig(max_samples=1),
            publisher_detection=True,
            # Without miss detection a cache needs HLC timestamps (timestamping/enabled).
            # zenoh's stub omits the defaults (None) of heartbeat and sporadic_heartbeat.
            sample_miss_detection=zext.MissDetectionConfig(),  # type: ignore[call-arg]
        )

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Publish and cache `payload` (replacing the previous value)."""
        self._publisher.put(payload, attachment=attachment)

    def close(self) -> None:
        """Undeclare (the cached value disappears with it); idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._publisher.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare latched publisher %s: %s", self.key, exc)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
