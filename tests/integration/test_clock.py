"""The mesh clock protocol through real Zenoh sessions, with simulated network delay.

Each leg of every exchange is delayed by 5 ms +- 2 ms (a 3 ms floor plus exponential queueing
with a 2 ms mean, drawn independently per leg): the request leg before the clock host reads
its clock, the reply leg before the node reads its local clock. The delays are slept in a
thread because the event loop's timers round to whole milliseconds.

The bound is the protocol's guarantee, measured in the same run: a sample's offset error is
half the difference of its two legs, and each leg is at least the 3 ms floor, so the error of
the best sample is at most half its round trip beyond the two floors. A loaded machine stretches
the round trips and the bound with them; an estimator that kept a worse sample, got the sign or
the midpoint wrong, or missed the offset fails it. (The statistical claim, within 1 ms for
these delays, is tested on simulated time in tests/unit/test_timesync.py.)
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from fusionkit.mesh.bridge import AsyncQueryable, aget
from fusionkit.mesh.clock import ClockPoll, ClockSync, clock_handler, poll_clock
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.session import close_session, open_session
from fusionkit.timesync import OffsetEstimator
from tests.integration.meshutil import async_wait_until, loopback_pair

pytestmark = pytest.mark.integration

KEYS = KeySpace()

#: The fixed part of each simulated leg (s): the same in both directions.
LEG_FLOOR_S = 3e-3


def _leg(rng: np.random.Generator):
    async def sleep_leg() -> None:
        await asyncio.to_thread(time.sleep, (LEG_FLOOR_S + rng.exponential(2e-3)))

    return sleep_leg


@pytest.mark.parametrize("offset_ms", [37.5, -12.25])
def test_offset_estimated_within_half_the_best_round_trip_beyond_the_floor(offset_ms):
    offset_ns = int(offset_ms * 1e6)
    rng = np.random.default_rng(abs(int(offset_ms * 100)))

    def local_clock() -> int:  # this node's clock runs offset_ns behind the mesh clock
        return time.time_ns() - offset_ns

    async def run():
        pair = loopback_pair()
        host, node = await open_session(pair.a), await open_session(pair.b)
        try:
            qbl = AsyncQueryable(host, KEYS.clock(), clock_handler(KEYS, delay=_leg(rng)))
            await async_wait_until(
                lambda: aget(node, KEYS.clock(), timeout_s=0.5), 15, what="the clock host to answer"
            )
            est = OffsetEstimator()
            polls = []
            for _ in range(3):
                samples = await poll_clock(
                    node,
                    KEYS,
                    local_clock,
                    ClockPoll(samples=16, spacing_s=0.005),
                    after_reply=_leg(rng),
                )
                assert len(samples) == 16
                est.add_poll(samples)
                error_ms = (est.estimate.offset_ns - offset_ns) / 1e6
                polls.append((error_ms, [s.rtt_ns / 1e6 for s in samples]))
            qbl.close()
            return polls
        finally:
            await close_session(node)
            await close_session(host)

    floors_ms = 2 * LEG_FLOOR_S * 1e3
    for error_ms, rtts_ms in asyncio.run(run()):
        best_ms = min(rtts_ms)
        assert best_ms > floors_ms  # the simulated delay really is on the path
        bound_ms = (best_ms - floors_ms) / 2
        assert abs(error_ms) <= bound_ms, (
            f"offset error {error_ms:.3f} ms > {bound_ms:.3f} ms, half the best round trip "
            f"{best_ms:.3f} ms beyond the floors (median {np.median(rtts_ms):.3f} ms)"
        )


#: How long the waits that are not the network's last in the test below (s).
HOLD_S = 0.02


@pytest.mark.parametrize("busy", ["clock host", "node"])
def test_a_busy_loop_on_either_end_does_not_bias_the_offset(busy):
    """A query that waits in the clock host's loop before the clock is read (the host's hold),
    or a reply that waits for the node's loop to resume the poll, is not network time: each
    left in the round trip biased the offset by half of it (10 ms here, in every sample, so
    the lowest round trip could not avoid it). Both are stamped on Zenoh's threads and taken
    out; the offset is then within half the corrected round trip."""
    offset_ns = int(25e6)

    def local_clock() -> int:
        return time.time_ns() - offset_ns

    inner = clock_handler(KEYS)

    async def held(query):  # the clock host's loop busy before it reads the clock
        if busy == "clock host":
            time.sleep(HOLD_S)  # blocking on purpose: a loop busy with other work
        return await inner(query)

    async def hog(stop: asyncio.Event) -> None:  # the node's loop busy between polls
        while not stop.is_set():
            await asyncio.sleep(0)
            time.sleep(HOLD_S)

    async def run():
        pair = loopback_pair()
        host, node = await open_session(pair.a), await open_session(pair.b)
        stop = asyncio.Event()
        try:
            qbl = AsyncQueryable(host, KEYS.clock(), held)
            await async_wait_until(
                lambda: aget(node, KEYS.clock(), timeout_s=0.5), 15, what="the clock host to answer"
            )
            hogging = asyncio.create_task(hog(stop)) if busy == "node" else None
            t0 = time.monotonic()
            samples = await poll_clock(node, KEYS, local_clock, ClockPoll(samples=8, spacing_s=0))
            raw_s = (time.monotonic() - t0) / len(samples)  # the round trips as a clock sees them
            stop.set()
            if hogging is not None:
                await hogging
            qbl.close()
            return samples, raw_s
        finally:
            await close_session(node)
            await close_session(host)

    samples, raw_s = asyncio.run(run())
    assert len(samples) == 8
    assert raw_s >= HOLD_S  # the wait really was on every exchange
    est = OffsetEstimator()
    est.add_poll(samples)
    best_ms = min(s.rtt_ns for s in samples) / 1e6
    error_ms = (est.estimate.offset_ns - offset_ns) / 1e6
    assert best_ms < HOLD_S * 1e3 / 2, "the wait was not taken out of the round trip"
    assert abs(error_ms) <= best_ms / 2 + 0.5, (
        f"offset error {error_ms:.3f} ms; best corrected round trip {best_ms:.3f} ms"
    )


def test_a_node_with_several_clocks_syncs_them_all_on_one_polls_exchanges():
    """A simulated rig's capture has one clock per sensor: ClockSync polls them on the same
    exchanges (the clock host answers `samples` queries per poll, not one poll per clock),
    and each clock still gets its own offset within half the poll's best round trip."""
    offsets_ns = {"kinect-0": int(41e6), "kinect-1": int(-7.5e6), "host": 0}
    queries = []
    inner = clock_handler(KEYS)

    async def counted(query):
        queries.append(time.monotonic())
        return await inner(query)

    async def run():
        pair = loopback_pair()
        host, node = await open_session(pair.a), await open_session(pair.b)
        try:
            qbl = AsyncQueryable(host, KEYS.clock(), counted)
            await async_wait_until(
                lambda: aget(node, KEYS.clock(), timeout_s=0.5), 15, what="the clock host to answer"
            )
            queries.clear()
            sync = ClockSync(node, KEYS, ClockPoll(samples=8, spacing_s=0.005))
            for name, off in offsets_ns.items():
                sync.add_clock(name, lambda off=off: time.time_ns() - off)
            assert await sync.sync_once()
            qbl.close()
            return {name: sync.status(name) for name in offsets_ns}
        finally:
            await close_session(node)
            await close_session(host)

    statuses = asyncio.run(run())
    assert len(queries) == 8  # one poll's exchanges for the three clocks
    for name, st in statuses.items():
        assert st is not None and st.samples == 8, (name, st)
        error_ns = st.offset_ns - offsets_ns[name]
        assert abs(error_ns) <= st.rtt_ns / 2 + 50_000, (name, error_ns, st.rtt_ns)
