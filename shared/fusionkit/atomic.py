"""Atomic file writes: a temporary file in the same folder, fsync, rename over the target, fsync
of the folder; a reader sees the old file or the new one, never half of one, even after a crash.
And the read of such a small JSON state file, bounded in size (:func:`read_small_json`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import orjson

__all__ = ["free_name", "read_small_json", "remove_leftovers", "write_atomic"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (creating its folder), with the permissions
    ``open()`` would give a new file (not mkstemp's 0600). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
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


def remove_leftovers(path: str | os.PathLike) -> list[Path]:
    """Delete the temporary files :func:`write_atomic` left beside ``path`` when its process
    was killed mid-write (``.NAME.*.tmp``): call it at start, before writing ``path`` again
    (one writer per file). Returns those deleted."""
    path = Path(path)
    gone = []
    for tmp in path.parent.glob(f".{path.name}.*.tmp"):
        try:
            tmp.unlink()
            gone.append(tmp)
        except FileNotFoundError:
            pass
    return gone


def free_name(path: str | os.PathLike) -> Path:
    """``path``, or the first of ``path-2``, ``path-3``, ... that does not exist: a file
    moved aside never replaces one moved aside before (two in one second share a stamp)."""
    path = Path(path)
    candidate, k = path, 1
    while candidate.exists():
        k += 1
        candidate = path.with_name(f"{path.name}-{k}")
    return candidate


def read_small_json(path: Path, max_bytes: int, refused: type[Exception]) -> object | None:
    """The JSON document in ``path``, None when there is no file; ``refused(message)`` raised
    when it is larger than ``max_bytes`` (``"<n> bytes, over <max>"``: no state file of ours
    is) or not JSON (``"not JSON: ..."``). The caller checks the document's shape."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return None
    if size > max_bytes:
        raise refused(f"{size} bytes, over {max_bytes}")
    try:
        return orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as exc:
        raise refused(f"not JSON: {exc}") from None
