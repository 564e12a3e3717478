"""The fuser on real Zenoh sessions: rated frames and registrations in, fused frames and users
out at the configured rate; latched users, malformed input, registration updates, run-time
configuration (also through ``fusionkit fuser config``), and a capture process dying mid-run.

The fuser runs in-process (``fusionkit.mesh.service.serve``) with its own session, hosting the
mesh clock; the test's session is the seed. Its input is the simulated rig's frames rated with
the shipped ONNX error model, played back in real time: each frame is put when it would have
arrived, stamped with its true capture time moved to now (mesh time is this host's clock, the
clock host's). Registrations are published by the test with the simulator's true extrinsics
(a test may use truth; the service never does). The sensor-dropout test runs the real capture,
error-predict and fuser processes instead.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import subprocess
import sys
import time
from functools import partial

import numpy as np
import orjson
import pytest

from fusionkit.errormodel.rating import load_default_model, rate_frame
from fusionkit.evaluation.registration import true_sensor2main
from fusionkit.fusion.fuser import FuserSettings
from fusionkit.geometry import RigidTransform
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.bridge import (
    AsyncSubscriber,
    LatchedPublisher,
    aget,
    control_publisher,
    latched_subscriber,
)
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import (
    Diversity,
    FusedFrameMsg,
    FusedUserMsg,
    FuserConfigMsg,
    ModelRef,
    RatedFrameMsg,
    RegistrationMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.session import MeshSettings, close_session, open_session
from fusionkit.sim.rig import RigSimulator, default_rig
from fusionkit_services.fuser.service import SERVICE, FuserConfig
from fusionkit_services.fuser.service import main as fuser_main
from tests.integration.meshutil import (
    async_wait_until,
    free_port,
    loopback_pair,
    run_service,
    wait_subscribed,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]

KEYS = KeySpace()
SENSORS = [f"kinect-{i}" for i in range(4)]
RIG_SEED = 3
FEED_S = 12
INSTANCE = "t"
#: A fused user may be this far (mean over its joints, m) from the truth: a sanity bound, not
#: an evaluation (``fusionkit eval`` measures the accuracy).
TRUTH_TOL_M = 0.15
#: The core's default settings (what a FuserConfig that sets nothing runs with).
DEFAULTS = FuserSettings()


# -- the input: the simulated rig, rated, played back in real time ----------------------------


@dataclasses.dataclass(frozen=True)
class Feed:
    """Rated frames in arrival order, times relative to the start; the truth (person 0)."""

    rig: object
    frames: list[tuple[int, RatedFrameMsg]]  # (arrival, message with its capture time), ns
    truth_t: np.ndarray  # (N,) ns
    truth: np.ndarray  # (N, 25, 3) world

    def truth_in(self, main: str, t_rel_ns: int) -> np.ndarray:
        """The truth at ``t_rel_ns`` in ``main``'s camera frame (the fuser's world)."""
        k = int(np.clip(np.searchsorted(self.truth_t, t_rel_ns), 0, len(self.truth_t) - 1))
        spec = {s.sensor_id: s for s in self.rig.sensors}[main]
        return spec.cam2world.inverse().apply(self.truth[k])


@pytest.fixture(scope="module")
def feed() -> Feed:
    rig = default_rig(seed=RIG_SEED)
    sim, model, tracker = RigSimulator(rig), load_default_model(), HeuristicsTracker()
    ref = ModelRef(model.info.name, model.info.version, model.info.sha256)
    t0 = None
    frames, truth_t, truth = [], [], []
    for _ in range(FEED_S):
        chunk = sim.step(1.0)
        t0 = int(chunk.truth_t_ns[0]) if t0 is None else t0
        truth_t.append(chunk.truth_t_ns - t0)
        truth.append(chunk.truth_positions[:, 0])
        arrivals = []
        for sc in chunk.sensors.values():
            for k, frame in enumerate(sc.body_frames()):
                stamped = dataclasses.replace(frame, t_capture_ns=int(sc.t_true_ns[k]) - t0)
                arrivals.append((int(sc.t_arrival_ns[k]) - t0, stamped))
        arrivals.sort(key=lambda a: a[0])
        for t_arrival, frame in arrivals:
            errors = rate_frame(tracker, model, frame)
            frames.append((t_arrival, RatedFrameMsg(frame=frame, errors_cm=errors, model=ref)))
    return Feed(rig, frames, np.concatenate(truth_t), np.concatenate(truth))


class Player:
    """Puts the feed's frames on the mesh in real time, capture times moved to now (``late_ns``
    earlier: frames that took that long to arrive)."""

    def __init__(self, session, feed: Feed, late_ns: int = 0):
        self.session, self.feed, self.late_ns = session, feed, late_ns
        self.base_ns: int | None = None
        self.sensors = set(SENSORS)  # which sensors are playing (a test may silence some)
        self._pubs: dict[str, object] = {}

    async def play(self, seconds: float | None = None) -> None:
        for sid in SENSORS:
            if sid not in self._pubs:
                self._pubs[sid] = pub = control_publisher(self.session, KEYS.sensor_rated(sid))
                await wait_subscribed(pub)
        self.base_ns = base = time.time_ns() + 50_000_000
        try:
            for t_arrival, msg in self.feed.frames:
                if seconds is not None and t_arrival > seconds * 1e9:
                    break
                wait = (base + t_arrival - time.time_ns()) / 1e9
                if wait > 0:
                    await asyncio.sleep(wait)
                f = msg.frame
                if f.sensor_id not in self.sensors:
                    continue
                frame = dataclasses.replace(f, t_capture_ns=base - self.late_ns + f.t_capture_ns)
                self._pubs[f.sensor_id].put(dataclasses.replace(msg, frame=frame).encode())
        finally:
            if seconds is not None:
                self.close()

    def truth(self, main: str, t_ns: int) -> np.ndarray:
        return self.feed.truth_in(main, t_ns - (self.base_ns - self.late_ns))

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


def registration(
    rig, sensor: str, main: str = "kinect-0", status: str = "registered", revision: int = 1
) -> RegistrationMsg:
    """What the registrar would publish, with the simulator's true transform (truth)."""
    T = true_sensor2main(rig, sensor, main)
    T = RigidTransform(T.rotation, T.translation, sensor, main)
    is_main = sensor == main
    return RegistrationMsg(
        sensor_id=sensor,
        main_sensor=main,
        status="registered" if is_main else status,
        transform=RigidTransform.identity(sensor, main) if is_main else T,
        source="main" if is_main else "skeleton",
        path=(sensor,) if is_main else (sensor, main),
        rms_cm=None if is_main else 2.0,
        samples=0 if is_main else 1000,
        diversity=Diversity((0.5, 0.3, 0.1), 6, False),
        frozen=False,
        revision=revision,
        t_updated_ns=time.time_ns(),
    )


class Registrations:
    """Latched registration publishers, as the registrar keeps them."""

    def __init__(self, session):
        self.session = session
        self._pubs: dict[str, LatchedPublisher] = {}

    def put(self, *msgs: RegistrationMsg) -> None:
        for m in msgs:
            pub = self._pubs.get(m.sensor_id)
            if pub is None:
                pub = self._pubs[m.sensor_id] = LatchedPublisher(
                    self.session, KEYS.registration(m.sensor_id)
                )
            pub.put(m.encode())

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.close()


class Watch:
    """Every fused frame as it arrives: (t_received_ns, FusedFrameMsg)."""

    def __init__(self, session):
        self.sub = AsyncSubscriber(session, KEYS.fused_frame(), maxlen=8192)
        self.frames: list[tuple[int, FusedFrameMsg]] = []
        self._task = asyncio.ensure_future(self._run())

    async def _run(self) -> None:
        async for r in self.sub:
            self.frames.append((r.t_received_ns, FusedFrameMsg.decode(r.payload)))

    def since(self, t_ns: int) -> list[FusedFrameMsg]:
        return [m for t, m in self.frames if t >= t_ns]

    def with_users(self) -> list[FusedFrameMsg]:
        return [m for _, m in self.frames if m.users]

    def close(self) -> None:
        self.sub.close()
        self._task.cancel()


@contextlib.asynccontextmanager
async def _mesh(cfg: FuserConfig):
    """The test's session (the seed), the fuser, and the fuser answering."""
    pair = loopback_pair()
    session = await open_session(pair.a)
    try:
        async with run_service(
            SERVICE, pair.b, partial(fuser_main, cfg=cfg), instance=INSTANCE, stats_period_s=0.5
        ):
            await async_wait_until(lambda: _settings(session), 15, 0.05, what="the fuser")
            yield pair.seed, session
    finally:
        await close_session(session)


async def _settings(session, payload: bytes | None = None):
    for r in await aget(session, KEYS.config(SERVICE), payload=payload, timeout_s=1.0):
        return r
    return None


async def _counters(session) -> dict[str, int]:
    (r,) = await aget(session, KEYS.stats(SERVICE, INSTANCE), timeout_s=2)
    return ServiceStatsMsg.decode(r.payload).counters


def _mean_error_m(user: FusedUserMsg, truth: np.ndarray) -> float:
    ok = np.isfinite(user.positions).all(axis=1)
    return float(np.linalg.norm(user.positions[ok] - truth[ok], axis=1).mean())


def _assert_on_ticks(frames: list[FusedFrameMsg], rate: float, missed: int) -> None:
    """The frames' ticks (fused time + the delay it was fused with, which follows late
    inputs) are the ticks of ``rate``: every interval a whole number of periods. A tick the
    machine was too busy to make is skipped and counted (the fuser's ``ticks_missed``,
    ``missed`` here), never made up: a loaded machine lowers the count of frames, not the rate
    (at load 13 on 2 cores a 120 Hz fuser made every other tick)."""
    period_ns = 1e9 / rate
    dt = np.diff([m.t_ns + m.delay_ns for m in frames])
    ticks = np.round(dt / period_ns)
    assert ticks.min() >= 1 and np.abs(dt - ticks * period_ns).max() <= 0.05 * period_ns, dt
    skipped = int(ticks.sum()) - len(dt)
    assert skipped <= missed, f"{skipped} ticks skipped, {missed} counted missed"


def _jitter_bound_ns(arrivals: list[int], periods: float, rate: float) -> float:
    """A bound for the largest gap between fused frames' arrivals: ``periods`` ticks, or twice
    the largest gap this machine showed in ``arrivals`` (the same run before the event under
    test), whichever is larger: its own load, measured, not a guess."""
    before = np.diff(arrivals) if len(arrivals) > 1 else np.zeros(1)
    return max(periods * 1e9 / rate, 2.0 * float(before.max()))


def _frames_growing(watch: Watch):
    """Progress for ``async_wait_until``: the count of fused frames received."""
    return lambda: len(watch.frames)


def _assert_no_gap(frames: list[FusedFrameMsg], what: str, missed: int) -> None:
    """No fused frame lost between the fuser and the test: ``seq`` counts every tick, the
    skipped ones too, so the jumps in it are at most the ticks the fuser counted missed."""
    seqs = np.array([m.seq for m in frames])
    steps = np.diff(seqs)
    assert (steps >= 1).all(), f"{what}: seq not increasing: {seqs.tolist()}"
    jumped = int((steps - 1).sum())
    assert jumped <= missed, f"{what}: {jumped} seq numbers skipped, {missed} ticks missed"
    assert len({m.epoch_ns for m in frames}) == 1 and frames[0].epoch_ns > 0, what


# -- rate and users ---------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [30.0, 120.0])
def test_fused_frames_arrive_at_the_configured_rate_with_users_once_registered(feed, rate):
    cfg = FuserConfig(rate_hz=rate)

    async def run():
        async with _mesh(cfg) as (_seed_ep, session):
            watch = Watch(session)
            regs = Registrations(session)
            player = Player(session, feed)
            playing = asyncio.ensure_future(player.play())
            try:
                # before any registration: frames at the rate, nobody in the world frame
                await async_wait_until(lambda: len(watch.frames) >= 5, 5, what="fused frames")
                unregistered = [m for _, m in watch.frames]
                regs.put(*(registration(feed.rig, s) for s in SENSORS))
                await async_wait_until(
                    lambda: any(m.registered and m.users for m in watch.since(0)), 10
                )
                t0 = time.time_ns()
                await async_wait_until(
                    lambda: len(watch.since(t0)) >= 2 * rate,
                    5,
                    progress=_frames_growing(watch),
                    what="two seconds' worth of fused frames",
                )
                window = watch.since(t0)
                counters = await _counters(session)
                truth = [player.truth("kinect-0", m.t_ns) for m in window]
                return unregistered, window, truth, counters
            finally:
                playing.cancel()
                player.close()
                watch.close()
                regs.close()

    unregistered, window, truth, counters = asyncio.run(run())
    assert all(m.users == () and not m.registered for m in unregistered)
    _assert_no_gap(window, "2 s window", counters.get("ticks_missed", 0))
    _assert_on_ticks(window, rate, counters.get("ticks_missed", 0))
    for m in window:
        assert m.rate_hz == rate and m.registered
        # the configured delay, more only while inputs arrive late (a loaded machine)
        assert round(DEFAULTS.delay_s * 1e9) <= m.delay_ns <= round(DEFAULTS.delay_max_s * 1e9)
        assert (m.data_model, m.approach) == (DEFAULTS.data_model, DEFAULTS.approach)
        assert m.t_published_ns - m.t_ns >= m.delay_ns
    # fuse() and converting: how fast is bench/bench_fuser.py's to say (a loaded machine took
    # a 10.7 ms median here); this only guards against a tick held far past its time
    took = [m.t_published_ns - m.t_ns - m.delay_ns for m in window]
    assert max(took) < 200_000_000, max(took)
    seen = [m for m in window if m.users]
    assert len(seen) >= 0.9 * len(window), "the one person is fused in nearly every frame"
    errors = [_mean_error_m(m.users[0], t) for m, t in zip(window, truth, strict=True) if m.users]
    assert np.median(errors) < TRUTH_TOL_M, f"median error {np.median(errors):.3f} m"
    assert len({s for m in seen for s in m.users[0].sensors}) >= 2  # fused from several
    assert counters["frames_out"] >= len(window) and counters["frames_in"] > 0
    assert counters["decode_errors"] == 0 and counters.get("frames_refused", 0) == 0


# -- latched users ----------------------------------------------------------------------------


def test_inputs_arriving_late_are_fused_with_a_delay_that_follows_them(feed):
    """Frames 300 ms late (a machine too loaded to keep real time, a slow link): with the
    fixed 35 ms delay every read was 265 ms past the newest frame, beyond the 100 ms cap, and
    nobody was fused (issue 17's overload runs: inputs 0.3-0.5 s late, one person up to 51
    user ids). The delay follows them (AdaptiveDelay): the person is fused in nearly every
    frame, under one id, near the truth, and the fused frames say the delay they used."""
    late_ns = 300_000_000

    async def run():
        async with _mesh(FuserConfig()) as (_seed_ep, session):
            watch = Watch(session)
            regs = Registrations(session)
            player = Player(session, feed, late_ns=late_ns)
            playing = asyncio.ensure_future(player.play())
            try:
                regs.put(*(registration(feed.rig, s) for s in SENSORS))
                # the delay rises 10 ms a tick: about a second to follow 300 ms
                await async_wait_until(
                    lambda: any(m.delay_ns >= late_ns and m.users for m in watch.since(0)),
                    15,
                    # progress is the delay rising, not frames coming (they come anyway)
                    progress=lambda: max([m.delay_ns for m in watch.since(0)] or [0]),
                    what="a fused user at a delay past the inputs' lateness",
                )
                t0 = time.time_ns()
                await async_wait_until(
                    lambda: len(watch.since(t0)) >= 60,
                    10,
                    progress=_frames_growing(watch),
                    what="two seconds' worth of fused frames",
                )
                window = watch.since(t0)
                truth = [player.truth("kinect-0", m.t_ns) for m in window]
                return window, truth, await _counters(session)
            finally:
                playing.cancel()
                player.close()
                watch.close()
                regs.close()

    window, truth, counters = asyncio.run(run())
    _assert_on_ticks(window, DEFAULTS.rate_hz, counters.get("ticks_missed", 0))
    delays = np.array([m.delay_ns for m in window])
    assert (delays >= late_ns).all() and (delays <= DEFAULTS.delay_max_s * 1e9).all(), delays
    assert counters["delay_ms"] >= late_ns / 1e6
    seen = [m for m in window if m.users]
    assert len(seen) >= 0.9 * len(window), "the one person is fused in nearly every frame"
    assert len({u.user_id for m in seen for u in m.users}) == 1, "one person, one id"
    errors = [_mean_error_m(m.users[0], t) for m, t in zip(window, truth, strict=True) if m.users]
    assert np.median(errors) < TRUTH_TOL_M, f"median error {np.median(errors):.3f} m"


def test_a_late_subscriber_and_a_query_get_the_last_user_until_it_is_gone(feed):
    cfg = FuserConfig(user_timeout_s=3.0)

    async def run():
        out = {}
        async with _mesh(cfg) as (_seed_ep, session):
            regs = Registrations(session)
            regs.put(*(registration(feed.rig, s) for s in SENSORS))
            early = AsyncSubscriber(session, KEYS.fused_user(), maxlen=4096)
            last: dict[str, FusedUserMsg] = {}

            async def follow():
                async for r in early:
                    last[r.key] = FusedUserMsg.decode(r.payload)

            following = asyncio.ensure_future(follow())
            await Player(session, feed).play(seconds=2.5)

            async def nobody_left() -> bool:
                """A frame fused after the last user's, with nobody: the person has gone."""
                if not last:
                    return False
                newest = max(u.seq for u in last.values())
                replies = await aget(session, KEYS.fused_frame(), timeout_s=2)
                frames = [FusedFrameMsg.decode(r.payload) for r in replies if r.ok]
                return any(f.users == () and f.seq > newest for f in frames)

            await async_wait_until(nobody_left, 10, 0.1, what="a fused frame without the user")
            out["last"] = dict(last)
            out["query"] = await aget(session, KEYS.fused_user(), timeout_s=2)
            late = latched_subscriber(session, KEYS.fused_user())
            out["late"] = {}

            async def read_late() -> None:
                async for r in late:
                    out["late"][r.key] = FusedUserMsg.decode(r.payload)
                    if len(out["late"]) >= len(out["last"]):
                        return

            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(10.0):  # at once, normally; a deadline, not a wait
                    await read_late()
            late.close()

            async def key_gone() -> bool:  # past user_timeout_s, the key goes away
                return await aget(session, KEYS.fused_user(), timeout_s=2) == []

            await async_wait_until(
                key_gone, cfg.user_timeout_s + 10, 0.1, what="the user's key to go away"
            )
            out["query_after"] = await aget(session, KEYS.fused_user(), timeout_s=2)
            out["frames_after"] = await aget(session, KEYS.fused_frame(), timeout_s=2)
            early.close()
            following.cancel()
            regs.close()
        return out

    out = asyncio.run(run())
    last = out["last"]  # the one person: normally one user, one key
    assert last and all(k == KEYS.fused_user(str(u.user_id)) for k, u in last.items())
    assert sorted(out["late"]) == sorted(last)  # at once, without a new put
    for key, user in last.items():
        late = out["late"][key]
        assert (late.seq, late.t_ns) == (user.seq, user.t_ns)
        np.testing.assert_array_equal(late.positions, user.positions)
    replies = {r.key: FusedUserMsg.decode(r.payload) for r in out["query"] if r.ok}
    assert {k: u.seq for k, u in replies.items()} == {k: u.seq for k, u in last.items()}
    assert out["query_after"] == []
    (frame,) = out["frames_after"]
    f = FusedFrameMsg.decode(frame.payload)
    newest = max(u.seq for u in last.values())
    assert f.users == () and f.seq > newest  # still publishing, nobody to fuse


# -- malformed input --------------------------------------------------------------------------


def test_malformed_input_is_counted_and_dropped_and_fusing_goes_on(feed):
    cfg = FuserConfig()
    bad_frames = [b"not json", b'{"type": "rated", "v": 1}', orjson.dumps({"type": "bodies"})]
    good = FuserConfigMsg({"rate_hz": 30}).encode()

    async def run():
        async with _mesh(cfg) as (_seed_ep, session):
            watch = Watch(session)
            pub = control_publisher(session, KEYS.sensor_rated("kinect-1"))
            await wait_subscribed(pub)
            for payload in bad_frames:
                pub.put(payload)
            pub.undeclare()
            reg = LatchedPublisher(session, KEYS.registration("kinect-2"))
            reg.put(b'{"type": "registration", "v": 1, "sensor_id": "kinect-2"}')
            cfg_pub = control_publisher(session, KEYS.config(SERVICE))
            await wait_subscribed(cfg_pub)
            cfg_pub.put(b"\x00garbage")
            cfg_pub.put(good)
            await async_wait_until(
                lambda: _counters_at_least(session, "decode_errors", len(bad_frames) + 2), 5, 0.05
            )
            regs = Registrations(session)
            regs.put(*(registration(feed.rig, s) for s in SENSORS))
            # fusing goes on: played until 40 frames with users came (by their progress, not
            # a fixed play time, which a loaded machine may spend with no frame fused)
            player = Player(session, feed)
            playing = asyncio.ensure_future(player.play())
            try:
                await async_wait_until(
                    lambda: len(watch.with_users()) >= 40,
                    10,
                    progress=_frames_growing(watch),
                    what="40 fused frames with users after the malformed input",
                )
            finally:
                playing.cancel()
                player.close()
            counters = await _counters(session)
            frames = [m for _, m in watch.frames]
            reg.close()
            cfg_pub.undeclare()
            regs.close()
            watch.close()
            return counters, frames

    counters, frames = asyncio.run(run())
    assert counters["decode_errors"] == len(bad_frames) + 2  # frames, a registration, a config
    assert counters["config_errors"] == 1 and counters["config_changes"] == 1
    assert counters["frames_in"] > 40 and counters.get("frames_refused", 0) == 0
    assert sum(1 for m in frames if m.users) >= 40


async def _counters_at_least(session, name: str, n: int) -> bool:
    return (await _counters(session)).get(name, 0) >= n


# -- registration updates ---------------------------------------------------------------------


def test_a_registration_update_takes_effect_at_the_next_frames_without_a_gap(feed):
    cfg = FuserConfig()
    rig = feed.rig

    async def run():
        out = {}
        async with _mesh(cfg) as (_seed_ep, session):
            watch, regs, player = Watch(session), Registrations(session), Player(session, feed)
            regs.put(
                registration(rig, "kinect-0"),
                registration(rig, "kinect-1"),
                registration(rig, "kinect-2", status="converging"),
                registration(rig, "kinect-3", status="stale"),
            )
            playing = asyncio.ensure_future(player.play())
            try:
                # 60 frames with users first: two seconds of this machine's own tick jitter
                # to judge the ticks around the updates by
                await async_wait_until(
                    lambda: len(watch.with_users()) >= 60,
                    10,
                    progress=_frames_growing(watch),
                    what="60 fused frames with users",
                )
                out["t_k2"] = time.time_ns()
                regs.put(registration(rig, "kinect-2", revision=2))
                await async_wait_until(
                    lambda: _fused_from(watch, out["t_k2"] + 200_000_000, "kinect-2", 20),
                    5,
                    progress=_frames_growing(watch),
                    what="20 frames with users fused from kinect-2 too",
                )
                out["t_main"] = time.time_ns()
                # `fusionkit registration main kinect-1`: every sensor re-expressed in kinect-1's
                regs.put(*(registration(rig, s, main="kinect-1", revision=3) for s in SENSORS))
                await async_wait_until(
                    lambda: _fused_from(watch, out["t_main"] + 200_000_000, "kinect-3", 20),
                    5,
                    progress=_frames_growing(watch),
                    what="20 frames with users fused from kinect-3 in kinect-1's frame",
                )
                out["frames"] = list(watch.frames)
                out["missed"] = (await _counters(session)).get("ticks_missed", 0)
                out["truth"] = {
                    id(m): (player.truth("kinect-0", m.t_ns), player.truth("kinect-1", m.t_ns))
                    for _, m in watch.frames
                }
            finally:
                playing.cancel()
                player.close()
                watch.close()
                regs.close()
        return out

    out = asyncio.run(run())
    frames = [m for t, m in out["frames"] if t >= out["t_k2"] - 1_000_000_000]
    _assert_no_gap(frames, "around the updates", out["missed"])
    # the gaps between fused frames in the half second after each update, against the
    # largest gap of the rest of the run (after its first 10 frames: the mesh's start is not
    # the steady state): an update that held a tick shows there, the machine's own load in
    # both (a fixed bound failed at load 4: 191 ms against 149 ms, gaps of 116 ms elsewhere)
    t = np.array([t for t, _ in out["frames"][10:]])
    gaps, at = np.diff(t), t[1:]
    near = np.zeros(len(gaps), dtype=bool)
    for t_update in (out["t_k2"], out["t_main"]):
        near |= (at >= t_update) & (at <= t_update + 500_000_000)
    assert near.any() and (~near).sum() > 60
    bound = _jitter_bound_ns(np.cumsum(np.r_[0, gaps[~near]]).tolist(), 3, DEFAULTS.rate_hz)
    assert gaps[near].max() < bound, (
        f"a tick came {gaps[near].max() / 1e6:.0f} ms after the one before it just after an "
        f"update (bound {bound / 1e6:.0f} ms: twice the largest gap elsewhere, at least 3 ticks)"
    )

    def sensors(ms):
        return {s for m in ms for u in m.users for s in u.sensors}

    before = [m for t, m in out["frames"] if t < out["t_k2"]]
    assert "kinect-2" not in sensors(before) and "kinect-3" not in sensors(before)
    k2 = [m for t, m in out["frames"] if out["t_k2"] + 200_000_000 <= t < out["t_main"]]
    assert "kinect-2" in sensors(k2) and "kinect-3" not in sensors(k2)  # stale is not used
    # the world is kinect-0's camera frame until the main switch, kinect-1's after it
    for ms, which in ((before + k2, 0), ([m for t, m in out["frames"] if t > out["t_main"]], 1)):
        settled = [m for m in ms[-20:] if m.users]
        assert len(settled) >= 15
        errors = [_mean_error_m(m.users[0], out["truth"][id(m)][which]) for m in settled]
        assert np.median(errors) < TRUTH_TOL_M, (which, np.median(errors))
    after = [m for t, m in out["frames"] if t > out["t_main"] + 200_000_000]
    assert "kinect-3" in sensors(after)  # registered with the new main sensor


def _fused_from(watch: Watch, t_ns: int, sensor: str, n: int) -> bool:
    """Whether ``n`` frames with users arrived since ``t_ns`` and ``sensor`` is fused in them."""
    ms = [m for m in watch.since(t_ns) if m.users]
    return len(ms) >= n and any(sensor in u.sensors for m in ms for u in m.users)


# -- run-time configuration -------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_config_changes_rate_and_approach_at_run_time_and_a_bad_one_is_refused(feed):
    cfg = FuserConfig(rate_hz=30.0)

    async def run():
        out = {}
        async with _mesh(cfg) as (seed, session):
            watch = Watch(session)
            pub = control_publisher(session, KEYS.config(SERVICE))
            await wait_subscribed(pub)
            await async_wait_until(lambda: len(watch.frames) >= 5, 5, what="fused frames")
            t = time.time_ns()
            pub.put(FuserConfigMsg({"rate_hz": 60, "approach": "best"}).encode())
            await async_wait_until(lambda: any(m.rate_hz == 60 for m in watch.since(t)), 2)
            t1 = time.time_ns()
            await async_wait_until(
                lambda: len(watch.since(t1)) >= 90, 5, progress=_frames_growing(watch)
            )
            out["fast"] = watch.since(t1)
            pub.put(FuserConfigMsg({"rate_hz": 0}).encode())  # out of range: refused
            pub.put(FuserConfigMsg({"filters": {"kalman": False}}).encode())  # unknown field
            await async_wait_until(lambda: _counters_at_least(session, "config_errors", 2), 3)
            t2 = time.time_ns()
            await async_wait_until(
                lambda: len(watch.since(t2)) >= 60, 5, progress=_frames_growing(watch)
            )
            out["kept"] = watch.since(t2)
            out["query"] = FuserConfigMsg.decode((await _settings(session)).payload).settings
            # the same through a query (what `fusionkit fuser config --set` sends)
            bad = await _settings(session, FuserConfigMsg({"delay_s": 2.0}).encode())
            out["query_refused"] = (bad.ok, bad.error)
            ok = await _settings(session, FuserConfigMsg({"rate_hz": 30}).encode())
            out["query_ok"] = FuserConfigMsg.decode(ok.payload).settings
            # and the command line
            at = ("--connect", seed)
            out["cli_show"] = await asyncio.to_thread(_cli, "fuser", "config", *at)
            out["cli_set"] = await asyncio.to_thread(
                _cli, "fuser", "config", "--set", "filters.kalman_output=false",
                "--set", "data_model=joint", *at,
            )  # fmt: skip
            out["cli_bad"] = await asyncio.to_thread(
                _cli, "fuser", "config", "--set", "approach=mean", "--json", *at
            )
            out["cli_json"] = await asyncio.to_thread(_cli, "fuser", "config", "--json", *at)
            out["counters"] = await _counters(session)
            watch.close()
            pub.undeclare()
        out["cli_none"] = await asyncio.to_thread(
            _cli, "fuser", "config", "--connect", seed, "--timeout", "0.5"
        )
        return out

    out = asyncio.run(run())
    fast = out["fast"]
    missed = out["counters"].get("ticks_missed", 0)
    _assert_on_ticks(fast, 60, missed)
    assert all((m.rate_hz, m.approach) == (60.0, "best") for m in fast)
    kept = out["kept"]
    _assert_on_ticks(kept, 60, missed)
    assert all(m.rate_hz == 60 for m in kept)
    assert out["query"]["rate_hz"] == 60 and out["query"]["approach"] == "best"
    assert out["query"]["filters"]["kalman_output"] is True  # the whole settings
    ok, error = out["query_refused"]
    assert not ok and "delay_s" in error
    assert out["query_ok"]["rate_hz"] == 30
    show = out["cli_show"]
    assert show.returncode == 0, show.stderr
    rows = dict(line.split(None, 1) for line in show.stdout.splitlines())
    assert rows["rate_hz"] == "30.0" and rows["filters.kalman_output"] == "true"
    s = out["cli_set"]
    assert s.returncode == 0, s.stderr
    rows = dict(line.split(None, 1) for line in s.stdout.splitlines())
    assert rows["filters.kalman_output"] == "false" and rows["data_model"] == '"joint"'
    bad = out["cli_bad"]
    assert bad.returncode == 1 and "refused" in bad.stderr and "approach" in bad.stderr
    (line,) = out["cli_json"].stdout.splitlines()
    doc = orjson.loads(line)
    assert doc["key"] == KEYS.config(SERVICE) and doc["payload"]["type"] == "fuser_config"
    assert doc["payload"]["settings"]["data_model"] == "joint"
    none = out["cli_none"]
    assert none.returncode == 1 and "no fuser answered" in none.stderr
    c = out["counters"]
    assert c["config_errors"] == 4 and c["config_changes"] == 3  # put, query, cli


# -- a capture process dies -------------------------------------------------------------------


def test_a_killed_capture_process_leaves_fused_output_from_the_others_within_a_second(feed):
    """Two capture processes share the rig (kinect-0,1 and kinect-2,3), error-predict rates
    them and a fuser process (hosting the clock) fuses; the second capture is killed."""
    from tests.smoke.procutil import service

    port = free_port()
    seed = f"tcp/127.0.0.1:{port}"
    common = ("--no-multicast", "--instance")
    peer = ("--listen", "tcp/127.0.0.1:0", "--connect", seed)
    procs = []
    fuser = service("fuser", "--listen", seed, *common, "fuser")
    procs.append(fuser)

    async def run():
        out = {}
        session = await open_session(
            MeshSettings(listen=("tcp/127.0.0.1:0",), connect=(seed,), multicast=False)
        )
        try:
            regs = Registrations(session)
            regs.put(*(registration(feed.rig, s) for s in SENSORS))
            watch = Watch(session)

            def seen() -> set[str]:
                return {s for m in watch.since(0) for u in m.users for s in u.sensors}

            # four processes start on a machine of any load: the wait follows their progress
            # (sensors seen, lines the processes print while they start), not a fixed guess
            ok = await async_wait_until(
                lambda: seen() >= set(SENSORS),
                30,
                0.1,
                what="users from all four sensors",
                progress=lambda: (len(seen()), sum(len(p.lines) for p in procs)),
            )
            assert ok
            victim = procs[-1]
            t_kill = time.time_ns()
            victim.kill()
            await async_wait_until(
                lambda: len([t for t, _ in watch.frames if t >= t_kill + 1_000_000_000]) >= 30,
                5,
                progress=_frames_growing(watch),
                what="a second of fused frames after the kill",
            )
            out["t_kill"], out["frames"] = t_kill, list(watch.frames)
            watch.close()
            regs.close()
        finally:
            await close_session(session)
        return out

    try:
        fuser.wait_for("serving", 30)
        procs.append(service("error_predict", *peer, *common, "ep"))
        procs.append(
            service("kinect_capture", *peer, *common, "a", "--sensor-id", "kinect-0",
                    "--sensor-id", "kinect-1", "--seed", str(RIG_SEED))
        )  # fmt: skip
        procs.append(
            service("kinect_capture", *peer, *common, "b", "--sensor-id", "kinect-2",
                    "--sensor-id", "kinect-3", "--seed", str(RIG_SEED), "--no-truth")
        )  # fmt: skip
        out = asyncio.run(run())
        assert fuser.popen.poll() is None, fuser.output()
    finally:
        for p in reversed(procs):
            p.kill()
    t_kill = out["t_kill"]
    after = [(t, m) for t, m in out["frames"] if t >= t_kill]
    arrivals = np.array([t for t, _ in after])
    before = [t for t, _ in out["frames"] if t_kill - 2_000_000_000 <= t < t_kill]
    bound = _jitter_bound_ns(before, 6, DEFAULTS.rate_hz)  # 0.2 s on an idle machine
    assert len(after) >= 50 and np.diff(arrivals).max() < bound, "fused output stopped"
    settled = [m for t, m in after if t >= t_kill + 1_000_000_000]
    with_users = [m for m in settled if m.users]
    assert len(with_users) >= 0.8 * len(settled), "no user from the remaining sensors"
    left = {s for m in settled for u in m.users for s in u.sensors}
    assert left and left <= {"kinect-0", "kinect-1"}, left


# -- the fuser restarts -----------------------------------------------------------------------


def test_a_restarted_fuser_shows_a_new_epoch_and_never_reuses_a_user_id(feed):
    """Two runs of the fuser on one state folder (the test's): the consumer sees the restart
    in ``epoch_ns``, and the second run's users get ids the first never handed out."""
    cfg = FuserConfig()

    async def one_run() -> list[FusedFrameMsg]:
        async with _mesh(cfg) as (_seed_ep, session):
            watch, regs, player = Watch(session), Registrations(session), Player(session, feed)
            regs.put(*(registration(feed.rig, s) for s in SENSORS))
            playing = asyncio.ensure_future(player.play())
            try:
                await async_wait_until(
                    lambda: len(watch.with_users()) >= 10,
                    10,
                    progress=_frames_growing(watch),
                    what="10 fused frames with users",
                )
                return [m for _, m in watch.frames]
            finally:
                playing.cancel()
                player.close()
                watch.close()
                regs.close()

    first, second = asyncio.run(one_run()), asyncio.run(one_run())
    epochs = [{m.epoch_ns for m in run} for run in (first, second)]
    assert all(len(e) == 1 for e in epochs) and min(epochs[1]) > max(epochs[0]) > 0, epochs
    ids = [{u.user_id for m in run for u in m.users} for run in (first, second)]
    assert ids[0] and ids[1] and max(ids[0]) < min(ids[1]), ids
    assert second[0].seq < first[-1].seq  # its seq began again: the epoch is what says so


# -- a standby fuser --------------------------------------------------------------------------


def test_a_standby_fuser_takes_over_within_a_second_of_a_kill_with_the_same_user_ids(feed):
    """Two fuser processes on the test's mesh: "a" (older, hosting the mesh clock) is active,
    "b" a warm standby that publishes nothing; "a" is SIGKILLed: "b" publishes from its next
    tick, its users under the ids "a" gave them."""
    from tests.smoke.procutil import service

    port = free_port()
    seed = f"tcp/127.0.0.1:{port}"
    peer = ("--listen", "tcp/127.0.0.1:0", "--connect", seed, "--no-multicast")
    procs = []

    async def run():
        out = {}
        session = await open_session(MeshSettings(listen=(seed,), multicast=False))
        regs = Registrations(session)
        watch, player = Watch(session), Player(session, feed)
        playing = None
        try:
            regs.put(*(registration(feed.rig, s) for s in SENSORS))
            procs.append(service("fuser", *peer, "--instance", "a"))
            await asyncio.to_thread(procs[0].wait_for, "serving", 60)
            procs.append(service("fuser", *peer, "--instance", "b", "--no-clock"))
            await asyncio.to_thread(procs[1].wait_for, "serving", 60)
            playing = asyncio.ensure_future(player.play())
            await async_wait_until(
                lambda: len(watch.with_users()) >= 60,
                20,
                progress=_frames_growing(watch),
                what="60 fused frames with users",
            )
            out["t_kill"] = time.time_ns()
            procs[0].kill()
            await async_wait_until(
                lambda: sum(1 for t, m in watch.frames if t > out["t_kill"] and m.users) >= 60,
                20,
                progress=_frames_growing(watch),
                what="60 fused frames with users after the kill",
            )
            out["frames"] = list(watch.frames)
            out["b"] = await _counters_of(session, "b")
        finally:
            if playing is not None:
                playing.cancel()
            player.close()
            watch.close()
            regs.close()
            await close_session(session)
        return out

    try:
        out = asyncio.run(run())
    finally:
        for p in reversed(procs):
            p.kill()
    t_kill = out["t_kill"]
    before = [(t, m) for t, m in out["frames"] if t < t_kill]
    after = [(t, m) for t, m in out["frames"] if t > t_kill]
    epochs_before = {m.epoch_ns for _, m in before}
    assert len(epochs_before) == 1, f"two fusers published at once: {epochs_before}"
    took_over = [(t, m) for t, m in after if m.epoch_ns not in epochs_before]
    assert took_over, "the standby never published"
    # the gap the consumer saw: its last frame from "a" to the first from "b"
    last_a = max(t for t, m in out["frames"] if m.epoch_ns in epochs_before)
    gap_ns = took_over[0][0] - last_a
    bound = _jitter_bound_ns([t for t, _ in before[10:]], 30, DEFAULTS.rate_hz)  # 1 s idle
    assert gap_ns < bound, f"{gap_ns / 1e6:.0f} ms without fused frames (bound {bound / 1e6:.0f})"
    ids_a = {u.user_id for _, m in before[-30:] for u in m.users}
    ids_b = {u.user_id for _, m in took_over[:30] for u in m.users}
    assert ids_a and ids_b == ids_a, (ids_a, ids_b)  # the one person, under the same id
    assert out["b"]["active"] == 1 and out["b"]["became_active"] == 1
    print(f"standby takeover: {gap_ns / 1e6:.0f} ms without fused frames, ids {sorted(ids_b)}")


async def _counters_of(session, instance: str) -> dict[str, int]:
    (r,) = await aget(session, KEYS.stats(SERVICE, instance), timeout_s=2)
    return ServiceStatsMsg.decode(r.payload).counters
