"""asyncio bridge over zenoh-python's synchronous callback API (eclipse-zenoh 1.10).

Threading model (why it looks like this: the project's zenoh-notes.md, §1.10 and pitfalls):

* Zenoh calls our Python callbacks on its own threads — subscriber/queryable callbacks on the
  "indirect" Python thread zenoh starts per entity, `get` reply callbacks (``indirect=False``)
  on a Zenoh network thread. A callback only converts/appends to a `DropOldestBuffer` and, once
  per burst, schedules a wake-up with ``loop.call_soon_threadsafe``. It never calls Zenoh
  (replying, dropping a query, undeclaring) — that happens on the event loop.
* Everything else in this module (constructors, ``close()``, iteration, ``aget``) runs on the
  event loop thread. Blocking Zenoh work (a BLOCK put) goes to a worker thread.
* Buffers are bounded and drop the OLDEST item when full, so a slow consumer loses stale
  samples instead of stalling Zenoh's receive thread (a full FIFO channel would starve every
  other subscription of the session).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, Self, TypeVar

import zenoh
import zenoh.ext as zext

from .session import _zenoh_message

__all__ = [
    "AsyncQueryable",
    "AsyncSubscriber",
    "BufferClosed",
    "DropOldestBuffer",
    "LatchedPublisher",
    "QueryHandler",
    "QueryRequest",
    "Received",
    "Reply",
    "aget",
    "control_publisher",
    "latched_subscriber",
    "put_blocking",
    "stream_publisher",
]

log = logging.getLogger(__name__)

T = TypeVar("T")

#: A consumer taking items without ever waiting yields to the loop this often.
_YIELD_EVERY = 64
R = TypeVar("R")

#: Extra time (s) an `aget` waits beyond the Zenoh query timeout for Zenoh's "done" signal.
_DONE_GRACE_S = 1.0


def _key_expr(text: str, what: str) -> zenoh.KeyExpr:
    """Parse a key expression, raising ValueError naming `what` and Zenoh's reason."""
    try:
        return zenoh.KeyExpr(text)
    except (zenoh.ZError, TypeError) as exc:
        raise ValueError(
            f"{what}: {text!r} is not a valid Zenoh key expression: {_zenoh_message(exc)}"
        ) from None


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
        other task of its loop (stats, queries, stop): every ``_YIELD_EVERY`` items taken
        without waiting, it gives the loop a turn first.
        """
        self._streak += 1
        if self._streak >= _YIELD_EVERY:
            self._streak = 0
            await asyncio.sleep(0)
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


# ---------------------------------------------------------------------------- subscribers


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


class AsyncSubscriber:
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
        self._subscriber: Any
        if latched:
            self._subscriber = zext.declare_advanced_subscriber(
                session,
                ke,
                self._on_sample,
                history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1),
            )
        else:
            self._subscriber = session.declare_subscriber(ke, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback thread: convert and enqueue only."""
        self._buffer.push(_received_from_sample(sample))

    @property
    def received(self) -> int:
        """Samples that arrived (including those later dropped)."""
        return self._buffer.received

    @property
    def dropped(self) -> int:
        """Samples lost because the buffer was full (oldest evicted) or discarded at close."""
        return self._buffer.dropped

    @property
    def pending(self) -> int:
        """Samples buffered and not yet consumed."""
        return len(self._buffer)

    @property
    def closed(self) -> bool:
        return self._closed

    def drain_nowait(self) -> list[Received]:
        """Take every buffered sample at once, oldest first (e.g. to keep only the latest)."""
        return self._buffer.drain_nowait()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> Received:
        try:
            return await self._buffer.get()
        except BufferClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        """Undeclare the subscriber and end iteration; idempotent; loop thread."""
        if self._closed:
            return
        self._closed = True
        try:
            self._subscriber.undeclare()
        except zenoh.ZError as exc:  # the session was closed first: already undeclared
            log.debug("undeclare subscriber %s: %s", self.key_expr, exc)
        self._buffer.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()


def latched_subscriber(
    session: zenoh.Session, key_expr: str, *, maxlen: int = 256
) -> AsyncSubscriber:
    """An `AsyncSubscriber` that also receives each `LatchedPublisher`'s last value at once.

    Loop thread. The history arrives asynchronously right after declaration (a query to the
    publishers' caches); live samples follow as usual.
    """
    return AsyncSubscriber(session, key_expr, maxlen=maxlen, latched=True)


# ---------------------------------------------------------------------------- queries


@dataclass(frozen=True, slots=True)
class Reply:
    """One reply to `aget`.

    key: the replying key (for an error reply: the queried key expression).
    payload: raw reply bytes (for an error: the error payload). ok: False for `reply_err`.
    error: the error payload decoded as UTF-8 (None when ok).
    """

    key: str
    payload: bytes
    ok: bool
    error: str | None


async def _collect_replies(
    start: Callable[[zenoh.handlers.Callback], object],
    convert: Callable[[zenoh.Reply], R],
    timeout_s: float,
    what: str,
) -> list[R]:
    """Run a Zenoh get with a direct callback and await its completion from asyncio.

    `start(handler)` issues the get on the loop thread. Replies are converted on Zenoh's network
    thread (``indirect=False``: no Python thread per query) and appended; Zenoh's "done" (all
    queryables finished, or the query timed out) resolves a Future via call_soon_threadsafe.
    """
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()
    results: list[R] = []

    def on_reply(reply: zenoh.Reply) -> None:  # Zenoh network thread
        try:
            results.append(convert(reply))
        except Exception:
            log.exception("%s: could not convert a reply", what)

    def resolve() -> None:  # loop thread
        if not done.done():
            done.set_result(None)

    def on_done() -> None:  # Zenoh thread, or this thread if nothing matched
        with contextlib.suppress(RuntimeError):  # loop closed: nobody is waiting any more
            loop.call_soon_threadsafe(resolve)

    start(zenoh.handlers.Callback(on_reply, on_done, indirect=False))
    try:
        # Zenoh enforces timeout_s itself; the grace only guards against a lost "done".
        await asyncio.wait_for(done, timeout_s + _DONE_GRACE_S)
    except TimeoutError:
        log.warning("%s: no completion from Zenoh within %.1f s", what, timeout_s + _DONE_GRACE_S)
    return list(results)


def _check_timeout(timeout_s: float) -> float:
    if not isinstance(timeout_s, int | float) or not timeout_s > 0:
        raise ValueError(f"timeout_s: must be a positive number of seconds, got {timeout_s!r}")
    return float(timeout_s)


async def aget(
    session: zenoh.Session,
    selector: str,
    *,
    payload: bytes | None = None,
    timeout_s: float = 2.0,
) -> list[Reply]:
    """Query `selector` (``key_expr[?k=v;...]``, wildcards allowed) and return all replies.

    Loop thread. Targets ALL matching queryables, no consolidation (every reply is kept, in
    arrival order). Returns when every queryable has finished (promptly, not at the timeout)
    or after `timeout_s` seconds with whatever arrived. Raises ValueError for a bad selector.
    """
    timeout_s = _check_timeout(timeout_s)
    try:
        parsed = zenoh.Selector(selector)
    except (zenoh.ZError, TypeError) as exc:
        raise ValueError(
            f"selector: {selector!r} is not a valid Zenoh selector: {_zenoh_message(exc)}"
        ) from None
    query_key = str(parsed.key_expr)

    def convert(reply: zenoh.Reply) -> Reply:
        sample = reply.ok
        if sample is not None:
            return Reply(str(sample.key_expr), sample.payload.to_bytes(), True, None)
        raw = reply.err.payload.to_bytes()
        return Reply(query_key, raw, False, raw.decode("utf-8", errors="replace"))

    def start(handler: zenoh.handlers.Callback) -> None:
        session.get(
            selector,
            handler,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s,
            payload=payload,
        )

    return await _collect_replies(start, convert, timeout_s, f"get {selector!r}")


@dataclass(frozen=True, slots=True)
class QueryRequest:
    """A query as seen by an `AsyncQueryable` handler.

    key_expr: the queried key expression (may contain wildcards: reply only on keys that
    intersect it). parameters: the selector's ``?k=v;...`` part. payload: the query body.
    """

    key_expr: str
    parameters: dict[str, str]
    payload: bytes | None


#: async (QueryRequest) -> iterable of (reply key, reply payload). A plain function is accepted.
QueryHandler = Callable[
    [QueryRequest], Awaitable[Iterable[tuple[str, bytes]]] | Iterable[tuple[str, bytes]]
]


def _finalise(query: zenoh.Query) -> None:
    """Loop thread: tell the querier this queryable is done with `query`."""
    try:
        query.drop()
    except zenoh.ZError as exc:
        log.debug("query.drop(): %s", exc)


class AsyncQueryable:
    """Answer queries on `key_expr` with an async `handler`.

    Construct and close on the event loop thread. The Zenoh callback (indirect thread) only
    enqueues the Query in a drop-oldest buffer of `maxlen`; an evicted query is finalised
    (``query.drop()``) on the loop so its querier is not left waiting. One asyncio task answers
    queries one at a time: each (key, payload) the handler returns becomes a reply with
    `encoding`; a handler exception becomes ``reply_err("<Type>: <message>")`` and counts in
    `errors`; every query is finalised. `answered` counts queries handled without error.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        handler: QueryHandler,
        *,
        maxlen: int = 64,
        encoding: zenoh.Encoding = zenoh.Encoding.APPLICATION_JSON,
        complete: bool = False,
    ) -> None:
        ke = _key_expr(key_expr, "key_expr")
        loop = asyncio.get_running_loop()
        self.key_expr = key_expr
        self._handler = handler
        self._encoding = encoding
        self._buffer: DropOldestBuffer[zenoh.Query] = DropOldestBuffer(
            maxlen, loop=loop, on_evict=_finalise
        )
        self._answered = 0
        self._errors = 0
        self._closed = False
        self._queryable = session.declare_queryable(ke, self._buffer.push, complete=complete)
        self._task = loop.create_task(self._serve(), name=f"queryable {key_expr}")

    @property
    def received(self) -> int:
        """Queries that arrived."""
        return self._buffer.received

    @property
    def dropped(self) -> int:
        """Queries evicted unanswered because the buffer was full (or pending at close)."""
        return self._buffer.dropped

    @property
    def answered(self) -> int:
        """Queries whose handler completed and whose replies were sent."""
        return self._answered

    @property
    def errors(self) -> int:
        """Queries whose handler (or a reply) raised; each got a reply_err."""
        return self._errors

    async def _serve(self) -> None:
        while True:
            try:
                query = await self._buffer.get()
            except BufferClosed:
                return
            await self._answer(query)

    async def _answer(self, query: zenoh.Query) -> None:
        try:
            body = query.payload
            request = QueryRequest(
                key_expr=str(query.key_expr),
                parameters=dict(query.parameters),
                payload=body.to_bytes() if body is not None else None,
            )
            result = self._handler(request)
            if inspect.isawaitable(result):
                result = await result
            for key, payload in result:
                query.reply(key, payload, encoding=self._encoding)
            self._answered += 1
        except Exception as exc:  # CancelledError is not an Exception: close() passes through
            self._errors += 1
            log.warning("query %s on %s failed: %r", query.selector, self.key_expr, exc)
            try:
                query.reply_err(f"{type(exc).__name__}: {exc}")
            except zenoh.ZError as reply_exc:
                log.debug("reply_err: %s", reply_exc)
        finally:
            _finalise(query)  # always: an unfinalised query keeps its querier waiting

    def close(self) -> None:
        """Undeclare, finalise pending queries and stop the task; idempotent; loop thread."""
        if self._closed:
            return
        self._closed = True
        try:
            self._queryable.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare queryable %s: %s", self.key_expr, exc)
        for query in self._buffer.close():
            _finalise(query)
        self._task.cancel()

    async def aclose(self) -> None:
        """`close()` and wait for the serving task to finish (the in-flight query finalised)."""
        self.close()
        await asyncio.gather(self._task, return_exceptions=True)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.aclose()


# ---------------------------------------------------------------------------- publishers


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
            sample_miss_detection=zext.MissDetectionConfig(),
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
