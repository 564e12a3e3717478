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
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass

from fusionkit.mesh.bridge import aget
from fusionkit.mesh.clock_cache import ClockCache
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import ClockReplyMsg, ClockStatus, MessageError
from fusionkit.mesh.messages.ops import MAX_CLOCK_HOLD_NS
from fusionkit.timesync import ClockSample, OffsetEstimator

__all__ = ["ClockPoll", "ClockSync", "clock_handler", "poll_clock", "poll_clocks"]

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
    """One poll of one local clock: the samples that got a valid reply (possibly none).

    ``after_reply`` (tests only) is awaited between receiving a reply and reading the local
    clock, standing for the reply's network leg.
    """
    polled = await poll_clocks(session, keys, {"clock": local_clock}, poll, after_reply)
    return polled["clock"]


async def poll_clocks(
    session,
    keys: KeySpace,
    clocks: Mapping[str, Callable[[], int]],
    poll: ClockPoll,
    after_reply: Callable[[], Awaitable[None]] | None = None,
) -> dict[str, list[ClockSample]]:
    """One poll of several local clocks on the same exchanges: every clock is read just
    before each query and just after its reply, so each gets a sample per exchange (its own
    offset, the exchange's round trip) and a node with N clocks (a simulated rig) polls in
    the time of one (``samples`` exchanges, not N times as many: a restarted capture waited
    1.1 s for its first sync). Clock name -> the samples that got a valid reply."""
    samples: dict[str, list[ClockSample]] = {name: [] for name in clocks}
    for i in range(poll.samples):
        if i:
            await asyncio.sleep(poll.spacing_s)
        t0 = {name: clock() for name, clock in clocks.items()}
        replies = await aget(session, keys.clock(), timeout_s=poll.timeout_s)
        resumed_ns = time.time_ns()  # host time: the replies' t_arrived_ns is on it
        if after_reply is not None:
            await after_reply()
        t1 = {name: clock() for name, clock in clocks.items()}
        for r in replies:
            if not r.ok:
                continue
            try:
                reply = ClockReplyMsg.decode(r.payload)
            except MessageError as exc:
                log.warning("malformed mesh clock reply from %s: %s", r.key, exc)
                break
            waited_ns = resumed_ns - r.t_arrived_ns if r.t_arrived_ns else 0
            for name in clocks:
                samples[name].append(_sample(t0[name], t1[name], waited_ns, reply))
            break  # one clock host answers; a second reply would have waited longer
    return samples


def _sample(t0: int, t1: int, waited_ns: int, reply: ClockReplyMsg) -> ClockSample:
    """One exchange's sample of a local clock read at ``t0`` (query sent) and ``t1`` (this
    task resumed, ``waited_ns`` after the reply's arrival).

    Waits that are not the network's are taken out of the round trip (each one, left in,
    biases the offset by half of it): the reply's receipt is t1 less the time from Zenoh's
    delivery to this task resuming (a busy loop); the clock's host held the query held_ns
    before reading its clock. With NTP's T1 = t0, T2 = T3 - held, T3 = t_mesh,
    T4 = t_received: offset = ((T2 - T1) + (T3 - T4)) / 2 and rtt = (T4 - T1) - held, i.e.
    the sample (t0 + held/2, T3 - held/2, T4 - held/2) of the symmetric-leg model.
    """
    t_received = t1 - min(max(waited_ns, 0), t1 - t0)
    half = min(reply.held_ns, t_received - t0) // 2
    return ClockSample(t0 + half, reply.t_ns - half, t_received - half)


class ClockSync:
    """Offsets of several local clocks (e.g. one per simulated sensor) to the mesh clock."""

    def __init__(
        self,
        session,
        keys: KeySpace,
        poll: ClockPoll | None = None,
        cache: ClockCache | None = None,
        logger: logging.Logger | None = None,
    ):
        """cache: where the measured offsets are kept after each poll, for the next run
        (:meth:`assume_cached`). logger: where it says what it did (the service's log)."""
        self._session, self._keys = session, keys
        self._log = logger or log
        self.poll = poll or ClockPoll()
        self.cache = cache
        self._clocks: dict[str, Callable[[], int]] = {}
        self._estimators: dict[str, OffsetEstimator] = {}
        self._t_sync_ns: dict[str, int] = {}
        self.synced = asyncio.Event()

    def assume_cached(self) -> list[str]:
        """Take the cache's offsets (those still usable) until the first poll; ``synced``
        is set at once when every clock has one. The clocks that got one."""
        if self.cache is None:
            return []
        cached = self.cache.load(time.time_ns(), self._log)
        for name, est in cached.items():
            if name in self._estimators:
                self._estimators[name].assume(est)
                self._t_sync_ns[name] = self.to_mesh(name, est.t_local_ns)
        if cached and all(e.synced for e in self._estimators.values()):
            self.synced.set()
        return sorted(set(cached) & set(self._estimators))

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
        """Poll every clock once (on the same exchanges); True when all have an offset."""
        polled = await poll_clocks(self._session, self._keys, self._clocks, self.poll)
        cache_error_ms: dict[str, float] = {}
        for name, samples in polled.items():
            if not samples:
                self._log.warning("mesh clock did not answer (%s); keeping the last offset", name)
                continue
            estimator = self._estimators[name]
            assumed = estimator.estimate if estimator.provisional else None
            try:
                est = estimator.add_poll(samples)
            except ValueError as exc:
                self._log.warning("%s: %s", name, exc)
                continue
            if assumed is not None:  # how far off the cached offset was, drift included
                t = est.t_local_ns
                error_ns = self.to_mesh(name, t) - (t + assumed.offset_at(t))
                cache_error_ms[name] = error_ns / 1e6
            self._t_sync_ns[name] = self.to_mesh(name, est.t_local_ns)
        if cache_error_ms:
            self._log.info(
                "first clock poll: the cached offsets were off by %s ms",
                ", ".join(f"{n} {e:+.3f}" for n, e in sorted(cache_error_ms.items())),
            )
        ests = self._estimators.values()
        ok = all(e.synced for e in ests)
        if ok:
            self.synced.set()
        if self.cache is not None and ok and not any(e.provisional for e in ests):
            measured = {name: e.estimate for name, e in self._estimators.items()}
            try:
                await asyncio.to_thread(self.cache.save, measured, time.time_ns())
            except OSError as exc:  # the mesh time is right; only a restart starts slower
                self._log.warning("clock cache %s not saved: %s", self.cache.path, exc)
        return ok

    async def run(self) -> None:
        """Poll until cancelled: quickly until first synced, then every ``poll.period_s``."""
        while True:
            ok = await self.sync_once()
            await asyncio.sleep(self.poll.period_s if ok else 0.5)
