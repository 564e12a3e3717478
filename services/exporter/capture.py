"""The capture output: start and stop captures, every fused frame of one written to its files.

``CaptureOutput`` implements the exporter's :class:`~.output.Output`. Unlike a live output it
must not skip frames (a capture is a record), so ``offer`` appends to a bounded backlog
(``backlog_s`` of frames; when full the oldest is dropped and counted, and the files fill the
gap with held poses); every ``flush_interval_s`` one task hands the backlog to a worker thread
that encodes and appends it (:class:`~.capture_files.CaptureFiles`) and fsyncs. With the
defaults (a flush every 0.4 s, bone lengths from a user's first 0.5 s) a killed exporter loses
at most the last 0.4 s of frames and the held ones (below), 0.9 s for a user who had just
appeared.

``extras(frame)`` (optional, on the loop) gives the markers and rigid bodies that go with a
frame (the exporter's state: those of its tick or the nearest); the JSON holds them. They
travel on keys of their own (another subscriber, another thread) and the fuser publishes them
just after the frame, so a frame is held for HOLD_FRAMES more frames (or until the capture
stops) and only then joined with its extras: each frame gets those of its own tick, not the
tick before, also when they come a few ticks late on a loaded machine.

One capture records at a time. When the output starts, captures a killed exporter left
``recording`` are repaired and listed as ``interrupted`` (:func:`~.capture_files.repair_capture`).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import re
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fusionkit.mesh.messages import FusedFrameMsg

from .capture_files import CaptureFiles, Extras, read_manifest, repair_capture

__all__ = ["CaptureError", "CaptureOutput", "NAME_RE"]

#: Frames held back before being joined with their extras (100 ms at 30 Hz; the exporter's
#: state keeps more ticks than this, HISTORY_TICKS).
HOLD_FRAMES = 3

#: A capture's name: a folder name, no path, no leading dot.
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


class CaptureError(Exception):
    """A capture request that cannot be done; ``status`` is its HTTP status."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class CaptureOutput:
    """Captures under ``root`` (``--capture-dir``); see the module doc."""

    name = "capture"

    def __init__(
        self,
        root: str | Path,
        flush_interval_s: float = 0.4,
        backlog_s: float = 10.0,
        length_window_s: float = 0.5,
        log: Any = None,
        extras: Callable[[FusedFrameMsg], Extras] | None = None,
    ) -> None:
        self.root = Path(root)
        self.extras = extras
        self.flush_interval_s = flush_interval_s
        self.backlog_s = backlog_s
        self.length_window_s = length_window_s
        self.log = log
        self._active: CaptureFiles | None = None
        self._received = 0  # frames offered to the recording capture
        self._backlog: deque[tuple[FusedFrameMsg, Extras | None]] = deque()
        self._max_backlog = 300
        self._held: deque[FusedFrameMsg] = deque()  # the newest frames, awaiting their extras
        self._lock = asyncio.Lock()
        self._task: asyncio.Task | None = None
        self._closing = asyncio.Event()
        self._counts = {
            "offered": 0,
            "dropped": 0,
            "frames_written": 0,
            "started": 0,
            "finished": 0,
            "failed": 0,
            "repaired": 0,
            "extras_errors": 0,
        }

    # -- Output ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Repair what a killed exporter left; the folder itself is made by the first capture
        (a mesh that never captures leaves no folder behind)."""
        if self.root.exists() and not (self.root.is_dir() and os.access(self.root, os.W_OK)):
            raise OSError(
                errno.EACCES,
                f"cannot write captures to {self.root} (--capture-dir): not a writable folder; "
                "choose another folder or turn captures off with --no-captures",
            )
        if not self.root.exists():
            self._task = asyncio.create_task(self._flush_loop(), name="capture-flush")
            return
        for folder in sorted(p for p in self.root.iterdir() if (p / "capture.json").is_file()):
            try:
                if read_manifest(folder).get("state") == "recording":
                    await asyncio.to_thread(repair_capture, folder)
                    self._counts["repaired"] += 1
                    self._warn("capture %s was cut off (a killed exporter): repaired", folder.name)
            except (OSError, ValueError) as exc:
                self._warn("capture %s could not be repaired: %s", folder.name, exc)
        self._task = asyncio.create_task(self._flush_loop(), name="capture-flush")

    def offer(self, frame: FusedFrameMsg) -> None:
        if self._active is None:
            return
        self._counts["offered"] += 1
        self._received += 1
        self._held.append(frame)
        # the oldest held frame's markers and rigid bodies have come by now (published after it)
        while len(self._held) > HOLD_FRAMES:
            self._append(self._held.popleft())

    def _append(self, frame: FusedFrameMsg) -> None:
        """Into the backlog with its extras (bounded: the oldest dropped, counted)."""
        self._max_backlog = max(1, round(self.backlog_s * frame.rate_hz))
        while len(self._backlog) >= self._max_backlog:
            self._backlog.popleft()  # the writer fell behind by backlog_s: drop the oldest
            self._counts["dropped"] += 1
        extras = None
        if self.extras is not None:
            try:  # what the exporter knows of markers and rigid bodies at this frame
                extras = self.extras(frame)
            except Exception:  # never raise on data: the frame goes without them, counted
                self._counts["extras_errors"] += 1
        self._backlog.append((frame, extras))

    async def stop(self) -> None:
        # not cancelled: a write in its worker thread must finish before the last one
        self._closing.set()
        if self._task is not None:
            await self._task
        if self._active is not None:
            await self.stop_capture(self._active.name)

    def stats(self) -> dict[str, int | float]:
        return {**self._counts, "recording": int(self._active is not None)}

    # -- captures -------------------------------------------------------------------------

    async def start_capture(
        self, name: str | None = None, users: frozenset[int] | None = None
    ) -> dict[str, Any]:
        """Begin a capture (name: default ``capture-<UTC time>``; users: only these ids).
        CaptureError 409 while another records or when the name exists, 400 for a bad name."""
        if name is None:
            name = time.strftime("capture-%Y%m%d-%H%M%S", time.gmtime())
        if not isinstance(name, str) or NAME_RE.fullmatch(name) is None:
            raise CaptureError(
                400,
                f"name: {str(name)[:80]!r} is not a capture name (1-64 of A-Z a-z 0-9 . _ -, "
                "starting with a letter or digit)",
            )
        async with self._lock:
            if self._active is not None:
                busy = self._active.name
                raise CaptureError(409, f"capture {busy!r} is recording; stop it first")
            try:
                files = await asyncio.to_thread(
                    CaptureFiles, self.root, name, users, self.length_window_s
                )
            except FileExistsError:
                raise CaptureError(409, f"name: a capture {name!r} exists already") from None
            except OSError as exc:
                raise CaptureError(
                    500, f"cannot write captures to {self.root} (--capture-dir): {exc}"
                ) from None
            self._backlog.clear()
            self._held.clear()
            self._active = files
            self._received = 0
            self._counts["started"] += 1
        return self._located(files.summary())

    async def stop_capture(self, name: str) -> dict[str, Any]:
        """Write what is left, close the capture and return its manifest (CaptureError 404 if
        ``name`` is not recording)."""
        async with self._lock:
            files = self._active
            if files is None or files.name != name:
                known = (
                    (self.root / name / "capture.json").is_file()
                    if NAME_RE.fullmatch(name)
                    else False
                )
                why = "is not recording" if known else "does not exist"
                raise CaptureError(404 if not known else 409, f"capture {name[:80]!r} {why}")
            while self._held:  # the last frames: with what has come for them
                self._append(self._held.popleft())
            await self._write(files)
            if self._active is None:  # the last write failed: closed as failed already
                return self._located(files.summary())
            self._active = None
            summary = await asyncio.to_thread(files.close)
            self._counts["finished"] += 1
        return self._located(summary)

    def list_captures(self) -> list[dict[str, Any]]:
        """Every capture's manifest, the recording one live, by name."""
        out = []
        active = self._active
        if self.root.is_dir():
            for folder in sorted(self.root.iterdir()):
                if active is not None and folder.name == active.name:
                    # frames: on disk; frames_received: handed to the capture so far
                    out.append({**active.summary(), "frames_received": self._received})
                elif (folder / "capture.json").is_file():
                    try:
                        out.append(read_manifest(folder))
                    except (OSError, ValueError) as exc:
                        out.append({"name": folder.name, "state": "unreadable", "error": str(exc)})
        return [self._located(c) for c in out]

    def _located(self, manifest: dict[str, Any]) -> dict[str, Any]:
        """The manifest with its folder's absolute path (``folder``)."""
        return {**manifest, "folder": str((self.root / str(manifest["name"])).resolve())}

    def capture(self, name: str) -> dict[str, Any]:
        """One capture's manifest (CaptureError 404 when there is none)."""
        for c in self.list_captures():
            if c.get("name") == name:
                return c
        raise CaptureError(404, f"capture {name[:80]!r} does not exist")

    @property
    def recording(self) -> str | None:
        return None if self._active is None else self._active.name

    # -- the writer -----------------------------------------------------------------------

    async def _flush_loop(self) -> None:
        while not self._closing.is_set():
            with contextlib.suppress(TimeoutError):  # not wait_for: see fusionkit.mesh.queries
                async with asyncio.timeout(self.flush_interval_s):
                    await self._closing.wait()
            async with self._lock:
                if self._active is not None:
                    await self._write(self._active)

    async def _write(self, files: CaptureFiles) -> None:
        """Hand the backlog to the worker thread; a failing disk ends the capture (failed)."""
        batch = list(self._backlog)
        self._backlog.clear()
        if not batch:
            return
        frames = [f for f, _ in batch]
        extras = [e or ((), ()) for _, e in batch]
        try:
            await asyncio.to_thread(files.write, frames, extras)
            self._counts["frames_written"] += len(batch)
        except Exception as exc:  # a disk error, or a frame the writer cannot take
            self._counts["failed"] += 1
            self._warn("capture %s failed: %s", files.name, exc)
            self._active = None
            with contextlib.suppress(OSError):
                await asyncio.to_thread(files.close, "failed", str(exc))

    def _warn(self, msg: str, *args: Any) -> None:
        if self.log is not None:
            self.log.warning(msg, *args)
