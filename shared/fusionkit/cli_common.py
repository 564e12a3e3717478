"""What the mesh commands (``fusionkit sub``, ``registration``, ``fuser``, ``model``, ...) share:
how they join the mesh, how they print a message as a JSON line, how they run.

By default a command joins the mesh of ``fusionkit up`` on this machine (connect to
``tcp/127.0.0.1:7447``, multicast off); ``--connect``, ``--zenoh-config`` or the
``FUSIONKIT_*`` environment point it elsewhere.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

import orjson

from fusionkit.mesh.config import common_options, mesh_settings
from fusionkit.mesh.session import LOOPBACK_SEED


def _settings(args: argparse.Namespace):
    opts = common_options(args)
    if opts.zenoh_config:  # the file says how to join; only explicit flags/env go on top
        return mesh_settings(opts)
    return mesh_settings(
        opts,
        listen=("tcp/127.0.0.1:0",),
        connect=(LOOPBACK_SEED,),
        multicast=False,
    )


def _line(key: str, payload: bytes) -> tuple[bytes | None, str | None]:
    """(JSON line, None) or (None, error text) for one received payload."""
    from fusionkit.mesh.messages import MessageError, message_to_jsonable

    try:
        obj = message_to_jsonable(payload)
    except MessageError as exc:
        return None, f"{key}: malformed message: {exc}"
    return orjson.dumps({"key": key, "payload": obj}), None


def _write(line: bytes) -> None:
    sys.stdout.buffer.write(line + b"\n")
    sys.stdout.buffer.flush()


def _run(coro_fn):
    def run(args: argparse.Namespace) -> int:
        try:
            return asyncio.run(coro_fn(args))
        except KeyboardInterrupt:  # Ctrl-C ends `sub`; the session was closed on the way out
            return 0

    return run
