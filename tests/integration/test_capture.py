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
from zenoh import CongestionControl

from fusionkit.mesh.bridge import AsyncSubscriber, aget
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.liveliness import AliveEvent, AliveWatcher
from fusionkit.mesh.messages import (
    BodyFrameMsg,
    MessageError,
    SensorInfoMsg,
    ServiceStatsMsg,
    TruthFrameMsg,
)
from fusionkit.mesh.session import close_session, open_session
from fusionkit.sim.rig import default_rig
from fusionkit_services.kinect_capture.service import CaptureConfig
from fusionkit_services.kinect_capture.service import main as capture_main
from fusionkit_services.mesh_clock.service import main as clock_main
from tests.integration.meshutil import async_wait_until, loopback_pair, run_service

pytestmark = pytest.mark.integration

KEYS = KeySpace()

#: Seconds a wait may go without progress (no new frame, no answer) before it fails: a guard
#: against a hang, not a claim about this machine's speed.
STALL_S = 15.0


@contextlib.asynccontextmanager
async def _capture_mesh(cfg: CaptureConfig, **consumers):
    """mesh-clock (the seed), kinect-capture with `cfg` and each of `consumers` (name=main) as
    services, and a session for the test, which is yielded."""
    clock_settings, peer = loopback_pair()
    async with contextlib.AsyncExitStack() as stack:
        await stack.enter_async_context(run_service("mesh-clock", clock_settings, clock_main))
        capture = partial(capture_main, cfg=cfg)
        await stack.enter_async_context(run_service("kinect-capture", peer, capture))
        for name, main in consumers.items():
            await stack.enter_async_context(run_service(name, peer, main, stats_period_s=0.1))
        session = await open_session(peer)
        try:
            yield session
        finally:
            await close_session(session)


def _collect(sub: AsyncSubscriber, out: list, decode):
    """A task appending ``(key, message)`` for each sample of `sub` to `out`."""

    async def run():
        async for r in sub:
            out.append((r.key, decode(r.payload)))

    return asyncio.ensure_future(run())


def test_a_capture_that_fell_behind_skips_the_stale_frames_and_says_so():
    """The event loop blocked for 0.6 s (a machine too busy for the service): the frames due
    meanwhile are over ``max_lateness_s`` late by the time the loop runs again, so they are
    skipped and counted, not sent in a burst; what is sent after is fresh again."""
    cfg = CaptureConfig(sensors=1, seed=5, clock_samples=4, truth=False, max_lateness_s=0.1)

    async def run():
        async with _capture_mesh(cfg) as session:
            frames: list = []
            sub = AsyncSubscriber(session, KEYS.sensor_bodies("*"), maxlen=10_000)
            task = _collect(sub, frames, BodyFrameMsg.decode)
            await async_wait_until(
                lambda: len(frames) >= 40, STALL_S, what="40 frames", progress=lambda: len(frames)
            )
            time.sleep(0.6)  # blocks the loop the capture runs on: ~18 frames fall due
            n = len(frames)
            await async_wait_until(
                lambda: len(frames) >= n + 40,
                STALL_S,
                what="40 more frames",
                progress=lambda: len(frames),
            )
            stats = await aget(session, KEYS.stats("kinect-capture", "*"))
            task.cancel()
            sub.close()
        return frames, stats

    frames, stats = asyncio.run(run())
    stale = sum(  # skipped as late, or never made (a stall past a second: the scene skipped on)
        ServiceStatsMsg.decode(r.payload).counters.get(name, 0)
        for r in stats
        if r.ok
        for name in ("frames_stale", "frames_skipped")
    )
    seq = [m.frame.seq for _k, m in frames][10:]
    gaps = seq[-1] - seq[0] + 1 - len(seq)
    assert seq == sorted(set(seq))
    # the stall's frames (all but those due in its last 0.1 s, still sent late) went missing,
    # and every missing frame was counted as skipped (a busy machine may add more of both;
    # the count is read after the last frame received, so it may also hold later skips)
    assert gaps >= 10, (gaps, seq)
    assert gaps <= stale, (stale, gaps)


def test_capture_publishes_ordered_gap_free_frames_in_mesh_time():
    cfg = CaptureConfig(sensors=2, seed=3, clock_samples=8)

    t_start = time.time_ns()

    async def run():
        async with _capture_mesh(cfg) as session:
            frames: list = []
            truths: list = []
            sub = AsyncSubscriber(session, KEYS.sensor_bodies("*"))
            tsub = AsyncSubscriber(session, KEYS.truth_world())
            tasks = [
                _collect(sub, frames, BodyFrameMsg.decode),
                _collect(tsub, truths, TruthFrameMsg.decode),
            ]
            await async_wait_until(
                lambda: len(frames) >= 100,
                STALL_S,
                what="100 body frames",
                progress=lambda: len(frames),
            )
            infos = await aget(session, KEYS.sensor_info("*"))
            stats = await aget(session, KEYS.stats("kinect-capture", "*"))
            for t in tasks:
                t.cancel()
            sub.close()
            tsub.close()
        return frames, truths, infos, stats

    frames, truths, infos, stats = asyncio.run(run())
    # frames skipped as too late to send, or never made (the scene skipped on a second behind:
    # a machine too busy to keep real time), are counted
    stale = sum(
        ServiceStatsMsg.decode(r.payload).counters.get(name, 0)
        for r in stats
        if r.ok
        for name in ("frames_stale", "frames_skipped")
    )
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
        assert seq == sorted(set(seq)), f"{sid}: disorder or repeats {seq}"
        gaps = seq[-1] - seq[0] + 1 - len(seq)
        assert gaps <= stale, f"{sid}: {gaps} frames missing, {stale} counted stale: {seq}"
        t = np.array([m.frame.t_capture_ns for m in msgs])
        assert (np.diff(t) > 0).all()
        # 30 fps on the mesh axis (the sensor's crystal drifts at most 50 ppm): every step is
        # a whole number of frame periods (more than one where frames were skipped as late:
        # a loaded machine sends fewer, on the same grid)
        periods = np.diff(t) / (1e9 / 30)
        assert np.all(np.abs(periods - np.round(periods)) < 1e-2), periods
        # mesh time here is this machine's clock: capture times fall within this test's run,
        # although the simulated sensor clocks are offset by up to 50 ms
        assert (t > t_start).all() and (t < t_now).all()
        sent = np.array([m.t_sent_ns for m in msgs])
        delay_ms = (sent - t) / 1e6
        # stamped at capture, not when sent: the simulated delivery delay (3 +- 1.5 ms) lies
        # between (a loaded machine only adds to it)
        assert np.median(delay_ms) > 1.0, f"{sid}: capture-to-send {np.median(delay_ms)} ms"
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
    """The offsets in sensor info are the negated simulated node-clock offsets, each within
    what the protocol guarantees: half the round trip of the sample it came from, plus the
    clock's drift since the capture started (the estimate is that sample's midpoint offset)."""
    cfg = CaptureConfig(sensors=4, seed=5, clock_samples=8)
    clocks = {s.sensor_id: s.clock for s in default_rig(n_sensors=4, seed=5).sensors}
    t_start = time.time_ns()  # before the capture maps the rig's epoch to its start

    async def run():
        async with _capture_mesh(cfg) as session:

            async def all_synced():
                replies = await aget(session, KEYS.sensor_info("*"))
                msgs = [SensorInfoMsg.decode(r.payload) for r in replies if r.ok]
                return msgs if len(msgs) == 4 and all(m.clock for m in msgs) else None

            return await async_wait_until(all_synced, STALL_S, interval_s=0.2)

    for m in asyncio.run(run()):
        # offset = mesh - local = -(local - true): the node clock runs offset_ns ahead of true
        clock = clocks[m.info.sensor_id]
        err_ms = (m.clock.offset_ns + clock.offset_ns) / 1e6
        drift_ms = abs(clock.drift_ppm) * 1e-6 * (m.clock.t_sync_ns - t_start) / 1e6
        bound_ms = m.clock.rtt_ns / 2e6 + drift_ms
        assert abs(err_ms) <= bound_ms, (
            f"{m.info.sensor_id}: offset error {err_ms:.3f} ms > {bound_ms:.3f} ms "
            f"(rtt {m.clock.rtt_ns / 1e6:.3f} ms, drift {drift_ms:.3f} ms)"
        )
    assert max(abs(c.offset_ns) for c in clocks.values()) > 5e6  # the offsets are not trivially 0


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
        async with _capture_mesh(cfg, consumer=consumer) as session:
            await async_wait_until(
                lambda: len(received) >= 5,
                STALL_S,
                what="good frames",
                progress=lambda: len(received),
            )
            # sent blocking: a loaded machine's full queue would drop a put (Zenoh's default
            # congestion control), and the test counts every bad message
            for p in bad_payloads:
                for sensor in ("kinect-0", "rogue"):
                    session.put(
                        KEYS.sensor_bodies(sensor), p, congestion_control=CongestionControl.BLOCK
                    )
            n_before = len(received)

            counted = [0]  # decode_errors of the last snapshot: the progress of the wait

            async def stats():
                seen = len(received)  # before the snapshot, which counted at least these
                replies = await aget(session, KEYS.stats("consumer", "t"))
                m = ServiceStatsMsg.decode(replies[0].payload) if replies else None
                counted[0] = m.counters["decode_errors"] if m else counted[0]
                return (m, seen) if m and m.counters["decode_errors"] >= 10 else None

            # progress is the count waited for: frames that keep coming are not progress
            m, seen = await async_wait_until(
                stats, STALL_S, interval_s=0.1, what="10 decode errors", progress=lambda: counted[0]
            )
            await async_wait_until(
                lambda: len(received) >= n_before + 10,
                STALL_S,
                what="good frames after the bad ones",
                progress=lambda: len(received),
            )
            return m, seen

    m, seen = asyncio.run(run())
    assert m.counters["decode_errors"] == 2 * len(bad_payloads)
    assert m.counters["messages_in"] >= seen
    assert received == sorted(received)


def test_liveliness_shows_a_service_appear_and_disappear():
    """A service's token (``serve`` declares it) joins while it runs and leaves when it stops:
    one join, then one leave, as events and in the live set. (The watcher's own semantics,
    history and listing are tested on bare tokens in test_bridge.py.)"""
    key = KEYS.alive("mesh-clock", "live")

    async def run():
        clock_settings, peer = loopback_pair()
        session = await open_session(peer)
        try:
            async with AliveWatcher(session, KEYS.alive()) as watcher:
                async with run_service("mesh-clock", clock_settings, clock_main, instance="live"):
                    joined = await asyncio.wait_for(anext(watcher), STALL_S)
                    alive_while = watcher.alive
                left = await asyncio.wait_for(anext(watcher), STALL_S)
                return joined, alive_while, left, watcher.alive, watcher.dropped
        finally:
            await close_session(session)

    joined, alive_while, left, alive_after, dropped = asyncio.run(run())
    assert joined == AliveEvent("join", key)
    assert alive_while == {key}
    assert left == AliveEvent("leave", key)
    assert alive_after == frozenset() and dropped == 0


def test_clock_replies_are_validated():
    """A malformed clock reply is not used as a sample."""
    from fusionkit.mesh.bridge import AsyncQueryable
    from fusionkit.mesh.clock import ClockPoll, poll_clock

    async def run():
        a, b = loopback_pair()
        sa, sb = await open_session(a), await open_session(b)
        try:

            async def rogue(_q):
                return [(KEYS.clock(), b'{"type": "clock", "v": 1, "t_ns": "soon"}')]

            qbl = AsyncQueryable(sa, KEYS.clock(), rogue)
            await async_wait_until(
                lambda: aget(sb, KEYS.clock(), timeout_s=0.5), STALL_S, what="rogue clock reachable"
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


def test_a_restarted_capture_publishes_on_its_cached_clock_offsets_while_the_clock_is_down(
    state_dir,
):
    """A capture keeps its measured offsets (``kinect-capture-t.clock.json``); restarted with
    the mesh clock gone, it publishes at once on them, its frames in the first run's mesh
    time, and says in its sensor info that they come from no exchange of this run."""
    start = time.time_ns() + 1_000_000_000  # one rig, one scene for both runs
    cfg = CaptureConfig(sensors=2, seed=3, clock_samples=4, truth=False, start_wall_ns=start)
    cache = state_dir / "kinect-capture-t.clock.json"

    async def frames_of(session, n: int) -> list[tuple[int, BodyFrameMsg]]:
        got: list = []
        sub = AsyncSubscriber(session, KEYS.sensor_bodies("*"))

        async def take():
            async for r in sub:
                got.append((time.time_ns(), BodyFrameMsg.decode(r.payload)))

        task = asyncio.ensure_future(take())
        await async_wait_until(
            lambda: len(got) >= n, STALL_S, what=f"{n} body frames", progress=lambda: len(got)
        )
        task.cancel()
        sub.close()
        return got

    async def first_run():
        async with _capture_mesh(cfg) as session:
            got = await frames_of(session, 30)
            await async_wait_until(cache.exists, STALL_S, what="the clock cache written")
        return got

    async def restarted():  # the test's session is the seed; nobody answers the clock
        seed, peer = loopback_pair()
        session = await open_session(seed)
        try:
            async with run_service("kinect-capture", peer, partial(capture_main, cfg=cfg)):
                got = await frames_of(session, 30)
                infos = [
                    SensorInfoMsg.decode(r.payload)
                    for r in await aget(session, KEYS.sensor_info("*"))
                    if r.ok
                ]
                clock_answers = [
                    r for r in await aget(session, KEYS.clock(), timeout_s=0.5) if r.ok
                ]
        finally:
            await close_session(session)
        return got, infos, clock_answers

    before = asyncio.run(first_run())
    got, infos, clock_answers = asyncio.run(restarted())
    assert not clock_answers  # the clock really was down
    # Each simulated sensor captures on a 30 fps grid of true time, which is mesh time here
    # (the clock host was this host): with its offset right (-7.3 and +12.9 ms for this rig),
    # a restarted sensor's frames fall on the grid of its first run's frames.
    ref = {m.frame.sensor_id: m.frame.t_capture_ns for _, m in before}
    period_ns = 1e9 / 30

    def off_grid_ms(m: BodyFrameMsg) -> float:
        d = (m.frame.t_capture_ns - ref[m.frame.sensor_id]) % period_ns
        return min(d, period_ns - d) / 1e6

    assert max(off_grid_ms(m) for _, m in before) < 0.5  # the grid is there
    worst = max(off_grid_ms(m) for _, m in got)
    assert worst < 1.0, f"restarted frames {worst:.3f} ms off their sensor's grid"
    assert {m.info.sensor_id for m in infos} == {"kinect-0", "kinect-1"}
    assert all(m.clock is not None and m.clock.samples == 0 for m in infos), infos
