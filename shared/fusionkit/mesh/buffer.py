"""The bounded, drop-oldest hand-over from Zenoh's callback threads to one asyncio consumer.

Pure asyncio and threading (no Zenoh calls): a callback only pushes; the event loop takes.
See `fusionkit.mesh.bridge` for the threading model it serves.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["BufferClosed", "DropOldestBuffer", "LatestPerKey"]

log = logging.getLogger(__name__)

T = TypeVar("T")

#: A consumer taking items without ever waiting yields to the loop after this many items or
#: this long (s), whichever comes first: items may cost microseconds (a fused frame) or
#: milliseconds each (a registrar's body frame), and a signal or a query must not wait long.
_YIELD_EVERY = 64
_YIELD_AFTER_S = 0.02


class BufferClosed(Exception):
    """Raised by `DropOldestBuffer.get` once the buffer is closed and empty."""


class DropOldestBuffer(Generic[T]):
    """Bounded, thread-safe hand-off from Zenoh callback threads to one asyncio consumer.

    `push` may be called from any thread; it never blocks beyond a short lock and never calls
    Zenoh. When full, the oldest item is evicted (counted in `dropped`); `on_evict`, if given,
    is then called with it ON THE EVENT LOOP (e.g. to finalise a dropped Zenoh query).
    Every other method must be called on the event loop thread that created the buffer.

    Invariant: received == taken by the consumer + dropped + len(buffer).
    """

    def __init__(
        self,
        maxlen: int,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        on_evict: Callable[[T], None] | None = None,
    ) -> None:
        if not isinstance(maxlen, int) or maxlen < 1:
            raise ValueError(f"maxlen: must be an int >= 1, got {maxlen!r}")
        self._loop = loop if loop is not None else asyncio.get_running_loop()
        self._maxlen = maxlen
        self._on_evict = on_evict
        self._lock = threading.Lock()
        self._items: deque[T] = deque()
        self._evicted: list[T] = []  # awaiting on_evict on the loop
        self._wake_pending = False  # a call_soon_threadsafe wake-up is queued and not yet run
        self._closed = False
        self._event = asyncio.Event()
        self._streak = 0  # items returned since the consumer last waited
        self._turn_at = 0.0  # loop time the consumer last gave the loop a turn
        self._received = 0
        self._dropped = 0

    @property
    def maxlen(self) -> int:
        """Capacity (items)."""
        return self._maxlen

    @property
    def received(self) -> int:
        """Items pushed so far (any thread may read)."""
        return self._received

    @property
    def dropped(self) -> int:
        """Items lost: evicted when full, pushed after close/loop shutdown, discarded at close."""
        return self._dropped

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        return len(self._items)

    def push(self, item: T) -> None:
        """Append `item` (any thread). Schedules at most one loop wake-up per burst."""
        with self._lock:
            self._received += 1
            if self._closed:
                # Late arrival after close: drop our reference only (a Query is then finalised
                # by its destructor; we must not call Zenoh from this callback thread).
                self._dropped += 1
                return
            if len(self._items) >= self._maxlen:
                oldest = self._items.popleft()
                self._dropped += 1
                if self._on_evict is not None:
                    self._evicted.append(oldest)
            self._items.append(item)
            if self._wake_pending:
                return  # the queued wake-up will see this item too
            self._wake_pending = True
        try:
            self._loop.call_soon_threadsafe(self._wake)
        except RuntimeError:
            # The event loop is closed (callbacks can outlive it): nobody will consume.
            with self._lock:
                self._closed = True
                self._dropped += len(self._items)
                self._items.clear()
                self._evicted.clear()

    def _wake(self) -> None:
        """Loop thread: dispose of evicted items and wake the consumer."""
        with self._lock:
            self._wake_pending = False
            evicted, self._evicted = self._evicted, []
        if self._on_evict is not None:
            for item in evicted:
                try:
                    self._on_evict(item)
                except Exception:
                    log.exception("on_evict failed for a dropped item")
        self._event.set()

    async def get(self) -> T:
        """Loop thread: the oldest item, waiting for one. Raises BufferClosed when closed.

        A consumer that never catches up would never suspend here, and would starve every
        other task of its loop (stats, queries, stop): after ``_YIELD_EVERY`` items or
        ``_YIELD_AFTER_S`` taken without waiting, it gives the loop a turn first.
        """
        self._streak += 1
        if self._streak >= _YIELD_EVERY or self._loop.time() - self._turn_at >= _YIELD_AFTER_S:
            await asyncio.sleep(0)
            self._streak, self._turn_at = 0, self._loop.time()
        while True:
            with self._lock:
                if self._items:
                    return self._items.popleft()
                if self._closed:
                    raise BufferClosed
            self._streak = 0  # about to wait: the loop gets its turn anyway
            # No await between the check and clear(): _wake runs on this same thread.
            self._event.clear()
            await self._event.wait()
            self._turn_at = self._loop.time()

    def drain_nowait(self) -> list[T]:
        """Loop thread: take every buffered item at once (oldest first), without waiting."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
        return items

    def close(self) -> list[T]:
        """Loop thread: stop accepting items, wake the consumer; idempotent.

        Returns the items that were never consumed (buffered or awaiting eviction), so the
        owner can finalise them; they are counted as dropped.
        """
        with self._lock:
            if self._closed:
                return []
            self._closed = True
            leftover = self._evicted + list(self._items)
            self._dropped += len(self._items)
            self._items.clear()
            self._evicted = []
        self._event.set()
        return leftover


K = TypeVar("K")


class LatestPerKey(Generic[K, T]):
    """The newest item per key (e.g. per sensor), taken oldest key first: ``put`` replaces
    an item of the same key not taken yet (returning True: the caller counts the drop);
    ``get`` waits for an item. Loop thread only. So one worker serves every sensor fairly
    and never works on a frame a newer one of its sensor has made stale."""

    def __init__(self) -> None:
        self._items: dict[K, T] = {}  # insertion order: the key waiting longest first
        self._ready = asyncio.Event()

    def __len__(self) -> int:
        return len(self._items)

    def put(self, key: K, item: T) -> bool:
        """Hand over ``item`` for ``key``; True when it replaced one not taken yet."""
        replaced = self._items.pop(key, None) is not None
        self._items[key] = item
        self._ready.set()
        return replaced

    async def get(self) -> tuple[K, T]:
        """The (key, item) waiting longest; waits while there is none."""
        while not self._items:
            self._ready.clear()
            await self._ready.wait()
        key = next(iter(self._items))
        return key, self._items.pop(key)
