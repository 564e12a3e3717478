"""Persisting the registration: a JSON file written atomically (write a temporary file in the
same directory, fsync, rename over the old one), so a crash never leaves half a file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import orjson

__all__ = ["StateFileError", "save_state", "load_state"]


class StateFileError(ValueError):
    """A registration file that cannot be read; the message names the file and the problem."""


def save_state(path: str | os.PathLike, snapshot: dict) -> Path:
    """Write ``snapshot`` (JSON-able) to ``path`` atomically; creates the directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = orjson.dumps(snapshot, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass
    return path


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
