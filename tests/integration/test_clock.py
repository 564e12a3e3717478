"""The mesh clock protocol through real Zenoh sessions, with simulated network delay.

Each leg of every exchange is delayed by 5 ms +- 2 ms (a 3 ms floor plus exponential queueing
with a 2 ms mean, drawn independently per leg): the request leg before the clock host reads
its clock, the reply leg before the node reads its local clock. The delays are slept in a
thread because the event loop's timers round to whole milliseconds.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from fusionkit.mesh.bridge import AsyncQueryable, aget
from fusionkit.mesh.clock import ClockPoll, clock_handler, poll_clock
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.session import close_session, open_session
from fusionkit.timesync import OffsetEstimator
from tests.integration.meshutil import async_wait_until, loopback_pair

pytestmark = pytest.mark.integration

KEYS = KeySpace()


def _leg(rng: np.random.Generator):
    async def sleep_leg() -> None:
        await asyncio.to_thread(time.sleep, (3e-3 + rng.exponential(2e-3)))

    return sleep_leg


@pytest.mark.parametrize("offset_ms", [37.5, -12.25])
def test_offset_estimated_within_1ms_under_5ms_delay(offset_ms):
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
                lambda: aget(node, KEYS.clock(), timeout_s=0.5), 5, what="the clock host to answer"
            )
            est = OffsetEstimator()
            errors = []
            for _ in range(3):
                samples = await poll_clock(
                    node,
                    KEYS,
                    local_clock,
                    ClockPoll(samples=16, spacing_s=0.005),
                    after_reply=_leg(rng),
                )
                assert len(samples) == 16
                rtts_ms = [s.rtt_ns / 1e6 for s in samples]
                assert min(rtts_ms) > 6.0  # the simulated delay really is on the path
                est.add_poll(samples)
                errors.append((est.estimate.offset_ns - offset_ns) / 1e6)
            qbl.close()
            return errors, float(np.median(rtts_ms))
        finally:
            await close_session(node)
            await close_session(host)

    errors, rtt_ms = asyncio.run(run())
    assert max(abs(e) for e in errors) < 1.0, f"offset errors {errors} ms (median rtt {rtt_ms})"
