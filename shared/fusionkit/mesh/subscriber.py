"""Subscribers from asyncio: `AsyncSubscriber` and `latched_subscriber` (see `.bridge`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import zenoh
import zenoh.ext as zext

from .buffer import DropOldestBuffer
from .entity import BufferedStream, _key_expr

__all__ = ["AsyncSubscriber", "Received", "latched_subscriber"]


@dataclass(frozen=True, slots=True)
class Received:
    """One sample as delivered to asyncio.

    key: the concrete key of the sample. payload / attachment: raw bytes (attachment None if
    absent). t_received_ns: host wall clock (time.time_ns, ns) when Zenoh handed it to us.
    encoding: the sender's Zenoh encoding as text (e.g. ``application/json``).
    deleted: True for a DELETE sample (payload is then empty).
    """

    key: str
    payload: bytes
    attachment: bytes | None
    t_received_ns: int
    encoding: str = ""
    deleted: bool = False


def _received_from_sample(sample: zenoh.Sample) -> Received:
    """Callback thread: copy what we need out of a Zenoh sample (no Zenoh session calls)."""
    t_ns = time.time_ns()
    attachment = sample.attachment
    return Received(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        attachment=attachment.to_bytes() if attachment is not None else None,
        t_received_ns=t_ns,
        encoding=str(sample.encoding),
        deleted=sample.kind == zenoh.SampleKind.DELETE,  # pyo3 enum: compare with ==
    )


class AsyncSubscriber(BufferedStream[Received]):
    """Subscribe to `key_expr` and iterate the samples from asyncio.

    ``async for r in sub`` yields `Received` in arrival order; iteration ends after `close()`.
    Construct, iterate and close on the event loop thread. The Zenoh callback runs on zenoh's
    default indirect Python thread and only appends to a drop-oldest buffer of `maxlen` samples.
    `received` counts samples that arrived, `dropped` those lost to overflow (or discarded at
    close). Also an async context manager (closes on exit).

    latched=True declares a zenoh.ext AdvancedSubscriber that asks `LatchedPublisher`s for
    their cached last value (at declaration and when a publisher appears later); use
    `latched_subscriber` for readability.
    """

    _kind = "subscriber"

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        *,
        maxlen: int = 256,
        latched: bool = False,
    ) -> None:
        ke = _key_expr(key_expr, "key_expr")
        self.key_expr = key_expr
        self.latched = latched
        self._buffer: DropOldestBuffer[Received] = DropOldestBuffer(maxlen)
        self._closed = False
        # A plain Python callable = zenoh's default indirect thread (best throughput, §1.10).
        self._entity: Any
        if latched:
            self._entity = zext.declare_advanced_subscriber(
                session,
                ke,
                self._on_sample,
                history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1),
            )
        else:
            self._entity = session.declare_subscriber(ke, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback thread: convert and enqueue only."""
        self._buffer.push(_received_from_sample(sample))

    @property
    def pending(self) -> int:
        """Samples buffered and not yet consumed."""
        return len(self._buffer)

    def drain_nowait(self) -> list[Received]:
        """Take every buffered sample at once, oldest first (e.g. to keep only the latest)."""
        return self._buffer.drain_nowait()


def latched_subscriber(
    session: zenoh.Session, key_expr: str, *, maxlen: int = 256
) -> AsyncSubscriber:
    """An `AsyncSubscriber` that also receives each `LatchedPublisher`'s last value at once.

    Loop thread. The history arrives asynchronously right after declaration (a query to the
    publishers' caches); live samples follow as usual.
    """
    return AsyncSubscriber(session, key_expr, maxlen=maxlen, latched=True)
