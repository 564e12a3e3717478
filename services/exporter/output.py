"""The contract every exporter output implements, and the latest-frame hand-over it uses.

An output (UDP, VMC, captures, a WebSocket client, ...) is offered every fused frame on the event
loop. It must never block the loop nor fall behind: it keeps only the newest frame it has not
handled yet (drop-old) and counts the ones it replaced. :class:`LatestSlot` is that hand-over::

    slot = LatestSlot()
    slot.put(frame)                    # on the loop, from offer(): never blocks
    frame = await slot.get()           # in the output's own task: the newest frame
    slot.dropped                       # frames replaced before they were taken
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Generic, Protocol, TypeVar, runtime_checkable

from fusionkit.mesh.messages import FusedFrameMsg

__all__ = ["LatestSlot", "Output", "SlotTask"]

T = TypeVar("T")


@runtime_checkable
class Output(Protocol):
    """One output of the exporter (see services/exporter/service.py for where outputs register).

    name: a short id ("udp", "vmc", "capture"), the prefix of its counters in the stats.
    start(): bind sockets, open files; raise OSError naming the port and the flag on failure.
    offer(frame): called on the event loop for every fused frame; never blocks, never raises
    on data; keeps only the latest frame (drop-old, counted).
    stop(): release everything (called once, also after a failed start).
    stats(): counters merged into the exporter's stats as ``{name}_{counter}``.
    """

    name: str

    async def start(self) -> None: ...

    def offer(self, frame: FusedFrameMsg) -> None: ...

    async def stop(self) -> None: ...

    def stats(self) -> dict[str, int | float]: ...


class LatestSlot(Generic[T]):
    """A one-item mailbox: ``put`` replaces what was not taken yet (counted in ``dropped``),
    ``get`` waits for an item and takes it. Loop thread only."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._full = False
        self._event = asyncio.Event()
        self.put_count = 0
        self.taken = 0
        self.dropped = 0

    def put(self, item: T) -> None:
        """Hand over ``item``; an item not taken yet is replaced and counted as dropped."""
        if self._full:
            self.dropped += 1
        self._item, self._full = item, True
        self.put_count += 1
        self._event.set()

    def get_nowait(self) -> T | None:
        """The waiting item (taken), or None when there is none."""
        return self._take() if self._full else None

    async def get(self) -> T:
        """Wait for an item and take it."""
        while not self._full:
            await self._event.wait()
        return self._take()

    def _take(self) -> T:
        item = self._item
        self._item, self._full = None, False
        self._event.clear()
        self.taken += 1
        return item  # type: ignore[return-value]  # _full: an item was put

    @property
    def pending(self) -> bool:
        return self._full


class SlotTask:
    """The common half of an output that works in a task of its own: ``offer`` hands the
    frame to the slot the task reads (drop-old), ``_stop_task`` cancels the task and waits for
    it; ``_slot_stats`` are the slot's counters."""

    def __init__(self) -> None:
        self._slot: LatestSlot[FusedFrameMsg] = LatestSlot()
        self._task: asyncio.Task | None = None

    def offer(self, frame: FusedFrameMsg) -> None:
        self._slot.put(frame)

    async def _stop_task(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    def _slot_stats(self) -> dict[str, int | float]:
        return {"frames_offered": self._slot.put_count, "frames_dropped": self._slot.dropped}
