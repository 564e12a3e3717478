"""Queries from asyncio: `aget` asks, `AsyncQueryable` answers (see `.bridge`)."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Self, TypeVar

import zenoh

from .buffer import BufferClosed, DropOldestBuffer
from .entity import BufferedEntity, _key_expr
from .session import _zenoh_message

__all__ = ["BUSY", "CLOSING", "AsyncQueryable", "QueryHandler", "QueryRequest", "Reply", "aget"]

log = logging.getLogger(__name__)

R = TypeVar("R")

#: Extra time (s) an `aget` waits beyond the Zenoh query timeout for Zenoh's "done" signal.
_DONE_GRACE_S = 1.0


@dataclass(frozen=True, slots=True)
class Reply:
    """One reply to `aget`.

    key: the replying key (for an error reply: the queried key expression).
    payload: raw reply bytes (for an error: the error payload). ok: False for `reply_err`.
    error: the error payload decoded as UTF-8 (None when ok). t_arrived_ns: ``time.time_ns()``
    when Zenoh's thread delivered it (a busy event loop resumes the caller later; what
    timestamps a reply, e.g. a clock poll, must read this, not the time it got to see it).
    """

    key: str
    payload: bytes
    ok: bool
    error: str | None
    t_arrived_ns: int = field(default=0, compare=False)  # a time, not content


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
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for swallows a cancellation that
        # comes in the loop turn its future completes (CPython gh-86296), which a query that
        # matches nothing (its "done" at once) hits: a stopping service's task then polled on.
        async with asyncio.timeout(timeout_s + _DONE_GRACE_S):
            await done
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

    def convert(reply: zenoh.Reply) -> Reply:  # Zenoh's thread: the arrival time is now
        t_arrived_ns = time.time_ns()
        sample = reply.ok
        if sample is not None:
            return Reply(str(sample.key_expr), sample.payload.to_bytes(), True, None, t_arrived_ns)
        error = reply.err
        assert error is not None  # a reply without a sample carries an error
        raw = error.payload.to_bytes()
        return Reply(query_key, raw, False, raw.decode("utf-8", errors="replace"), t_arrived_ns)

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
    t_received_ns: ``time.time_ns()`` when Zenoh's thread delivered the query (0: unknown); a
    handler whose reply is a time (the mesh clock) reports how long the query waited for it.
    """

    key_expr: str
    parameters: dict[str, str]
    payload: bytes | None
    t_received_ns: int = field(default=0, compare=False)  # a time, not content


#: async (QueryRequest) -> iterable of (reply key, reply payload). A plain function is accepted.
QueryHandler = Callable[
    [QueryRequest], Awaitable[Iterable[tuple[str, bytes]]] | Iterable[tuple[str, bytes]]
]


#: The start of the error reply a query gets when it is dropped unanswered because its
#: queryable's queue is full: a querier can tell a busy service from no service (an empty reply
#: set). The full text names the key and the queue's capacity.
BUSY = "busy: query queue full"
#: The start of the error reply a query still waiting when its queryable closes gets.
CLOSING = "unavailable: queryable closing"


def _finalise(query: zenoh.Query) -> None:
    """Loop thread: tell the querier this queryable is done with `query`."""
    try:
        query.drop()
    except zenoh.ZError as exc:
        log.debug("query.drop(): %s", exc)


def _refuse(query: zenoh.Query, reason: str) -> None:
    """Loop thread: answer `query` with the error `reason` and finalise it."""
    try:
        query.reply_err(reason)
    except zenoh.ZError as exc:
        log.debug("reply_err(%r): %s", reason, exc)
    _finalise(query)


class AsyncQueryable(BufferedEntity[tuple[int, zenoh.Query]]):
    """Answer queries on `key_expr` with an async `handler`.

    Construct and close on the event loop thread. The Zenoh callback (indirect thread) only
    enqueues the Query in a drop-oldest buffer of `maxlen`. One asyncio task answers queries one
    at a time: each (key, payload) the handler returns becomes a reply with `encoding`; a
    handler exception becomes ``reply_err("<Type>: <message>")`` and counts in `errors`.
    A query evicted because the buffer was full (the one that waited longest) gets
    ``reply_err("busy: query queue full (<maxlen> waiting) on <key>; ...")`` on the loop and
    counts in `busy`; one still waiting at close gets ``reply_err("unavailable: queryable
    closing ...")``. Every query is finalised, so a querier never waits for its timeout and can
    tell a busy or stopping service from none. `answered` counts queries handled without
    error; `received` those that arrived, `dropped` those never handled (busy or at close).
    """

    _kind = "queryable"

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
        # (arrival time.time_ns(), query): stamped on Zenoh's thread, see QueryRequest
        self._buffer: DropOldestBuffer[tuple[int, zenoh.Query]] = DropOldestBuffer(
            maxlen, loop=loop, on_evict=self._refuse_busy
        )
        self._busy_reason = (
            f"{BUSY} ({maxlen} waiting) on {key_expr}; the service is overloaded, retry later"
        )
        self._answered = 0
        self._errors = 0
        self._busy = 0
        self._closed = False
        push = self._buffer.push
        self._entity = session.declare_queryable(
            ke, lambda query: push((time.time_ns(), query)), complete=complete
        )
        self._task = loop.create_task(self._serve(), name=f"queryable {key_expr}")

    @property
    def answered(self) -> int:
        """Queries whose handler completed and whose replies were sent."""
        return self._answered

    @property
    def errors(self) -> int:
        """Queries whose handler (or a reply) raised; each got a reply_err."""
        return self._errors

    @property
    def busy(self) -> int:
        """Queries evicted from the full buffer unanswered; each got the busy reply_err."""
        return self._busy

    def _refuse_busy(self, item: tuple[int, zenoh.Query]) -> None:
        """Loop thread (the buffer's on_evict): the busy error reply, then finalise."""
        self._busy += 1
        _refuse(item[1], self._busy_reason)

    async def _serve(self) -> None:
        while True:
            try:
                t_received_ns, query = await self._buffer.get()
            except BufferClosed:
                return
            await self._answer(query, t_received_ns)

    async def _answer(self, query: zenoh.Query, t_received_ns: int) -> None:
        try:
            body = query.payload
            request = QueryRequest(
                key_expr=str(query.key_expr),
                # zenoh's stub types Parameters.__iter__ as returning a list, not an iterator.
                parameters=dict(query.parameters),  # type: ignore[call-overload]
                payload=body.to_bytes() if body is not None else None,
                t_received_ns=t_received_ns,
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
        if not self._undeclare():
            return
        for _, query in self._buffer.close():
            _refuse(query, f"{CLOSING} on {self.key_expr}")
        self._task.cancel()

    async def aclose(self) -> None:
        """`close()` and wait for the serving task to finish (the in-flight query finalised)."""
        self.close()
        await asyncio.gather(self._task, return_exceptions=True)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.aclose()
