"""Helpers of the benchmarks that run Zenoh sessions in several processes (bench_mesh,
bench_latency): loopback peer settings on a free port, the child-process entry point that
reports a failure to the parent, and the wait for subscribers to match."""

from __future__ import annotations

import contextlib
import socket
import time
import traceback
from collections.abc import Callable, Iterable

from fusionkit.mesh.session import MeshSettings

__all__ = ["BenchError", "child_main", "free_port", "peer_settings", "wait_matching"]


class BenchError(RuntimeError):
    """A benchmark process failed, timed out, exited early or produced too little."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for a session to listen on)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer_settings(*, listen: str | None = None, connect: str | None = None) -> MeshSettings:
    """Peer mode on loopback, multicast scouting off: listen on ``listen`` (else any free
    port) and connect to ``connect`` (else nowhere)."""
    return MeshSettings(
        mode="peer",
        listen=(listen,) if listen else ("tcp/127.0.0.1:0",),
        connect=(connect,) if connect else (),
        multicast=False,
    )


def child_main(fn: Callable, args: dict, conn) -> None:
    """Entry point of a benchmark child process: run ``fn(args, conn)``; on any failure send
    ``("error", traceback)`` to the parent and exit with 1. The pipe is closed either way."""
    try:
        fn(args, conn)
    except BaseException:
        with contextlib.suppress(Exception):
            conn.send(("error", traceback.format_exc()))
        raise SystemExit(1) from None
    finally:
        conn.close()


def wait_matching(pubs: Iterable, timeout_s: float = 15.0) -> None:
    """Block until every publisher has a matching subscriber (BenchError after ``timeout_s``)."""
    pubs = list(pubs)
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs):
        if time.monotonic() > deadline:
            raise BenchError(f"no subscriber matched the publishers within {timeout_s:.0f} s")
        time.sleep(0.01)
