"""The service lifecycle: startup, run, graceful shutdown, and the session always closed.

``run_service`` is what every ``services/<name>/__main__.py`` ends with::

    sys.exit(run_service("kinect-capture", instance, settings, main))

where ``main(ctx)`` is the service's coroutine. The lifecycle:

1. uvloop when available; SIGINT / SIGTERM set ``ctx.stop`` (a second signal forces exit);
2. the Zenoh session is opened off the event loop;
3. a liveliness token ``{p}/alive/{service}/{instance}`` announces the instance, and its
   counters are published every ``stats_period_s`` on ``{p}/stats/{service}/{instance}`` and
   answered by query on the same key;
4. ``main(ctx)`` runs until it returns or ``ctx.stop`` is set;
5. on the way out every subscriber, queryable and task of the context is closed, the token
   withdrawn and the session closed — also when ``main`` raised.

Exit codes: 0 after a signal or a normal return, 1 when ``main`` or startup failed.

SIGUSR1 (:data:`STACKS_SIGNAL`) prints every thread's stack to stderr without stopping the
process, even when its event loop is blocked: ``fusionkit up`` asks it of a child that did not
stop within its grace, before killing it, so the log says where it was.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import faulthandler
import io
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from fusionkit.mesh.bridge import (
    AsyncQueryable,
    AsyncSubscriber,
    QueryRequest,
    Received,
    stream_publisher,
)
from fusionkit.mesh.entry import STACKS_SIGNAL, SUPERVISOR_PID_ENV
from fusionkit.mesh.keys import KeySpace, validate_id
from fusionkit.mesh.liveliness import declare_alive
from fusionkit.mesh.messages import MessageError
from fusionkit.mesh.session import MeshSettings, close_session, open_session
from fusionkit.mesh.stats import ServiceStats

__all__ = ["ServiceContext", "default_instance", "run_service", "serve", "service_cli"]

log = logging.getLogger(__name__)

#: How many decode errors per key are logged in full before they are only counted.
_LOGGED_DECODE_ERRORS = 5


def default_instance() -> str:
    """The host name as an instance id (containers: the container's host name)."""
    name = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())
    return (name.strip("-.") or "local")[:64]


@dataclass
class ServiceContext:
    """What a running service gets: its session, key space, counters, logger and stop event.

    Everything declared through the context is closed by the lifecycle on the way out.
    """

    name: str
    instance: str
    session: Any
    keys: KeySpace
    stats: ServiceStats
    log: logging.Logger
    stop: asyncio.Event
    _closers: list[Callable[[], None]] = field(default_factory=list)
    _tasks: list[asyncio.Task] = field(default_factory=list)
    _decode_errors_logged: dict[str, int] = field(default_factory=dict)
    failed: bool = False  # a background task failed: exit code 1

    def subscribe(self, key_expr: str, maxlen: int = 256) -> AsyncSubscriber:
        """A drop-oldest subscriber whose drops are counted in ``dropped``."""
        sub = AsyncSubscriber(self.session, key_expr, maxlen=maxlen)
        self.stats.gauge("dropped", lambda: sub.dropped)
        self._closers.append(sub.close)
        return sub

    def queryable(
        self, key_expr: str, handler: Callable[[QueryRequest], Awaitable[Any]]
    ) -> AsyncQueryable:
        qbl = AsyncQueryable(self.session, key_expr, handler)
        self.stats.gauge("errors", lambda: qbl.errors)
        # Queries refused with "busy: query queue full" (the queue overflowed).
        self.stats.gauge("queries_busy", lambda: qbl.busy)
        self._closers.append(qbl.close)
        return qbl

    def publisher(self, key: str):
        """A stream publisher (drop under congestion) closed with the service."""
        pub = stream_publisher(self.session, key)
        self._closers.append(pub.undeclare)
        return pub

    def on_close(self, close: Callable[[], None]) -> None:
        """Call ``close()`` when the service stops (after its tasks are cancelled)."""
        self._closers.append(close)

    def spawn(self, coro: Awaitable[None], name: str) -> asyncio.Task:
        """Run a background task; if it fails, the service logs why and stops."""
        task = asyncio.ensure_future(coro)
        task.set_name(name)
        task.add_done_callback(self._task_done)
        self._tasks.append(task)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        if task.cancelled() or task.exception() is None:
            return
        self.log.error("task %s failed; stopping", task.get_name(), exc_info=task.exception())
        self.stats.count("errors")
        self.failed = True
        self.stop.set()

    async def decoded(
        self, sub: AsyncSubscriber, decode: Callable[[bytes], Any]
    ) -> AsyncIterator[tuple[Received, Any]]:
        """Decode each sample; malformed ones are counted (``decode_errors``), logged, dropped."""
        async for r in sub:
            self.stats.count("messages_in")
            try:
                msg = decode(r.payload)
            except MessageError as exc:
                self.stats.count("decode_errors")
                n = self._decode_errors_logged.get(r.key, 0)
                if n < _LOGGED_DECODE_ERRORS:
                    self._decode_errors_logged[r.key] = n + 1
                    more = " (further errors on this key are only counted)" if n == 4 else ""
                    self.log.warning("dropped a malformed message on %s: %s%s", r.key, exc, more)
                continue
            yield r, msg

    async def aclose(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        for close in reversed(self._closers):
            try:
                close()
            except Exception:  # closing must go on for the rest
                self.log.exception("error while closing")
        self._closers.clear()


async def _watch_supervisor(ctx: ServiceContext, pid: int, period_s: float = 1.0) -> None:
    """Stop when the supervisor that started us is gone (killed, crashed).

    Its children run in sessions of their own (so Ctrl-C reaches only the supervisor), which
    also means nothing else would stop them: without this, a killed ``fusionkit up`` would
    leave its services running, connected to each other, forever.
    """
    while os.getppid() == pid:
        await asyncio.sleep(period_s)
    ctx.log.warning("supervisor (pid %d) is gone; stopping", pid)
    ctx.stop.set()


async def _publish_stats(ctx: ServiceContext, period_s: float) -> None:
    pub = ctx.publisher(ctx.keys.stats(ctx.name, ctx.instance))
    while True:
        await asyncio.sleep(period_s)
        pub.put(ctx.stats.snapshot().encode())


def _install_signal_handlers(loop: asyncio.AbstractEventLoop, ctx: ServiceContext) -> None:
    signals_seen: list[int] = []

    def on_signal(signum: int) -> None:
        signals_seen.append(signum)
        name = signal.Signals(signum).name
        if len(signals_seen) == 1:
            ctx.log.info("stopping on %s (a second signal forces exit)", name)
            ctx.stop.set()
        else:
            ctx.log.warning("second signal (%s): forcing exit", name)
            os._exit(130)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig)


async def serve(
    name: str,
    instance: str,
    settings: MeshSettings,
    main: Callable[[ServiceContext], Awaitable[None]],
    *,
    stats_period_s: float = 5.0,
    stop: asyncio.Event | None = None,
    handle_signals: bool = True,
    on_stuck: Callable[[], None] | None = None,
) -> int:
    """The lifecycle as a coroutine (``run_service`` runs it; tests await it in one loop).

    ``stop``: an event the caller sets to stop the service (tests); signals set it too when
    ``handle_signals``. ``on_stuck``: called when ``main`` did not finish within
    :data:`MAIN_STOP_S` of its cancellation (the session is closed anyway and 1 returned; the
    task is left running, so the caller must not wait for the loop's remaining tasks).
    """
    logger = logging.getLogger(name)
    keys = KeySpace(settings.prefix)
    stop = stop or asyncio.Event()
    t0 = time.perf_counter()
    session = await open_session(settings)
    ctx = ServiceContext(
        name=name,
        instance=instance,
        session=session,
        keys=keys,
        stats=ServiceStats(name, instance),
        log=logger,
        stop=stop,
    )
    if handle_signals:
        _install_signal_handlers(asyncio.get_running_loop(), ctx)
    token = None
    try:
        token = declare_alive(session, keys.alive(name, instance))

        async def answer_stats(_q: QueryRequest):
            return [(keys.stats(name, instance), ctx.stats.snapshot().encode())]

        ctx.queryable(keys.stats(name, instance), answer_stats)
        ctx.spawn(_publish_stats(ctx, stats_period_s), "stats")
        supervisor = os.environ.get(SUPERVISOR_PID_ENV, "")
        if supervisor.isdigit():
            ctx.spawn(_watch_supervisor(ctx, int(supervisor)), "supervisor-watch")
        logger.info(
            "started",
            extra={
                "fields": {
                    "zid": str(session.zid()),
                    "startup_ms": round((time.perf_counter() - t0) * 1e3),
                }
            },
        )
        main_task = asyncio.ensure_future(main(ctx))
        stop_task = asyncio.ensure_future(stop.wait())
        done, _ = await asyncio.wait({main_task, stop_task}, return_when=asyncio.FIRST_COMPLETED)
        code = 0
        if main_task in done:
            exc = main_task.exception()
            if exc is not None:
                # A refused input (bad model, missing file) is the user's to fix: no traceback.
                user_error = isinstance(exc, ValueError | OSError)
                logger.error("failed: %s", exc, exc_info=None if user_error else exc)
                code = 1
        else:
            main_task.cancel()
            if not await _until_cancelled(main_task, logger):
                code = 1  # stopped, closed and logged, but main is still running: a bug
                if on_stuck is not None:
                    on_stuck()
        stop_task.cancel()
        return 1 if ctx.failed else code
    finally:
        await ctx.aclose()
        if token is not None:
            with contextlib.suppress(Exception):
                token.undeclare()
        await close_session(session)
        logger.info("stopped")


#: How long a cancelled ``main`` may take to finish before the service closes without it (s);
#: well inside the supervisor's grace (10 s), so that a stop is clean and logged, not a kill.
MAIN_STOP_S = 5.0


async def _until_cancelled(task: asyncio.Task, logger: logging.Logger) -> bool:
    """Wait for a cancelled ``task`` to finish, at most :data:`MAIN_STOP_S`; False (and where
    it is, logged: what kept the stop from being prompt) if it is still running then."""
    done, _ = await asyncio.wait({task}, timeout=MAIN_STOP_S)
    if not done:
        where = io.StringIO()
        task.print_stack(file=where)  # the await chain it is suspended in
        logger.error(
            "main did not stop within %.0f s of its cancellation; closing without it. %s",
            MAIN_STOP_S,
            where.getvalue(),
        )
        return False
    if not task.cancelled() and task.exception() is not None:
        logger.warning("main raised while stopping: %r", task.exception())
    return True


def run_service(
    name: str,
    instance: str,
    settings: MeshSettings,
    main: Callable[[ServiceContext], Awaitable[None]],
    *,
    stats_period_s: float = 5.0,
) -> int:
    """Run one service instance to completion; returns the process exit code."""
    validate_id("service", name)
    validate_id("instance", instance)
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
    loop_factory: Callable[[], asyncio.AbstractEventLoop] | None
    try:
        import uvloop

        loop_factory = uvloop.new_event_loop
    except ImportError:  # not on Windows; the default loop works, a little slower
        loop_factory = None
    stuck: list[bool] = []
    runner = asyncio.Runner(loop_factory=loop_factory)
    try:
        code = runner.run(
            serve(
                name,
                instance,
                settings,
                main,
                stats_period_s=stats_period_s,
                on_stuck=lambda: stuck.append(True),
            )
        )
    except Exception as exc:  # startup failed (bad Zenoh config, unreachable mesh...)
        logging.getLogger(name).error("could not start: %s", exc)
        code = 1
    if stuck:
        # closing the runner would wait for the task that ignores its cancellation: forever.
        # The session is closed and the error logged; leave without it.
        logging.shutdown()
        os._exit(code)
    runner.close()
    return code


def service_cli(
    service: str,
    *,
    prog: str,
    description: str | None,
    build: Callable[[argparse.Namespace], Callable[[ServiceContext], Awaitable[None]]],
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    argv: list[str] | None = None,
) -> int:
    """A service's ``__main__``: parse flags, load config, configure logs, run.

    ``build(args)`` turns the parsed flags into the service's ``main(ctx)`` (loading its typed
    config with :func:`fusionkit.mesh.config.load_config`); a ConfigError or ValueError there
    is printed as ``prog: error: ...`` with exit code 2, before anything starts.
    """
    from fusionkit.mesh.config import ConfigError, add_common_arguments, common_options
    from fusionkit.mesh.config import mesh_settings as settings_from
    from fusionkit.mesh.logs import configure_logging

    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    if add_arguments is not None:
        add_arguments(parser)
    add_common_arguments(parser)
    args = parser.parse_args(argv)
    try:
        opts = common_options(args)
        instance = validate_id("instance", opts.instance or default_instance())
        configure_logging(service, instance, opts.log_level, opts.log_format)
        settings = settings_from(opts)
        main = build(args)
    except (ConfigError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    return run_service(service, instance, settings, main)
