"""Persisting the registration: a JSON file written atomically (write a temporary file in the
same directory, fsync, rename over the old one), so a crash never leaves half a file."""

from __future__ import annotations

import os
from pathlib import Path

import orjson

from fusionkit.atomic import write_atomic

__all__ = ["StateFileError", "save_state", "load_state"]


class StateFileError(ValueError):
    """A registration file that cannot be read; the message names the file and the problem."""


def save_state(path: str | os.PathLike, snapshot: dict) -> Path:
    """Write ``snapshot`` (JSON-able) to ``path`` atomically; creates the directory."""
    data = orjson.dumps(snapshot, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
    return write_atomic(path, data)


def load_state(path: str | os.PathLike) -> dict | None:
    """The snapshot stored at ``path``, or None if there is none yet."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StateFileError(f"registration file {path}: cannot read it: {exc}") from None
    try:
        snap = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise StateFileError(
            f"registration file {path}: not valid JSON ({exc}); move it away or run "
            "`fusionkit registration reset` to start over"
        ) from None
    if not isinstance(snap, dict):
        raise StateFileError(f"registration file {path}: expected a JSON object")
    return snap
