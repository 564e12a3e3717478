"""What every declared Zenoh entity of the bridge shares: key parsing, counters, one undeclare.

A subscriber, a queryable or a liveliness watcher is a Zenoh entity whose callback only pushes
into a `DropOldestBuffer`; the asyncio side reads the buffer's counters and, on close,
undeclares the entity exactly once (a Zenoh error then means the session closed first). See
`fusionkit.mesh.bridge` for the threading model.
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar, Generic, Self, TypeVar

import zenoh

from .buffer import BufferClosed, DropOldestBuffer
from .session import _zenoh_message

__all__ = ["BufferedEntity", "BufferedStream"]

log = logging.getLogger(__name__)

T = TypeVar("T")


def _key_expr(text: str, what: str) -> zenoh.KeyExpr:
    """Parse a key expression, raising ValueError naming `what` and Zenoh's reason."""
    try:
        return zenoh.KeyExpr(text)
    except (zenoh.ZError, TypeError) as exc:
        raise ValueError(
            f"{what}: {text!r} is not a valid Zenoh key expression: {_zenoh_message(exc)}"
        ) from None


class BufferedEntity(Generic[T]):
    """A declared Zenoh entity (`_entity`) on `key_expr` whose callback feeds `_buffer`.

    Subclasses set `key_expr`, `_buffer`, `_entity` and ``_closed = False`` in their
    constructor, and name the entity in `_kind` (for the log). Loop thread, except the
    counters, which any thread may read.
    """

    _kind: ClassVar[str] = "entity"
    key_expr: str
    _buffer: DropOldestBuffer[T]
    _entity: Any
    _closed: bool

    @property
    def received(self) -> int:
        """Items that arrived (including those later dropped)."""
        return self._buffer.received

    @property
    def dropped(self) -> int:
        """Items lost because the buffer was full (oldest evicted) or pending at close."""
        return self._buffer.dropped

    @property
    def closed(self) -> bool:
        return self._closed

    def _undeclare(self) -> bool:
        """Undeclare the entity the first time only; False when it was already closed."""
        if self._closed:
            return False
        self._closed = True
        try:
            self._entity.undeclare()
        except zenoh.ZError as exc:  # the session was closed first: already undeclared
            log.debug("undeclare %s %s: %s", self._kind, self.key_expr, exc)
        return True


class BufferedStream(BufferedEntity[T]):
    """A `BufferedEntity` read by ``async for``: items in arrival order until `close()`.

    Also an async context manager (closes on exit).
    """

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> T:
        try:
            return await self._buffer.get()
        except BufferClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        """Undeclare the entity and end iteration; idempotent; loop thread."""
        if self._undeclare():
            self._buffer.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()
