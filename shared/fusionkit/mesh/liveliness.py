"""Service presence on the mesh via Zenoh liveliness tokens.

A service declares ``{prefix}/alive/{service}/{instance}`` for as long as it runs
(`declare_alive`); others see it join and leave (`AliveWatcher`) or list who is there now
(`list_alive`). A process that exits or is killed leaves within milliseconds (its TCP link
closes); a frozen or partitioned one only after the transport lease (10 s by default).
Zenoh reports one join per key even if several sessions hold the same token, and the leave
only when the last of them goes.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Literal

import zenoh

from .buffer import DropOldestBuffer
from .entity import BufferedStream, _key_expr
from .queries import _check_timeout, _collect_replies

__all__ = ["AliveEvent", "AliveWatcher", "declare_alive", "list_alive"]


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token on `key` (a concrete key, no wildcards); any thread.

    Keep the returned token referenced while alive; ``token.undeclare()`` (or closing the
    session) announces the leave. Raises ValueError for an invalid or wildcard key.
    """
    ke = _key_expr(key, "key")
    if any(c in key for c in "*$"):
        raise ValueError(f"key: {key!r} contains a wildcard; a liveliness token needs a plain key")
    return session.liveliness().declare_token(ke)


@dataclass(frozen=True, slots=True)
class AliveEvent:
    """A token appeared ("join") or disappeared ("leave") on `key`."""

    kind: Literal["join", "leave"]
    key: str


class AliveWatcher(BufferedStream[AliveEvent]):
    """Track the liveliness tokens matching `key_expr`.

    Construct, iterate and close on the event loop thread. The liveliness subscriber is declared
    with history=True, so tokens that already exist arrive as "join" events shortly after
    construction. `alive` (a frozenset of keys) is updated as events arrive on Zenoh's callback
    thread, so it is current even if nobody iterates; ``async for ev in watcher`` yields
    `AliveEvent`s in arrival order from a drop-oldest buffer of `maxlen` events
    (`dropped` counts overflow; the `alive` set is unaffected by it). Also an async context
    manager.
    """

    _kind = "liveliness subscriber"

    def __init__(self, session: zenoh.Session, key_expr: str, *, maxlen: int = 1024) -> None:
        ke = _key_expr(key_expr, "key_expr")
        self.key_expr = key_expr
        self._buffer: DropOldestBuffer[AliveEvent] = DropOldestBuffer(maxlen)
        self._lock = threading.Lock()
        self._alive: frozenset[str] = frozenset()
        self._closed = False
        self._entity = session.liveliness().declare_subscriber(ke, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback thread: update the live set and enqueue the event (no Zenoh calls)."""
        key = str(sample.key_expr)
        # pyo3 enums have no .name (pitfall 9): compare with ==.
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self._alive = self._alive | {key} if joined else self._alive - {key}
        self._buffer.push(AliveEvent("join" if joined else "leave", key))

    @property
    def alive(self) -> frozenset[str]:
        """Keys whose token is currently alive (any thread may read)."""
        return self._alive


async def list_alive(session: zenoh.Session, key_expr: str, timeout_s: float = 1.0) -> list[str]:
    """Keys of the live tokens matching `key_expr`, sorted; loop thread.

    Returns as soon as Zenoh has every answer (typically ~1 ms on loopback), at the latest after
    `timeout_s` seconds. Raises ValueError for an invalid key expression.
    """
    timeout_s = _check_timeout(timeout_s)
    ke = _key_expr(key_expr, "key_expr")

    def convert(reply: zenoh.Reply) -> str | None:
        sample = reply.ok
        return str(sample.key_expr) if sample is not None else None

    def start(handler: zenoh.handlers.Callback) -> None:
        session.liveliness().get(ke, handler, timeout=timeout_s)

    keys = await _collect_replies(start, convert, timeout_s, f"liveliness get {key_expr!r}")
    return sorted({k for k in keys if k is not None})
