"""Helpers for tests that run real Zenoh sessions on 127.0.0.1 (multicast scouting off).

Synchronise with deadline loops (`wait_until` / `async_wait_until`), never fixed sleeps; where a
machine's speed sets how long a wait takes (frames to arrive, a service to get ready), give them
a `progress` function so the deadline follows measured progress instead of guessing the machine.
Run a service in the test's event loop with `run_service`.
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

from fusionkit.mesh.service import ServiceContext, serve
from fusionkit.mesh.session import MeshSettings, close_session, open_session

__all__ = [
    "MeshPair",
    "async_wait_until",
    "free_port",
    "loopback_pair",
    "open_sessions",
    "run_service",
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


#: Oversleeping a poll's interval by more than this (s) means the waiter itself was not
#: running (a loaded machine descheduled the process, or something held its event loop): that
#: time does not count against the deadline, since nothing could be seen to progress in it.
#: The predicate's own time (an awaited query) is not oversleep and counts.
_ASLEEP_S = 1.0


class _Deadline:
    """`timeout_s` from now, pushed back to `timeout_s` from now whenever `progress()` (if
    given) returns a new value: the wait then fails only after `timeout_s` s without progress,
    however slow a loaded machine makes the whole. Time the waiter overslept its poll interval
    by more than ``_ASLEEP_S`` is added back; the failure names the longest oversleep."""

    def __init__(self, now: float, timeout_s: float, progress: Callable[[], object] | None):
        self._timeout_s, self._progress = timeout_s, progress
        self._at = now + timeout_s
        self._last = progress() if progress is not None else None
        self._sleep: tuple[float, float] | None = None  # (went to sleep at, for how long)
        self._longest_oversleep = 0.0

    def sleeping(self, now: float, interval_s: float) -> None:
        self._sleep = (now, interval_s)

    def awake(self, now: float) -> None:
        if self._sleep is not None:
            at, interval = self._sleep
            over = now - at - interval
            self._longest_oversleep = max(self._longest_oversleep, over)
            if over > _ASLEEP_S:
                self._at += over
            self._sleep = None

    def passed(self, now: float) -> bool:
        if self._progress is not None:
            value = self._progress()
            if value != self._last:
                self._last, self._at = value, now + self._timeout_s
        return now >= self._at

    def failure(self, predicate: Callable[[], object], what: str | None, value: object) -> str:
        stalled = f" (progress stuck at {self._last!r})" if self._progress is not None else ""
        return (
            f"timed out after {self._timeout_s:.2f} s{' without progress' if stalled else ''} "
            f"waiting for {_describe(predicate, what)}{stalled} (last value: {value!r}; "
            f"longest oversleep of a poll {self._longest_oversleep:.2f} s)"
        )


def wait_until(
    predicate: Callable[[], object],
    timeout_s: float = 5.0,
    interval_s: float = 0.01,
    *,
    what: str | None = None,
    progress: Callable[[], object] | None = None,
) -> object:
    """Poll `predicate()` every `interval_s` s until truthy; return its value.

    Raises AssertionError naming `what` (or the predicate) and the last value after
    `timeout_s` seconds, or, with `progress` (e.g. ``lambda: len(frames)``), after `timeout_s`
    seconds in which its value did not change.
    """
    deadline = _Deadline(time.monotonic(), timeout_s, progress)
    while True:
        deadline.awake(time.monotonic())
        value = predicate()
        if value:
            return value
        if deadline.passed(time.monotonic()):
            raise AssertionError(deadline.failure(predicate, what, value))
        deadline.sleeping(time.monotonic(), interval_s)
        time.sleep(interval_s)


async def async_wait_until(
    predicate: Callable[[], object | Awaitable[object]],
    timeout_s: float = 5.0,
    interval_s: float = 0.01,
    *,
    what: str | None = None,
    progress: Callable[[], object] | None = None,
) -> object:
    """The asyncio twin of `wait_until`: the loop keeps running between polls.

    `predicate` may be a plain function or return an awaitable (e.g. an `aget` call);
    `progress` is a plain function.
    """
    loop = asyncio.get_running_loop()
    deadline = _Deadline(loop.time(), timeout_s, progress)
    while True:
        deadline.awake(loop.time())
        value = predicate()
        if inspect.isawaitable(value):
            value = await value
        if value:
            return value
        if deadline.passed(loop.time()):
            raise AssertionError(deadline.failure(predicate, what, value))
        deadline.sleeping(loop.time(), interval_s)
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


@asynccontextmanager
async def run_service(
    name: str,
    settings: MeshSettings,
    main: Callable[[ServiceContext], Awaitable[None]],
    *,
    instance: str = "t",
    stats_period_s: float = 0.2,
    stop_timeout_s: float = 15.0,
) -> AsyncIterator[asyncio.Task[int]]:
    """Run service ``name/instance`` in this event loop, as its ``__main__`` would (``serve``:
    its own session on `settings`, liveliness token, stats every `stats_period_s` s); yield
    its task. On exit stop it and assert that it exited 0 within `stop_timeout_s` s (a guard
    against a hang, not a speed claim). Nest several in one ``async with`` to run a mesh.
    """
    stop = asyncio.Event()
    task = asyncio.ensure_future(
        serve(
            name,
            instance,
            settings,
            main,
            stats_period_s=stats_period_s,
            stop=stop,
            handle_signals=False,
        )
    )
    try:
        yield task
    finally:
        stop.set()
        code = await asyncio.wait_for(task, stop_timeout_s)
        assert code == 0, f"{name}/{instance} exited with {code}"


@dataclass(frozen=True)
class MeshPair:
    """Two loopback peers: `a` is the seed (explicit free port), `b` connects to it.

    ``a_settings, b_settings = pair`` unpacks; ``async with pair.open() as (sa, sb):`` opens
    both sessions (connected) and closes them afterwards.
    """

    a: MeshSettings
    b: MeshSettings

    @property
    def seed(self) -> str:
        """The endpoint `a` listens on and `b` connects to (``tcp/127.0.0.1:<port>``), e.g.
        for ``--connect`` of a command-line client."""
        return self.a.listen[0]

    def __iter__(self) -> Iterator[MeshSettings]:
        return iter((self.a, self.b))

    def open(
        self, connected_timeout_s: float = 5.0
    ) -> AbstractAsyncContextManager[tuple[zenoh.Session, ...]]:
        """Async context manager yielding ``(session_a, session_b)``; loop thread."""
        return open_sessions(self.a, self.b, connected_timeout_s=connected_timeout_s)
