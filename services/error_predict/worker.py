"""The rating worker: error-predict's CPU work (heuristics, ONNX, encoding) off the event loop.

The loop hands each decoded body frame to :meth:`RatingWorker.submit`, a bounded drop-oldest
hand-over (as the mesh's buffers: when full, the oldest waiting frame is dropped and counted in
``dropped``); one worker thread takes the frames in arrival order, runs ``work`` on each and
pushes what it returns into ``results``, a :class:`~fusionkit.mesh.buffer.DropOldestBuffer`
the loop consumes. onnxruntime releases the GIL while it runs a batch, so the loop keeps its
turns while a frame is rated.

One thread, first in first out: the frames of each sensor are rated in their order, and state
that ``work`` keeps between frames (the heuristics tracker's per-sensor history) is only ever
touched by that thread.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from fusionkit.mesh.buffer import DropOldestBuffer

__all__ = ["RatingWorker", "WorkerFailed"]

T = TypeVar("T")
R = TypeVar("R")

#: How long close() waits for the frame being rated (s); the thread is a daemon after that.
_JOIN_S = 5.0


class WorkerFailed:
    """Pushed into ``results`` instead of a result when ``work`` raised: the loop re-raises
    ``error`` (a bug, not a bad frame: ``work`` answers bad frames itself)."""

    __slots__ = ("error",)

    def __init__(self, error: BaseException):
        self.error = error


class RatingWorker(Generic[T, R]):
    """Runs ``work(item)`` for each submitted item in one worker thread, in order.

    ``maxlen`` items may wait; :meth:`submit` (loop thread) drops the oldest waiting one when
    full. Results (or a :class:`WorkerFailed`) go to ``results`` in the same order. Start with
    :meth:`start`, stop with :meth:`close` (idempotent; the item being worked on finishes).
    """

    def __init__(self, work: Callable[[T], R], results: DropOldestBuffer, *, maxlen: int):
        if not isinstance(maxlen, int) or maxlen < 1:
            raise ValueError(f"maxlen: must be an int >= 1, got {maxlen!r}")
        self._work, self.results, self.maxlen = work, results, maxlen
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._dropped = 0
        self._thread = threading.Thread(target=self._run, name="error-predict-rating", daemon=True)

    @property
    def dropped(self) -> int:
        """Items dropped because the hand-over was full (any thread may read)."""
        return self._dropped

    def __len__(self) -> int:
        return len(self._items)

    def start(self) -> None:
        self._thread.start()

    def submit(self, item: T) -> None:
        """Queue ``item`` (never blocks); when ``maxlen`` items wait, the oldest is dropped."""
        with self._cond:
            if self._closed:
                self._dropped += 1
                return
            if len(self._items) >= self.maxlen:
                self._items.popleft()
                self._dropped += 1
            self._items.append(item)
            self._cond.notify()

    def close(self) -> None:
        """Stop taking items; the waiting ones are dropped (counted); wait for the thread."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._dropped += len(self._items)
            self._items.clear()
            self._cond.notify()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(_JOIN_S)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                item = self._items.popleft()
            try:
                result = self._work(item)
            except Exception as exc:  # a bug in work: hand it to the loop, which fails loudly
                self.results.push(WorkerFailed(exc))
                return
            self.results.push(result)
