"""kinect-capture and mesh-clock through real Zenoh sessions on 127.0.0.1.

The services run in-process (``fusionkit.mesh.service.serve``), each with its own session,
in one event loop with the test's own subscriber session — the same code ``__main__`` runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from functools import partial

import numpy as np
import pytest

from fusionkit.mesh.bridge import AsyncSubscriber, aget
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.liveliness import AliveWatcher
from fusionkit.mesh.messages import (
    BodyFrameMsg,
    MessageError,
    SensorInfoMsg,
    ServiceStatsMsg,
    TruthFrameMsg,
)
from fusionkit.mesh.service import serve
from fusionkit.mesh.session import MeshSettings, close_session, open_session
from fusionkit.sim.rig import default_rig
from fusionkit_services.kinect_capture.service import CaptureConfig
from fusionkit_services.kinect_capture.service import main as capture_main
from fusionkit_services.mesh_clock.service import main as clock_main
from tests.integration.meshutil import async_wait_until, free_port

pytestmark = pytest.mark.integration

KEYS = KeySpace()


def _mesh():
    seed = f"tcp/127.0.0.1:{free_port()}"
    clock = MeshSettings(listen=(seed,), multicast=False)
    peer = MeshSettings(listen=("tcp/127.0.0.1:0",), connect=(seed,), multicast=False)
    return clock, peer


@contextlib.asynccontextmanager
async def _running(name, instance, settings, main, stats_period_s=0.2):
    stop = asyncio.Event()
    task = asyncio.ensure_future(
        serve(
            name,
            instance,
            settings,
            main,
            stats_period_s=stats_period_s,
            stop=stop,
            handle_signals=False,
        )
    )
    try:
        yield task
    finally:
        stop.set()
        code = await asyncio.wait_for(task, 10)
        assert code == 0, f"{name} exited with {code}"


def _collect(sub: AsyncSubscriber, out: list, decode):
    async def run():
        async for r in sub:
            out.append((r.key, decode(r.payload)))

    return asyncio.ensure_future(run())


def test_capture_publishes_ordered_gap_free_frames_in_mesh_time():
    cfg = CaptureConfig(sensors=2, seed=3, clock_samples=8)

    async def run():
        clock_settings, peer = _mesh()
        async with (
            _running("mesh-clock", "t", clock_settings, clock_main),
            _running("kinect-capture", "t", peer, partial(capture_main, cfg=cfg)),
        ):
            session = await open_session(peer)
            try:
                frames: list = []
                truths: list = []
                sub = AsyncSubscriber(session, KEYS.sensor_bodies("*"))
                tsub = AsyncSubscriber(session, KEYS.truth_world())
                tasks = [
                    _collect(sub, frames, BodyFrameMsg.decode),
                    _collect(tsub, truths, TruthFrameMsg.decode),
                ]
                await async_wait_until(lambda: len(frames) >= 100, 15, what="100 body frames")
                infos = await aget(session, KEYS.sensor_info("*"))
                for t in tasks:
                    t.cancel()
                sub.close()
                tsub.close()
            finally:
                await close_session(session)
        return frames, truths, infos

    frames, truths, infos = asyncio.run(run())
    t_now = time.time_ns()
    by_sensor: dict[str, list[BodyFrameMsg]] = {}
    for key, msg in frames:
        assert key == KEYS.sensor_bodies(msg.frame.sensor_id)
        by_sensor.setdefault(msg.frame.sensor_id, []).append(msg)
    assert sorted(by_sensor) == ["kinect-0", "kinect-1"]
    for sid, msgs in by_sensor.items():
        # a frame can be lost while a new subscriber's gossip links settle (docs/mesh.md)
        msgs = msgs[10:]
        seq = [m.frame.seq for m in msgs]
        assert seq == list(range(seq[0], seq[0] + len(seq))), f"{sid}: gaps or disorder {seq}"
        t = np.array([m.frame.t_capture_ns for m in msgs])
        assert (np.diff(t) > 0).all()
        # 30 fps on the mesh axis (the sensor's crystal drifts at most 50 ppm)
        assert np.median(np.diff(t)) == pytest.approx(1e9 / 30, rel=1e-3)
        # mesh time here is this machine's clock: capture times are recent and in the past,
        # although the simulated sensor clocks are offset by up to 50 ms
        assert (t < t_now).all() and (t > t_now - 30e9).all()
        sent = np.array([m.t_sent_ns for m in msgs])
        delay_ms = (sent - t) / 1e6
        assert 0 < np.median(delay_ms) < 40, f"{sid}: capture-to-send {np.median(delay_ms)} ms"
    assert truths, "the sim source publishes truth on the truth key"
    assert {r.key for r in infos if r.ok} == {
        KEYS.sensor_info("kinect-0"),
        KEYS.sensor_info("kinect-1"),
    }
    for r in infos:
        info = SensorInfoMsg.decode(r.payload)
        assert info.info.fps == 30.0 and info.info.source == "sim"
        assert info.clock is not None and info.clock.samples >= 8


def test_capture_recovers_each_simulated_sensor_clock_offset():
    """The offsets in sensor info are the negated simulated node-clock offsets (within 1 ms)."""
    cfg = CaptureConfig(sensors=4, seed=5, clock_samples=8)
    true_offsets = {
        s.sensor_id: s.clock.offset_ns for s in default_rig(n_sensors=4, seed=5).sensors
    }

    async def run():
        clock_settings, peer = _mesh()
        async with (
            _running("mesh-clock", "t", clock_settings, clock_main),
            _running("kinect-capture", "t", peer, partial(capture_main, cfg=cfg)),
        ):
            session = await open_session(peer)
            try:

                async def all_synced():
                    replies = await aget(session, KEYS.sensor_info("*"))
                    msgs = [SensorInfoMsg.decode(r.payload) for r in replies if r.ok]
                    return msgs if len(msgs) == 4 and all(m.clock for m in msgs) else None

                return await async_wait_until(all_synced, 15, interval_s=0.2)
            finally:
                await close_session(session)

    for m in asyncio.run(run()):
        # offset = mesh - local = -(local - true): the node clock runs offset_ns ahead of true
        err_ms = (m.clock.offset_ns + true_offsets[m.info.sensor_id]) / 1e6
        assert abs(err_ms) < 1.0, f"{m.info.sensor_id}: offset error {err_ms:.3f} ms"
    assert max(abs(v) for v in true_offsets.values()) > 5e6  # the offsets are not trivially 0


def test_malformed_messages_are_counted_and_dropped_while_good_ones_flow():
    """A consumer service on the bodies key: garbage is counted in decode_errors, not fatal."""
    received: list[int] = []

    async def consumer(ctx):
        sub = ctx.subscribe(ctx.keys.sensor_bodies("*"))
        async for _r, msg in ctx.decoded(sub, BodyFrameMsg.decode):
            received.append(msg.frame.seq)

    cfg = CaptureConfig(sensors=1, seed=1, clock_samples=4, truth=False)
    bad_payloads = [
        b"not json",
        b"[]",
        b'{"type": "bodies", "v": 99}',
        b'{"type": "bodies", "v": 1, "sensor": "kinect-1", "seq": -1}',
        b"\xff" * 2_000_000,
    ]

    async def run():
        clock_settings, peer = _mesh()
        async with (
            _running("mesh-clock", "t", clock_settings, clock_main),
            _running("kinect-capture", "t", peer, partial(capture_main, cfg=cfg)),
            _running("consumer", "t", peer, consumer, stats_period_s=0.1),
        ):
            session = await open_session(peer)
            try:
                await async_wait_until(lambda: len(received) >= 5, 15, what="good frames")
                for p in bad_payloads:
                    session.put(KEYS.sensor_bodies("kinect-0"), p)
                    session.put(KEYS.sensor_bodies("rogue"), p)
                n_before = len(received)

                async def stats():
                    replies = await aget(session, KEYS.stats("consumer", "t"))
                    m = ServiceStatsMsg.decode(replies[0].payload) if replies else None
                    return m if m and m.counters["decode_errors"] >= 10 else None

                m = await async_wait_until(stats, 10, interval_s=0.1)
                await async_wait_until(lambda: len(received) >= n_before + 10, 10)
                return m
            finally:
                await close_session(session)

    m = asyncio.run(run())
    assert m.counters["decode_errors"] == 2 * len(bad_payloads)
    assert m.counters["messages_in"] >= len(received)
    assert received == sorted(received)


def test_liveliness_shows_a_service_appear_and_disappear():
    async def run():
        clock_settings, peer = _mesh()
        session = await open_session(peer)
        try:
            watcher = AliveWatcher(session, KEYS.alive())
            key = KEYS.alive("mesh-clock", "live")
            async with _running("mesh-clock", "live", clock_settings, clock_main):
                await async_wait_until(lambda: key in watcher.alive, 10, what="join")
            await async_wait_until(lambda: key not in watcher.alive, 10, what="leave")
            events = watcher.drain_nowait() if hasattr(watcher, "drain_nowait") else []
            watcher.close()
            return events
        finally:
            await close_session(session)

    asyncio.run(run())


def test_clock_replies_are_validated():
    """A malformed clock reply is not used as a sample."""
    from fusionkit.mesh.bridge import AsyncQueryable
    from fusionkit.mesh.clock import ClockPoll, poll_clock

    async def run():
        a, b = _mesh()
        sa, sb = await open_session(a), await open_session(b)
        try:

            async def rogue(_q):
                return [(KEYS.clock(), b'{"type": "clock", "v": 1, "t_ns": "soon"}')]

            qbl = AsyncQueryable(sa, KEYS.clock(), rogue)
            await async_wait_until(
                lambda: aget(sb, KEYS.clock(), timeout_s=0.5), 5, what="rogue clock reachable"
            )
            samples = await poll_clock(sb, KEYS, time.time_ns, ClockPoll(samples=3, spacing_s=0))
            qbl.close()
            return samples
        finally:
            await close_session(sb)
            await close_session(sa)

    assert asyncio.run(run()) == []
    with pytest.raises(MessageError):
        from fusionkit.mesh.messages import ClockReplyMsg

        ClockReplyMsg.decode(b'{"type": "clock", "v": 1, "t_ns": "soon"}')
