"""The mesh clock over Zenoh: the queryable that answers mesh time, and the nodes' offset polling.

Protocol (docs/clock.md): one queryable on ``{p}/clock`` replies ``ClockReplyMsg(t_ns)`` read
from its host clock when the query arrives. A capture node polls it every ``period_s``
(default 10 s) with ``samples`` queries ``spacing_s`` apart, keeps the sample with the lowest
round trip and maps its local capture times to mesh time with the estimated offset
(:mod:`fusionkit.timesync`). The clock host is ``mesh-clock`` in ``fusionkit up`` and compose
(the seed; the fuser runs there with ``--no-clock`` and polls too), or a fuser started without
``--no-clock``; exactly one per mesh.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from fusionkit.mesh.bridge import aget
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import ClockReplyMsg, ClockStatus, MessageError
from fusionkit.mesh.messages.ops import MAX_CLOCK_HOLD_NS
from fusionkit.timesync import ClockSample, OffsetEstimator

__all__ = ["ClockPoll", "ClockSync", "clock_handler", "poll_clock"]

log = logging.getLogger(__name__)


def clock_handler(
    keys: KeySpace,
    clock: Callable[[], int] = time.time_ns,
    delay: Callable[[], Awaitable[None]] | None = None,
):
    """The queryable handler answering mesh time.

    ``delay`` (tests only) is awaited before reading the clock, to stand for the request's
    network leg; the reply leg is the caller's to simulate.
    """
    key = keys.clock()

    async def answer(query) -> list[tuple[str, bytes]]:
        network_ns = 0  # the test's stand-in for the request's leg: not a hold
        if delay is not None:
            t_delay = time.time_ns()
            await delay()
            network_ns = time.time_ns() - t_delay
        t_ns = clock()
        # how long the query waited here (a busy loop) before the clock was read: the client
        # takes it out of the round trip, as NTP does with its server's hold (see poll_clock)
        received = getattr(query, "t_received_ns", 0)
        held_ns = time.time_ns() - received - network_ns if received else 0
        reply = ClockReplyMsg(t_ns=t_ns, held_ns=min(max(held_ns, 0), MAX_CLOCK_HOLD_NS))
        return [(key, reply.encode())]

    return answer


@dataclass(frozen=True)
class ClockPoll:
    """How a node polls: ``samples`` queries ``spacing_s`` apart, every ``period_s``."""

    period_s: float = 10.0
    samples: int = 16
    spacing_s: float = 0.02
    timeout_s: float = 1.0

    def __post_init__(self) -> None:
        if self.period_s <= 0 or self.samples < 1 or self.spacing_s < 0 or self.timeout_s <= 0:
            raise ValueError(
                f"clock poll: need period_s > 0, samples >= 1, spacing_s >= 0, timeout_s > 0; "
                f"got {self}"
            )


async def poll_clock(
    session,
    keys: KeySpace,
    local_clock: Callable[[], int],
    poll: ClockPoll,
    after_reply: Callable[[], Awaitable[None]] | None = None,
) -> list[ClockSample]:
    """One poll: the samples that got a valid reply (possibly none).

    ``after_reply`` (tests only) is awaited between receiving a reply and reading the local
    clock, standing for the reply's network leg.
    """
    samples: list[ClockSample] = []
    for i in range(poll.samples):
        if i:
            await asyncio.sleep(poll.spacing_s)
        t0 = local_clock()
        replies = await aget(session, keys.clock(), timeout_s=poll.timeout_s)
        resumed_ns = time.time_ns()  # host time: the replies' t_arrived_ns is on it
        if after_reply is not None:
            await after_reply()
        t1 = local_clock()
        for r in replies:
            if not r.ok:
                continue
            try:
                reply = ClockReplyMsg.decode(r.payload)
            except MessageError as exc:
                log.warning("malformed mesh clock reply from %s: %s", r.key, exc)
                break
            # Waits that are not the network's, taken out of the round trip (each one, left
            # in, biases the offset by half of it): the reply's receipt is t1 less the time
            # from Zenoh's delivery to this task resuming (a busy loop); the clock's host
            # held the query held_ns before reading its clock. With NTP's T1 = t0, T2 =
            # T3 - held, T3 = t_mesh, T4 = t_received: offset = ((T2 - T1) + (T3 - T4)) / 2
            # and rtt = (T4 - T1) - held, i.e. the sample (t0 + held/2, T3 - held/2,
            # T4 - held/2) of the symmetric-leg model.
            waited_ns = resumed_ns - r.t_arrived_ns if r.t_arrived_ns else 0
            t_received = t1 - min(max(waited_ns, 0), t1 - t0)
            half = min(reply.held_ns, t_received - t0) // 2
            samples.append(ClockSample(t0 + half, reply.t_ns - half, t_received - half))
            break  # one clock host answers; a second reply would have waited longer
    return samples


class ClockSync:
    """Offsets of several local clocks (e.g. one per simulated sensor) to the mesh clock."""

    def __init__(self, session, keys: KeySpace, poll: ClockPoll | None = None):
        self._session, self._keys = session, keys
        self.poll = poll or ClockPoll()
        self._clocks: dict[str, Callable[[], int]] = {}
        self._estimators: dict[str, OffsetEstimator] = {}
        self._t_sync_ns: dict[str, int] = {}
        self.synced = asyncio.Event()

    def add_clock(self, name: str, local_clock: Callable[[], int]) -> None:
        self._clocks[name] = local_clock
        self._estimators[name] = OffsetEstimator()

    def to_mesh(self, name: str, t_local_ns: int) -> int:
        """Mesh time of a local timestamp (raises RuntimeError before the first sync)."""
        return self._estimators[name].to_mesh(t_local_ns)

    def status(self, name: str) -> ClockStatus | None:
        est = self._estimators[name]
        if not est.synced:
            return None
        e = est.estimate
        return ClockStatus(
            offset_ns=e.offset_ns,
            rtt_ns=e.rtt_ns,
            t_sync_ns=self._t_sync_ns[name],
            samples=e.samples,
        )

    async def sync_once(self) -> bool:
        """Poll every clock once; True when all of them have an offset."""
        for name, clock in self._clocks.items():
            samples = await poll_clock(self._session, self._keys, clock, self.poll)
            if not samples:
                log.warning("mesh clock did not answer (%s); keeping the last offset", name)
                continue
            try:
                est = self._estimators[name].add_poll(samples)
            except ValueError as exc:
                log.warning("%s: %s", name, exc)
                continue
            self._t_sync_ns[name] = self.to_mesh(name, est.t_local_ns)
        ok = all(e.synced for e in self._estimators.values())
        if ok:
            self.synced.set()
        return ok

    async def run(self) -> None:
        """Poll until cancelled: quickly until first synced, then every ``poll.period_s``."""
        while True:
            ok = await self.sync_once()
            await asyncio.sleep(self.poll.period_s if ok else 0.5)
