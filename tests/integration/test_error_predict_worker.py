"""error-predict's rating thread (``fusionkit_services.error_predict.worker``) without Zenoh:
frames are rated in arrival order, a full hand-over drops the oldest frame and counts it, and a
model swap made while frames are being rated takes effect between two frames."""

from __future__ import annotations

import asyncio
import threading
import time
from functools import partial
from types import SimpleNamespace

import numpy as np
import pytest

from fusionkit.errormodel import load_error_model
from fusionkit.errormodel.rating import rate_frame
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.bridge import Received
from fusionkit.mesh.buffer import DropOldestBuffer
from fusionkit.mesh.messages import BodyFrameMsg, RatedFrameMsg
from fusionkit.sim.rig import RigSimulator, default_rig
from fusionkit_services.error_predict.models import ModelSlot, Serving
from fusionkit_services.error_predict.service import MAX_WAIT_S, Rated, _info, _rate
from fusionkit_services.error_predict.worker import RatingWorker, WorkerFailed
from tests.modelutil import handmade

CTX = SimpleNamespace(name="error-predict", instance="test")


async def _take(results: DropOldestBuffer, n: int, timeout_s: float = 30.0) -> list:
    return [await asyncio.wait_for(results.get(), timeout_s) for _ in range(n)]


def test_items_are_worked_in_order_in_one_thread():
    async def run():
        threads = set()

        def work(i):
            threads.add(threading.get_ident())
            return i

        worker = RatingWorker(work, DropOldestBuffer(500), maxlen=500)
        worker.start()
        try:
            for i in range(300):
                worker.submit(i)
            got = await _take(worker.results, 300)
        finally:
            worker.close()
        assert got == list(range(300))
        assert len(threads) == 1 and threading.get_ident() not in threads
        assert worker.dropped == 0

    asyncio.run(run())


def test_a_full_hand_over_drops_the_oldest_waiting_item_and_counts_it():
    async def run():
        busy, release = threading.Event(), threading.Event()

        def work(i):
            if i == 0:
                busy.set()
                release.wait(10)
            return i

        worker = RatingWorker(work, DropOldestBuffer(100), maxlen=4)
        worker.start()
        try:
            worker.submit(0)
            assert await asyncio.to_thread(busy.wait, 10)  # item 0 is being worked on
            for i in range(1, 11):
                worker.submit(i)
            assert worker.dropped == 6 and len(worker) == 4
            release.set()
            got = await _take(worker.results, 5)
        finally:
            worker.close()
        assert got == [0, 7, 8, 9, 10]  # the newest four, in order

    asyncio.run(run())


def test_a_failing_work_reaches_the_loop():
    async def run():
        worker = RatingWorker(lambda i: 1 // i, DropOldestBuffer(10), maxlen=10)
        worker.start()
        try:
            worker.submit(0)
            (failed,) = await _take(worker.results, 1)
        finally:
            worker.close()
        assert isinstance(failed, WorkerFailed)
        assert isinstance(failed.error, ZeroDivisionError)

    asyncio.run(run())


@pytest.fixture(scope="module")
def frames():
    sim = RigSimulator(default_rig(n_sensors=4, n_people=3, seed=4))
    chunk = sim.step(3.0)
    out = [f for s in chunk.sensors.values() for f in s.body_frames()]
    return sorted(out, key=lambda f: (f.t_capture_ns, f.sensor_id))


def test_a_swap_during_rating_takes_effect_between_frames(frames):
    """Every rated frame names one model and carries exactly that model's errors for it, while
    the loop swaps between two models as fast as it can; per sensor the order is kept."""
    a = load_error_model(handmade(0.5), source="a")
    b = load_error_model(handmade(2.0), source="b")
    assert a.info.sha256 != b.info.sha256
    by_sha = {m.info.sha256: m for m in (a, b)}

    async def run():
        describe = lambda m: _info(CTX, m)  # noqa: E731
        slot = ModelSlot(Serving(a, describe(a)), describe)
        servings = [Serving(a, describe(a)), Serving(b, describe(b))]
        sync = SimpleNamespace(synced=asyncio.Event())
        # every frame submitted at once: no bound on the wait, all of them are rated
        rate = partial(_rate, HeuristicsTracker(), slot, sync, max_wait_s=None)
        worker = RatingWorker(rate, DropOldestBuffer(len(frames)), maxlen=len(frames))
        worker.start()
        try:
            for i, f in enumerate(frames):
                msg = BodyFrameMsg(frame=f)
                worker.submit((Received("k", b"", None, time.time_ns()), msg))
                slot.current = servings[i % 2]  # what ModelSlot.swap does, between frames
                if i % 5 == 0:
                    await asyncio.sleep(0.002)  # the worker rates while swaps go on
            got: list[Rated] = await _take(worker.results, len(frames))
        finally:
            worker.close()
        return got

    got = asyncio.run(run())
    check = HeuristicsTracker()
    used = set()
    for f, rated in zip(frames, got, strict=True):
        assert rated.problem is None and rated.sensor_id == f.sensor_id
        msg = RatedFrameMsg.decode(rated.payload)
        assert (msg.frame.sensor_id, msg.frame.seq) == (f.sensor_id, f.seq)
        model = by_sha[msg.model.sha256]
        used.add(msg.model.sha256)
        want = rate_frame(check, model, f)
        np.testing.assert_allclose(msg.errors_cm, want, rtol=1e-3, atol=0.02)
    assert used == set(by_sha), "both models rated frames"


def test_a_frame_that_waited_too_long_is_skipped_as_stale_not_rated(frames):
    """A frame received longer than MAX_WAIT_S before the rating thread takes it is skipped
    (the fuser could only extrapolate from it); a fresh one is rated."""
    model = load_error_model(handmade(1.0), source="m")

    async def run():
        slot = ModelSlot(Serving(model, _info(CTX, model)), lambda m: _info(CTX, m))
        sync = SimpleNamespace(synced=asyncio.Event())
        rate = partial(_rate, HeuristicsTracker(), slot, sync)
        now = time.time_ns()
        old = Received("k", b"", None, now - int((MAX_WAIT_S + 0.5) * 1e9))
        fresh = Received("k", b"", None, now)
        msg = BodyFrameMsg(frame=frames[0])
        return rate((old, msg)), rate((fresh, msg))

    old, fresh = asyncio.run(run())
    assert old.stale and old.payload is None and old.problem is None
    assert not fresh.stale and fresh.payload is not None
    assert RatedFrameMsg.decode(fresh.payload).frame.seq == frames[0].seq
