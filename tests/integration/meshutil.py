"""Helpers for tests that run real Zenoh sessions on 127.0.0.1 (multicast scouting off).

Synchronise with deadline loops (`wait_until` / `async_wait_until`), never fixed sleeps.
Importable as ``tests.integration.meshutil``; conftest.py exposes them as fixtures too.
"""

from __future__ import annotations

import asyncio
import inspect
import socket
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import dataclass

import zenoh

from fusionkit.mesh.session import MeshSettings, close_session, open_session

__all__ = [
    "MeshPair",
    "async_wait_until",
    "free_port",
    "loopback_pair",
    "open_sessions",
    "wait_subscribed",
    "wait_until",
]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _describe(predicate: Callable[[], object], what: str | None) -> str:
    if what:
        return what
    return getattr(predicate, "__qualname__", None) or repr(predicate)


def wait_until(
    predicate: Callable[[], object],
    timeout_s: float = 5.0,
    interval_s: float = 0.01,
    *,
    what: str | None = None,
) -> object:
    """Poll `predicate()` every `interval_s` s until truthy; return its value.

    Raises AssertionError naming `what` (or the predicate) and the last value after
    `timeout_s` seconds.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"timed out after {timeout_s:.2f} s waiting for {_describe(predicate, what)} "
                f"(last value: {value!r})"
            )
        time.sleep(interval_s)


async def async_wait_until(
    predicate: Callable[[], object | Awaitable[object]],
    timeout_s: float = 5.0,
    interval_s: float = 0.01,
    *,
    what: str | None = None,
) -> object:
    """The asyncio twin of `wait_until`: the loop keeps running between polls.

    `predicate` may be a plain function or return an awaitable (e.g. an `aget` call).
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        value = predicate()
        if inspect.isawaitable(value):
            value = await value
        if value:
            return value
        if loop.time() >= deadline:
            raise AssertionError(
                f"timed out after {timeout_s:.2f} s waiting for {_describe(predicate, what)} "
                f"(last value: {value!r})"
            )
        await asyncio.sleep(interval_s)


async def wait_subscribed(publisher: zenoh.Publisher, timeout_s: float = 5.0) -> None:
    """Wait until `publisher` has at least one matching subscriber (its declaration has
    propagated), so the next put is not lost. Uses ``matching_status.matching`` — the status
    object itself is always truthy (zenoh-notes pitfall 16).
    """
    await async_wait_until(
        lambda: publisher.matching_status.matching,
        timeout_s,
        what=f"a subscriber matching {publisher.key_expr}",
    )


def loopback_pair(prefix: str = "fusionkit") -> MeshPair:
    """Settings for two peers on 127.0.0.1: `a` listens on a free port, `b` connects to it."""
    seed = f"tcp/127.0.0.1:{free_port()}"
    a = MeshSettings(listen=(seed,), multicast=False, prefix=prefix)
    b = MeshSettings(listen=("tcp/127.0.0.1:0",), connect=(seed,), multicast=False, prefix=prefix)
    return MeshPair(a=a, b=b)


@asynccontextmanager
async def open_sessions(
    *settings: MeshSettings, connected_timeout_s: float = 5.0
) -> AsyncIterator[tuple[zenoh.Session, ...]]:
    """Open one session per settings (in order), wait until each sees all the others as peers,
    yield them, and close them all on exit (even on error). Call from the event loop.
    """
    sessions: list[zenoh.Session] = []
    try:
        for s in settings:
            sessions.append(await open_session(s))
        expected = len(sessions) - 1
        for session in sessions:
            await async_wait_until(
                lambda session=session: len(session.info.peers_zid()) >= expected,
                connected_timeout_s,
                what=f"session {session.zid()} to see {expected} peer(s)",
            )
        yield tuple(sessions)
    finally:
        for session in reversed(sessions):
            await close_session(session)


@dataclass(frozen=True)
class MeshPair:
    """Two loopback peers: `a` is the seed (explicit free port), `b` connects to it.

    ``a_settings, b_settings = pair`` unpacks; ``async with pair.open() as (sa, sb):`` opens
    both sessions (connected) and closes them afterwards.
    """

    a: MeshSettings
    b: MeshSettings

    def __iter__(self) -> Iterator[MeshSettings]:
        return iter((self.a, self.b))

    def open(
        self, connected_timeout_s: float = 5.0
    ) -> AbstractAsyncContextManager[tuple[zenoh.Session, ...]]:
        """Async context manager yielding ``(session_a, session_b)``; loop thread."""
        return open_sessions(self.a, self.b, connected_timeout_s=connected_timeout_s)
