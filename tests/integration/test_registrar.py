"""The registrar on real Zenoh sessions: rated frames in, latched registrations out, commands,
persistence across a restart, and the ``fusionkit registration`` commands against it.

The registrar runs in-process (``fusionkit.mesh.service.serve``) with its own session; the test's
session is the seed. Its input is the simulated rig's frames rated with the shipped error model,
stamped with their true capture time (what the mesh clock gives within ~1 ms) and published in
the order they would arrive. The state file is always under the test's tmp dir.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import threading
import time
from functools import partial

import numpy as np
import orjson
import pytest

from fusionkit.errormodel.rating import load_default_model, rate_frame
from fusionkit.evaluation.registration import transform_error, true_sensor2main
from fusionkit.geometry import RigidTransform
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.bridge import aget, control_publisher, latched_subscriber
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import (
    ModelRef,
    RatedFrameMsg,
    RegistrationCommandMsg,
    RegistrationMsg,
    RegistrationStateMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.session import MeshSettings, close_session, open_session
from fusionkit.registration.store import load_state
from fusionkit.sim.rig import RigSimulator, default_rig
from fusionkit_services.registrar.service import SERVICE, RegistrarConfig
from fusionkit_services.registrar.service import main as registrar_main
from tests.integration.meshutil import (
    async_wait_until,
    loopback_pair,
    run_service,
    wait_subscribed,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]

KEYS = KeySpace()
SENSORS = [f"kinect-{i}" for i in range(4)]
RIG_SEED = 3
FEED_S = 20.0
INSTANCE = "t"
REG_ALL = f"{KEYS.prefix}/registration/**"


@dataclasses.dataclass(frozen=True)
class Feed:
    """Rated frames of the simulated rig, in arrival order: (sensor, payload, t_capture_ns)."""

    rig: object
    frames: list[tuple[str, bytes, int]]

    def first(self, seconds: float) -> list[tuple[str, bytes, int]]:
        t0 = self.frames[0][2]
        return [f for f in self.frames if f[2] - t0 < seconds * 1e9]


@pytest.fixture(scope="module")
def feed() -> Feed:
    rig = default_rig(seed=RIG_SEED)
    sim, model, tracker = RigSimulator(rig), load_default_model(), HeuristicsTracker()
    ref = ModelRef(model.info.name, model.info.version, model.info.sha256)
    frames = []
    for _ in range(int(FEED_S)):
        chunk = sim.step(1.0)
        arrivals = []
        for sc in chunk.sensors.values():
            for k, frame in enumerate(sc.body_frames()):
                stamped = dataclasses.replace(frame, t_capture_ns=int(sc.t_true_ns[k]))
                arrivals.append((int(sc.t_arrival_ns[k]), stamped))
        arrivals.sort(key=lambda a: a[0])
        for _, frame in arrivals:
            errors = rate_frame(tracker, model, frame)
            payload = RatedFrameMsg(frame=frame, errors_cm=errors, model=ref).encode()
            frames.append((frame.sensor_id, payload, frame.t_capture_ns))
    return Feed(rig, frames)


def _seed() -> tuple[str, MeshSettings, MeshSettings]:
    """(seed endpoint, the test's settings (the seed), the registrar's settings)."""
    pair = loopback_pair()
    return pair.seed, pair.a, pair.b


def _registrar(peer: MeshSettings, cfg: RegistrarConfig):
    """The registrar in this event loop (meshutil.run_service), stats every 0.5 s."""
    return run_service(
        SERVICE, peer, partial(registrar_main, cfg=cfg), instance=INSTANCE, stats_period_s=0.5
    )


async def _state(session, timeout_s: float = 1.0) -> RegistrationStateMsg | None:
    for r in await aget(session, KEYS.registrar_state(), timeout_s=timeout_s):
        if r.ok:
            return RegistrationStateMsg.decode(r.payload)
    return None


async def _ready(session) -> RegistrationStateMsg:
    return await async_wait_until(lambda: _state(session), 15, 0.05, what="the registrar")


async def _command(session, cmd: RegistrationCommandMsg | bytes):
    payload = cmd if isinstance(cmd, bytes) else cmd.encode()
    (reply,) = await aget(session, KEYS.registrar_command(), payload=payload, timeout_s=5)
    return reply


async def _ok(session, cmd: RegistrationCommandMsg) -> RegistrationStateMsg:
    reply = await _command(session, cmd)
    assert reply.ok, reply.error
    return RegistrationStateMsg.decode(reply.payload)


async def _registrations(session, selector: str) -> dict[str, RegistrationMsg]:
    out = {}
    for r in await aget(session, selector, timeout_s=2):
        assert r.ok, r.error
        m = RegistrationMsg.decode(r.payload)
        assert r.key == KEYS.registration(m.sensor_id)
        out[m.sensor_id] = m
    return out


async def _counters(session) -> dict[str, int]:
    """The registrar's counters; {} when its stats did not answer (a reply error, e.g. late on
    a loaded machine: the pollers below ask again)."""
    for r in await aget(session, KEYS.stats(SERVICE, INSTANCE), timeout_s=2):
        if r.ok:
            return ServiceStatsMsg.decode(r.payload).counters
        logging.getLogger(__name__).warning("stats query: %s", r.error)
    return {}


async def _publish(session, frames, *, burst: int = 120) -> None:
    """Put the frames in order, ``burst`` frames (1 s of 4 sensors) at a time, each burst once
    the registrar has taken the one before (paced by its progress, not by a fixed pause)."""
    pubs = {}
    for i, (sid, payload, _t) in enumerate(frames):
        pub = pubs.get(sid)
        if pub is None:
            pub = pubs[sid] = control_publisher(session, KEYS.sensor_rated(sid))
            await wait_subscribed(pub)
        pub.put(payload)
        if (i + 1) % burst == 0:
            await _taken(session, i + 1)
    for pub in pubs.values():
        pub.undeclare()


async def _taken(session, n: int, stall_s: float = 30.0) -> None:
    """Wait until the registrar has taken ``n`` frames; fails only after ``stall_s`` without a
    frame taken (however slow a loaded machine makes the whole)."""
    seen = {"frames_in": -1}

    async def taken():
        seen.update(await _counters(session))  # a missed answer keeps the last value
        return seen.get("frames_in", 0) >= n

    await async_wait_until(
        taken, stall_s, 0.02, what=f"{n} frames taken", progress=lambda: seen.get("frames_in")
    )


async def _fed(session, frames) -> None:
    """Publish and wait until the registrar has taken every frame."""
    await _publish(session, frames)
    await _taken(session, len(frames))


async def _latched(session, key_expr: str, n: int, timeout_s: float = 5.0):
    """What a late latched subscriber gets: the first message per key, until n keys."""
    sub = latched_subscriber(session, key_expr)
    got = {}
    try:
        async with asyncio.timeout(timeout_s):
            async for r in sub:
                got.setdefault(r.key, r.payload)
                if len(got) >= n:
                    break
    except TimeoutError:
        pass
    finally:
        sub.close()
    return got


def _cfg(tmp_path, **kw) -> RegistrarConfig:
    kw.setdefault("main_sensor", "kinect-0")
    kw.setdefault("state_file", str(tmp_path / "state" / "registration.json"))
    return RegistrarConfig(**kw)


def _same_transform(a: RigidTransform, b: RigidTransform, tol: float = 1e-5) -> None:
    np.testing.assert_allclose(a.rotation, b.rotation, atol=tol)
    np.testing.assert_allclose(a.translation, b.translation, atol=tol)


# -- from frames to registrations -------------------------------------------------------------


def test_rated_frames_register_every_sensor_near_the_truth_and_a_restart_keeps_it(feed, tmp_path):
    cfg = _cfg(tmp_path, solve_interval_s=0.2)

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                await _ready(session)
                loop = asyncio.get_running_loop()
                t0, fed = loop.time(), {}

                async def feed_all():
                    await _publish(session, feed.frames)
                    fed["s"] = loop.time() - t0
                    await _taken(session, len(feed.frames))  # the last burst too

                feeding = asyncio.ensure_future(feed_all())
                seen = {}

                async def all_registered():
                    seen.update(await _counters(session))
                    s = await _state(session)
                    ok = s and [r.status for r in s.sensors] == ["registered"] * 4
                    return s if ok else None

                # Fails only after 20 s in which the registrar neither took a frame nor solved.
                state = await async_wait_until(
                    all_registered,
                    20,
                    0.2,
                    what="4 registered",
                    progress=lambda: (seen.get("frames_in"), seen.get("solves")),
                )
                took = loop.time() - t0
                await feeding
                late = await _latched(session, KEYS.registration("*"), 4)
                every = await _registrations(session, REG_ALL)
                one = await _registrations(session, KEYS.registration("kinect-1"))
                counters = await _counters(session)
            # the same state file, no frames: registered at once
            async with _registrar(peer, cfg):
                restored = await _ready(session)
            return state, took, fed, late, every, one, counters, restored
        finally:
            await close_session(session)

    state, took, fed, late, every, one, counters, restored = asyncio.run(run())
    assert state.main_sensor == "kinect-0" and state.service == SERVICE
    by_id = {r.sensor_id: r for r in state.sensors}
    assert by_id["kinect-0"].source == "main" and by_id["kinect-0"].path == ("kinect-0",)
    for s in SENSORS[1:]:
        r = by_id[s]
        rot, trans = transform_error(r.transform, true_sensor2main(feed.rig, s, "kinect-0"))
        assert rot < 2.0 and trans < 5.0, f"{s}: {rot:.2f} deg, {trans:.2f} cm off the truth"
        assert r.source == "skeleton" and r.path[0] == s and r.path[-1] == "kinect-0"
        assert r.revision >= 1 and r.samples >= 1500 and r.rms_cm is not None
        assert not r.diversity.poor
    # Registered by the end of the feed or within a few solves after it (the bound follows the
    # machine's measured pace: feeding time, the longest solve).
    per_solve_s = cfg.solve_interval_s + counters["solve_ms_max"] / 1e3
    assert took <= fed["s"] + 5 * per_solve_s, (took, fed["s"], per_solve_s)
    # a late subscriber gets every sensor's registration at once
    assert sorted(late) == [KEYS.registration(s) for s in SENSORS]
    assert sorted(every) == SENSORS and list(one) == ["kinect-1"]
    assert counters["frames_in"] == len(feed.frames) and counters["dropped"] == 0
    assert counters["solves"] >= 3 and counters["saves"] >= 1
    # persisted, and restored by the next instance before any frame
    assert set(load_state(cfg.state_file)["sensors"]) == set(SENSORS)
    again = {r.sensor_id: r for r in restored.sensors}
    assert [again[s].status for s in SENSORS] == ["registered"] * 4
    for s in SENSORS[1:]:
        assert again[s].source == "restored"
        # the last published transform (the file may hold a later refinement)
        rot, trans = transform_error(again[s].transform, every[s].transform)
        assert rot < 0.5 and trans < 1.0, (s, rot, trans)


def test_every_sensor_is_listed_as_soon_as_it_is_heard(feed, tmp_path):
    cfg = _cfg(tmp_path, solve_interval_s=600)  # no solve: only the first publication

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                empty = await _ready(session)
                await _fed(session, feed.first(1.0))
                every = await _registrations(session, REG_ALL)
                late = await _latched(session, KEYS.registration("*"), 4)
                state = await _state(session)
            return empty, every, late, state
        finally:
            await close_session(session)

    empty, every, late, state = asyncio.run(run())
    # The configured main sensor is listed (registered: it is the world) before any frame.
    assert [r.sensor_id for r in empty.sensors] == ["kinect-0"]
    assert empty.main_sensor == "kinect-0" and empty.sensors[0].status == "registered"
    assert sorted(every) == SENSORS and sorted(late) == [KEYS.registration(s) for s in SENSORS]
    main = every["kinect-0"]
    assert (main.status, main.source, main.path) == ("registered", "main", ("kinect-0",))
    _same_transform(main.transform, RigidTransform.identity())
    for s in SENSORS[1:]:
        m = every[s]
        assert (m.status, m.transform, m.main_sensor) == ("unregistered", None, "kinect-0")
        assert RegistrationMsg.decode(late[KEYS.registration(s)]) == m
    assert [r.sensor_id for r in state.sensors] == SENSORS


def test_malformed_rated_frames_are_counted_and_dropped(feed, tmp_path):
    cfg = _cfg(tmp_path, solve_interval_s=600)
    good = feed.first(0.5)
    bad = [b"not json", b'{"type": "rated", "v": 1}', orjson.dumps({"type": "bodies", "v": 1})]

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                await _ready(session)
                pub = control_publisher(session, KEYS.sensor_rated("kinect-1"))
                await wait_subscribed(pub)
                for payload in bad:
                    pub.put(payload)
                pub.undeclare()
                await _fed(session, good)
                await async_wait_until(lambda: _decode_errors_at_least(session, len(bad)), 5, 0.05)
                return await _counters(session), await _state(session)
        finally:
            await close_session(session)

    counters, state = asyncio.run(run())
    assert counters["decode_errors"] == len(bad)
    assert counters["frames_in"] == len(good)
    assert counters["messages_in"] == len(good) + len(bad)
    assert len(state.sensors) == 4


async def _decode_errors_at_least(session, n: int) -> bool:
    return (await _counters(session)).get("decode_errors", 0) >= n


# -- commands ---------------------------------------------------------------------------------


def _transform(yaw_deg: float, t) -> RigidTransform:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    return RigidTransform(R, np.asarray(t, float), "x", "main")


def test_commands_set_reset_main_freeze_unfreeze(feed, tmp_path):
    cfg = _cfg(tmp_path, solve_interval_s=600)
    T1 = _transform(90, [3.0, 0.1, 3.0])

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        out = {}
        try:
            async with _registrar(peer, cfg):
                await _ready(session)
                await _fed(session, feed.first(0.5))
                watch = latched_subscriber(session, KEYS.registration("kinect-1"))
                out["set"] = await _ok(session, RegistrationCommandMsg("set", "kinect-1", T1))
                async with asyncio.timeout(5):
                    async for r in watch:
                        m = RegistrationMsg.decode(r.payload)
                        if m.status == "registered":
                            out["published"] = m
                            break
                watch.close()
                out["reset"] = await _ok(session, RegistrationCommandMsg("reset", "kinect-1"))
                await _ok(session, RegistrationCommandMsg("set", "kinect-1", T1))
                out["main"] = await _ok(session, RegistrationCommandMsg("main", "kinect-1"))
                out["freeze"] = await _ok(session, RegistrationCommandMsg("freeze"))
                out["unfreeze"] = await _ok(session, RegistrationCommandMsg("unfreeze"))
                out["reset_all"] = await _ok(session, RegistrationCommandMsg("reset"))
                out["unknown"] = await _command(session, RegistrationCommandMsg("main", "kinect-9"))
                out["no_transform"] = await _command(
                    session,
                    orjson.dumps(
                        {
                            "type": "registration_command",
                            "v": 1,
                            "command": "set",
                            "sensor": "kinect-1",
                            "transform": None,
                        }
                    ),
                )
                out["garbage"] = await _command(session, b"\x00garbage")
                out["empty"] = await _command(session, b"")
                out["main_is_set"] = await _command(
                    session, RegistrationCommandMsg("set", "kinect-1", T1)
                )
                out["after"] = await _state(session)
                out["counters"] = await _counters(session)
            return out
        finally:
            await close_session(session)

    out = asyncio.run(run())
    s1 = {r.sensor_id: r for r in out["set"].sensors}["kinect-1"]
    assert (s1.status, s1.source, s1.frozen) == ("registered", "manual", True)
    assert s1.path == ("kinect-1", "kinect-0")
    _same_transform(s1.transform, T1)
    assert out["published"].source == "manual" and out["published"].revision == s1.revision

    r1 = {r.sensor_id: r for r in out["reset"].sensors}["kinect-1"]
    assert (r1.status, r1.transform, r1.frozen) == ("unregistered", None, False)

    main = out["main"]
    assert main.main_sensor == "kinect-1"
    by_id = {r.sensor_id: r for r in main.sensors}
    assert all(r.main_sensor == "kinect-1" for r in main.sensors)
    assert by_id["kinect-1"].source == "main"
    _same_transform(by_id["kinect-1"].transform, RigidTransform.identity())
    _same_transform(by_id["kinect-0"].transform, T1.inverse())  # kinect-0 -> kinect-1

    assert out["freeze"].frozen and by_id["kinect-0"].status == "registered"
    assert {r.sensor_id: r for r in out["freeze"].sensors}["kinect-0"].frozen
    assert not out["unfreeze"].frozen
    assert not {r.sensor_id: r for r in out["unfreeze"].sensors}["kinect-0"].frozen
    assert [r.status for r in out["reset_all"].sensors if r.sensor_id != "kinect-1"] == [
        "unregistered"
    ] * 3

    errors = {k: out[k] for k in ("unknown", "no_transform", "garbage", "empty", "main_is_set")}
    assert not any(r.ok for r in errors.values())
    assert "kinect-9" in errors["unknown"].error and "unknown" in errors["unknown"].error
    assert "transform" in errors["no_transform"].error
    assert "MessageError" in errors["garbage"].error
    assert "RegistrationCommandMsg" in errors["empty"].error
    assert "main sensor" in errors["main_is_set"].error
    # the service kept running and answering
    assert out["after"] is not None and out["after"].main_sensor == "kinect-1"
    assert out["counters"]["commands"] == 7 and out["counters"]["errors"] >= 5


# -- persistence ------------------------------------------------------------------------------


def test_a_restarted_registrar_answers_its_registrations_at_once(feed, tmp_path):
    cfg = _cfg(tmp_path, solve_interval_s=600)
    T1, T2 = _transform(90, [3.0, 0.1, 3.0]), _transform(-90, [-3.0, 0.0, 3.0])

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                await _ready(session)
                await _fed(session, feed.first(0.5))
                await _ok(session, RegistrationCommandMsg("set", "kinect-1", T1))
                await _ok(session, RegistrationCommandMsg("set", "kinect-2", T2))
            async with _registrar(peer, cfg):
                state = await _ready(session)
                every = await _registrations(session, REG_ALL)
                late = await _latched(session, KEYS.registration("*"), 4)
                counters = await _counters(session)
            return state, every, late, counters
        finally:
            await close_session(session)

    state, every, late, counters = asyncio.run(run())
    assert counters.get("frames_in", 0) == 0
    assert sorted(every) == SENSORS and sorted(late) == [KEYS.registration(s) for s in SENSORS]
    for s, T in (("kinect-1", T1), ("kinect-2", T2)):
        m = every[s]
        assert (m.status, m.source, m.frozen) == ("registered", "manual", True), m
        _same_transform(m.transform, T)
    assert every["kinect-3"].status == "unregistered"
    assert every["kinect-0"].source == "main"
    assert state.main_sensor == "kinect-0"


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b'{"format": "fusionkit-registration", "version": 1, "sensors": {', "not valid JSON"),
        (b'{"format": "something else"}', "not a fusionkit-registration document"),
    ],
    ids=["corrupt", "foreign"],
)
def test_an_unusable_state_file_is_moved_aside_and_the_registrar_starts_empty(
    tmp_path, caplog, content, reason
):
    cfg = _cfg(tmp_path, solve_interval_s=600)
    path = tmp_path / "state" / "registration.json"
    path.parent.mkdir()
    path.write_bytes(content)

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                return await _ready(session)
        finally:
            await close_session(session)

    with caplog.at_level(logging.ERROR, logger=SERVICE):
        state = asyncio.run(run())
    assert [r.sensor_id for r in state.sensors] == ["kinect-0"]  # only the configured main
    (aside,) = path.parent.glob("registration.json.corrupt-*")
    assert aside.read_bytes() == content
    (record,) = [r for r in caplog.records if r.name == SERVICE and r.levelno >= logging.ERROR]
    message = record.getMessage()
    assert str(path) in message and reason in message and str(aside) in message
    assert list(load_state(path)["sensors"]) == ["kinect-0"]  # saved anew on the way out


def _saved(main: str, sensors: tuple[str, ...]) -> dict:
    """A state file's content: ``main`` and ``sensors`` unregistered (their entries as saved)."""
    entry = {
        "status": "unregistered",
        "transform": None,
        "source": "none",
        "path": [],
        "rms_cm": None,
        "samples": 0,
        "diversity": {"extent_m": [0.0, 0.0, 0.0], "floor_cells": 0, "poor": True},
        "frozen": False,
        "revision": 0,
        "t_updated_ns": None,
        "notes": [],
    }
    return {
        "format": "fusionkit-registration",
        "version": 1,
        "main_sensor": main,
        "user_mode": "single",
        "frozen": False,
        "sensors": {s: entry for s in sensors},
    }


def _restored(tmp_path, snap: dict, caplog):
    cfg = _cfg(tmp_path, solve_interval_s=600)  # --main-sensor kinect-0
    path = tmp_path / "state" / "registration.json"
    path.parent.mkdir()
    path.write_bytes(orjson.dumps(snap))

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                return await _ready(session)
        finally:
            await close_session(session)

    with caplog.at_level(logging.WARNING, logger=SERVICE):
        state = asyncio.run(run())
    said = [r.getMessage() for r in caplog.records if r.name == SERVICE and r.levelno >= 30]
    return state, path, said


def test_a_state_file_re_based_by_a_command_keeps_its_main_sensor_and_says_so(tmp_path, caplog):
    """`fusionkit registration main kinect-1` is more recent than `--main-sensor kinect-0`:
    the file (which knows kinect-0) is kept, and a warning names both and the way back."""
    snap = _saved("kinect-1", ("kinect-0", "kinect-1"))
    state, path, said = _restored(tmp_path, snap, caplog)
    assert state.main_sensor == "kinect-1"
    assert sorted(r.sensor_id for r in state.sensors) == ["kinect-0", "kinect-1"]
    assert not list(path.parent.glob("registration.json.*-*"))
    assert any("'kinect-1'" in m and "'kinect-0'" in m and "registration main" in m for m in said)


def test_another_rigs_state_file_is_moved_aside_not_preferred(tmp_path, caplog):
    """A file left by another rig (it does not know --main-sensor kinect-0) is neither used
    nor overwritten: it is moved aside, the reason logged, and registration starts empty."""
    snap = _saved("cam-a", ("cam-a", "cam-b"))
    state, path, said = _restored(tmp_path, snap, caplog)
    assert state.main_sensor == "kinect-0"
    assert [r.sensor_id for r in state.sensors] == ["kinect-0"]
    (aside,) = path.parent.glob("registration.json.other-main-*")
    assert orjson.loads(aside.read_bytes()) == snap
    assert any("'cam-a'" in m and "'kinect-0'" in m and str(aside) in m for m in said)


def test_a_restored_sensor_the_rig_does_not_have_is_said_and_a_new_one_too(
    feed, tmp_path, caplog, monkeypatch
):
    """State hygiene: a file naming kinect-0 and a kinect-7 the rig never sends is restored,
    and once the others have been heard for UNHEARD_WARN_S the registrar says kinect-7 is
    unheard (once), naming the file and the command; kinect-1, heard but not in the file, is
    said to be new to it."""
    from fusionkit_services.registrar import service as registrar_service

    monkeypatch.setattr(registrar_service, "UNHEARD_WARN_S", 1.0)
    monkeypatch.setattr(registrar_service, "UNHEARD_CHECK_S", 0.2)
    cfg = _cfg(tmp_path, solve_interval_s=600)
    path = tmp_path / "state" / "registration.json"
    path.parent.mkdir()
    path.write_bytes(orjson.dumps(_saved("kinect-0", ("kinect-0", "kinect-7"))))
    only_0_and_1 = [f for f in feed.first(2.0) if f[0] in ("kinect-0", "kinect-1")]

    async def run():
        _seed_ep, test, peer = _seed()
        session = await open_session(test)
        try:
            async with _registrar(peer, cfg):
                await _ready(session)
                await _fed(session, only_0_and_1)
                await async_wait_until(
                    lambda: any("kinect-7" in r.getMessage() for r in caplog.records
                                if r.levelno >= logging.WARNING),
                    60.0, 0.1, what="the unheard restored sensor said",
                )  # fmt: skip
                await asyncio.sleep(0.5)  # a few more checks: said once
                return await _counters(session)
        finally:
            await close_session(session)

    with caplog.at_level(logging.INFO, logger=SERVICE):
        counters = asyncio.run(run())
    said = [r.getMessage() for r in caplog.records if r.name == SERVICE]
    unheard = [m for m in said if "kinect-7" in m and "not been heard" in m]
    assert (
        len(unheard) == 1
        and str(path) in unheard[0]
        and "registration reset kinect-7" in unheard[0]
    )
    assert any("kinect-1 is not in the registration restored" in m for m in said)
    assert not any(m.startswith("sensor kinect-0, restored") for m in said)  # heard: no word
    assert counters.get("restored_unheard") == 1


# -- the command line -------------------------------------------------------------------------


class _Background:
    """A registrar (and a feeding session) on an event loop of their own, in a thread, so the
    CLI's own ``asyncio.run`` can run in the test's thread."""

    def __init__(self, cfg: RegistrarConfig, frames):
        self.seed, self._test, self._peer = _seed()
        self._cfg, self._frames = cfg, frames
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except BaseException as exc:  # reported in __exit__
            self._error = exc
            self._ready.set()

    async def _run(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        session = await open_session(self._test)
        try:
            async with _registrar(self._peer, self._cfg):
                await _ready(session)
                await _fed(session, self._frames)
                self._ready.set()
                await self._stop.wait()
        finally:
            await close_session(session)

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(60), "the background registrar did not start"
        if self._error is not None:
            raise self._error
        return self

    def __exit__(self, *_exc):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)
        assert not self._thread.is_alive()
        if self._error is not None:
            raise self._error


def test_cli_show_set_reset_and_refusals(feed, tmp_path, capsys):
    from fusionkit.cli import main as cli

    cfg = _cfg(tmp_path, solve_interval_s=600)
    matrix = tmp_path / "kinect-3.txt"
    matrix.write_text("0 0 -1 -3\n0 1 0 0\n1 0 0 3\n0 0 0 1\n")
    with _Background(cfg, feed.first(0.5)) as bg:
        at = ("--connect", bg.seed)
        assert cli(["registration", "show", *at]) == 0
        out = capsys.readouterr().out
        assert "main sensor kinect-0" in out
        rows = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.startswith("kinect-")}
        assert sorted(rows) == SENSORS
        assert rows["kinect-0"][1:3] == ["registered", "main"]
        assert rows["kinect-1"][1] == "unregistered"

        args = ["--translation", "3", "0.1", "3", "--ypr", "90", "-5", "2"]
        assert cli(["registration", "set", "kinect-1", *args, *at]) == 0
        out = capsys.readouterr().out
        row = next(line.split() for line in out.splitlines() if line.startswith("kinect-1"))
        assert row[1:4] == ["registered", "manual", "yes"]
        assert row[5:11] == ["90.0", "-5.0", "2.0", "3.000", "0.100", "3.000"]
        assert "set by hand" in out  # the core's note

        assert cli(["registration", "set", "kinect-3", "--matrix-file", str(matrix), *at]) == 0
        out = capsys.readouterr().out
        row = next(line.split() for line in out.splitlines() if line.startswith("kinect-3"))
        assert row[1:3] == ["registered", "manual"] and row[5] == "-90.0"

        assert cli(["registration", "show", "--json", *at]) == 0
        (line,) = capsys.readouterr().out.splitlines()
        doc = orjson.loads(line)
        assert doc["key"] == KEYS.registrar_state()
        assert doc["payload"]["type"] == "registration_state"
        k1 = next(s for s in doc["payload"]["sensors"] if s["sensor_id"] == "kinect-1")
        assert k1["frozen"] and k1["transform"]["translation"] == [3.0, 0.1, 3.0]

        assert cli(["registration", "reset", "kinect-1", *at]) == 0
        out = capsys.readouterr().out
        row = next(line.split() for line in out.splitlines() if line.startswith("kinect-1"))
        assert row[1] == "unregistered"

        assert cli(["registration", "freeze", *at]) == 0
        assert capsys.readouterr().out.splitlines()[0].endswith(", FROZEN")
        assert cli(["registration", "unfreeze", *at]) == 0
        assert "FROZEN" not in capsys.readouterr().out.splitlines()[0]

        assert cli(["registration", "main", "kinect-9", *at]) == 1
        err = capsys.readouterr().err
        assert "refused" in err and "kinect-9" in err
        assert cli(["registration", "set", "kinect-1", "--quat", "2", "0", "0", "0", *at]) == 2
        assert "--quat" in capsys.readouterr().err
        assert cli(["registration", "set", "kinect-1", "--ypr", "0", "0", "0", *at]) == 2
        assert "--translation" in capsys.readouterr().err
    # nobody answers any more
    assert cli(["registration", "show", "--connect", bg.seed, "--timeout", "0.5"]) == 1
    assert "no registrar answered" in capsys.readouterr().err


def test_cli_says_an_unanswered_command_may_have_been_applied_not_that_it_was_refused(capsys):
    """A registrar that answers after the CLI's timeout: Zenoh's own "Timeout" reply is not
    the registrar's refusal (issue 17: an applied unfreeze printed "refused: Timeout")."""
    import zenoh

    from fusionkit.cli import main as cli
    from fusionkit.mesh.session import zenoh_config

    pair = loopback_pair()
    session = zenoh.open(zenoh_config(pair.a))
    answered = threading.Event()

    def slow(query) -> None:  # Zenoh's thread: held past the querier's timeout
        time.sleep(2.0)
        query.reply(KEYS.registrar_command(), b"{}")
        answered.set()

    queryable = session.declare_queryable(KEYS.registrar_command(), slow)
    try:
        seed = pair.a.listen[0]
        assert cli(["registration", "unfreeze", "--connect", seed, "--timeout", "0.5"]) == 1
        err = capsys.readouterr().err
        assert "no answer within the timeout" in err and "may still have been applied" in err
        assert "refused" not in err
        assert answered.wait(30)
    finally:
        queryable.undeclare()
        session.close()
