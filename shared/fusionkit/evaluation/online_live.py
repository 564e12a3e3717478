"""``fusionkit eval --online``, the live half: start the embedded mesh of ``fusionkit up``
under the supervisor (a fresh state directory, a free loopback port, an environment of its
own), join it as a loopback peer, watch the registrations until every sensor is
``registered``, then record every fused frame and the truth of the next ``duration_s`` seconds
(:func:`run_live` -> :class:`LiveRun`). The scoring and the offline counterpart:
:mod:`fusionkit.evaluation.online`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import os
import socket
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusionkit.evaluation.online_scoring import BLOCK_S
from fusionkit.fusion.settings import FuserSettings
from fusionkit.geometry import RigidTransform
from fusionkit.sim.rig import RigSpec, default_rig
from fusionkit.skeleton import JOINT_COUNT

__all__ = ["LiveRun", "OnlineSpec", "run_live"]

#: The default rig of ``fusionkit up`` (what kinect-capture simulates from its defaults).
SENSORS, PEOPLE, MOTION = 4, 1, "natural"
STAGES = {"starting": (0.0, 0.05), "registering": (0.05, 0.55), "measuring": (0.55, 0.8)}
#: How long (s) the window waits, once all are registered, for a fused frame of every sensor.
PLACED_TIMEOUT_S = 10.0
SHIFT_FRAMES = 30  # body frames of the main sensor to read the mesh <-> simulation shift from

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class OnlineSpec:
    """duration_s: seconds scored after every sensor is registered; seed: the rig's seed
    (``fusionkit up --seed``); start_timeout_s / register_timeout_s: how long the mesh may
    take to start publishing fused frames / to register every sensor; prefix: the key
    prefix of the mesh started."""

    duration_s: float = 30.0
    seed: int = 0
    start_timeout_s: float = 60.0
    register_timeout_s: float = 120.0
    prefix: str = "fusionkit"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s >= 2 * BLOCK_S):
            raise ValueError(f"duration: at least {2 * BLOCK_S:g} s, got {self.duration_s}")

    def rig(self) -> RigSpec:
        """The rig kinect-capture simulates with ``--sensors 4 --people 1 --motion natural
        --seed N`` (services/kinect_capture: ``default_rig(sensors, people, motion, seed)``)."""
        return default_rig(SENSORS, PEOPLE, MOTION, self.seed)


@dataclass
class LiveRun:
    """What the evaluator saw of the live mesh (mesh ns unless said otherwise).

    shift_ns: mesh time of the rig's epoch (simulated second 0); registered_s: simulated
    seconds at which every sensor was registered; fused_by_all_s: the fused time (simulated s)
    of the first fused frame to which every sensor contributed after that (None: none within
    :data:`PLACED_TIMEOUT_S`): the registrations reached the fuser; registration_s: the later
    of the two rounded up (the window's start); frames: (t_ns, seq, [user positions (25, 3)])
    of every fused frame;
    truth_t_ns / truth_world: the truth key's frames (person 0, world frame);
    registrations: {"at_registered": ..., "final": ...}: sensor -> sensor2main of every
    registered sensor when all were registered and at the end; settings: the live fuser's.
    """

    shift_ns: int
    registered_s: float
    fused_by_all_s: float | None
    registration_s: int
    window_ns: tuple[int, int]
    frames: list[tuple[int, int, list[np.ndarray]]]
    truth_t_ns: np.ndarray
    truth_world: np.ndarray
    registrations: dict[str, dict[str, RigidTransform]]
    settings: FuserSettings
    status_changes: list[str] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)
    stats: dict[str, dict[str, int]] = field(default_factory=dict)
    seconds_to_start: float = float("nan")
    #: every service's counters when the window began and ended on the mesh clock (``stats``:
    #: those when the evaluator had read the whole window)
    stats_at_window: dict[str, dict[str, int]] = field(default_factory=dict)
    stats_window_end: dict[str, dict[str, int]] = field(default_factory=dict)


# -- the live run ----------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _true_capture_rel_ns(rig: RigSpec, sensor: str, seq: int) -> int:
    """True capture time of ``sensor``'s frame ``seq``, ns after the rig's epoch (the rig's
    frame schedule, :meth:`fusionkit.sim.rig.RigSimulator._frame_true_ns`)."""
    s = next(x for x in rig.sensors if x.sensor_id == sensor)
    period_ns = 1e9 / s.fps / (1 + s.clock.drift_ppm * 1e-6)
    return int(round(s.phase_s * 1e9 + seq * period_ns))


#: The services whose counters tell whether the live mesh kept real time (online_scoring).
REAL_TIME_SERVICES = ("kinect-capture", "fuser")


class _Watch:
    """The evaluator's view of the mesh: fed by subscriber tasks, read by the phases."""

    def __init__(self, rig: RigSpec):
        self.rig = rig
        self.sensors = [s.sensor_id for s in rig.sensors]
        self.frames: list[tuple[int, int, list[np.ndarray]]] = []
        self.truth_t: list[int] = []
        self.truth_x: list[np.ndarray] = []
        self.shifts: list[int] = []
        self.regs: dict = {}  # sensor -> the latest RegistrationMsg
        self.registered_ns: int | None = None
        #: fused time of the first frame after registered_ns with every sensor in it
        self.fused_by_all_ns: int | None = None
        self.status_changes: list[str] = []
        #: (mesh ns of the snapshot, service, counters) of every stats message the services put
        self.stats: list[tuple[int, str, dict[str, int]]] = []

    def counters_around(self, t0_ns: int, t1_ns: int) -> tuple[dict, dict]:
        """Every service's counters from its last stats snapshot at or before ``t0_ns`` and its
        first at or after ``t1_ns`` (stamped by the service on the mesh clock, so what the
        evaluator read late still counts at its time); a service missing either is left out."""
        before: dict[str, tuple[int, dict[str, int]]] = {}
        after: dict[str, tuple[int, dict[str, int]]] = {}
        for t, service, counters in self.stats:
            if t <= t0_ns and (service not in before or t > before[service][0]):
                before[service] = (t, counters)
            if t >= t1_ns and (service not in after or t < after[service][0]):
                after[service] = (t, counters)
        both = before.keys() & after.keys()
        return {k: before[k][1] for k in both}, {k: after[k][1] for k in both}

    def counters_complete(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether :meth:`counters_around` has both snapshots of every service in
        :data:`REAL_TIME_SERVICES`."""
        before, _after = self.counters_around(t0_ns, t1_ns)
        return all(s in before for s in REAL_TIME_SERVICES)

    def registered(self) -> list[str]:
        return [s for s in self.sensors if s in self.regs and self.regs[s].status == "registered"]

    def transforms(self) -> dict[str, RigidTransform]:
        return {
            s: m.transform
            for s, m in self.regs.items()
            if m.status == "registered" and m.transform is not None
        }


async def _consume(sub, decode, handle) -> None:
    from fusionkit.mesh.messages import MessageError

    async for r in sub:
        try:
            msg = decode(r.payload)
        except MessageError:
            continue  # the services validate what they publish; a bad one is not scored
        handle(msg, r)


def _handlers(watch: _Watch, main: str):
    def frame(msg, _r) -> None:
        watch.frames.append((msg.t_ns, msg.seq, [u.positions for u in msg.users]))
        reg = watch.registered_ns
        late = watch.fused_by_all_ns is None and reg is not None and msg.t_ns >= reg
        if late and set(watch.sensors) <= set(msg.sensors):
            watch.fused_by_all_ns = msg.t_ns

    def truth(msg, _r) -> None:
        f = msg.frame
        ids = [int(i) for i in f.person_ids]
        if 0 in ids:
            watch.truth_t.append(int(f.t_ns))
            watch.truth_x.append(np.asarray(f.positions[ids.index(0)], dtype=np.float64))

    def bodies(msg, _r) -> None:
        f = msg.frame
        if f.sensor_id == main and len(watch.shifts) < SHIFT_FRAMES:
            watch.shifts.append(f.t_capture_ns - _true_capture_rel_ns(watch.rig, main, f.seq))

    def registration(msg, r) -> None:
        old = watch.regs.get(msg.sensor_id)
        watch.regs[msg.sensor_id] = msg
        if watch.registered_ns is None:
            if len(watch.registered()) == len(watch.sensors):
                watch.registered_ns = msg.t_updated_ns or r.t_received_ns
        elif old is not None and old.status != msg.status:
            watch.status_changes.append(f"{msg.sensor_id}: {old.status} -> {msg.status}")

    return frame, truth, bodies, registration


async def _until(done: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``done()`` (5 times a second: it also draws the progress) until true."""
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() >= deadline:
            raise TimeoutError(what)
        await asyncio.sleep(0.2)


async def _measure(spec: OnlineSpec, port: int, progress: Progress) -> LiveRun:
    from fusionkit.mesh.bridge import AsyncSubscriber, aget
    from fusionkit.mesh.keys import KeySpace
    from fusionkit.mesh.messages import (
        BodyFrameMsg,
        FusedFrameMsg,
        FuserConfigMsg,
        RegistrationMsg,
        ServiceStatsMsg,
        TruthFrameMsg,
    )
    from fusionkit.mesh.session import MeshSettings, close_session, open_session

    rig = spec.rig()
    main = rig.sensors[0].sensor_id
    keys = KeySpace(spec.prefix)
    t_start = time.monotonic()
    session = await open_session(
        MeshSettings(
            listen=("tcp/127.0.0.1:0",),
            connect=(f"tcp/127.0.0.1:{port}",),
            multicast=False,
            prefix=spec.prefix,
        )
    )
    watch = _Watch(rig)
    on_frame, on_truth, on_bodies, on_reg = _handlers(watch, main)
    subs: dict = {}
    tasks: list[asyncio.Future] = []
    try:
        subs = {
            "frames": (AsyncSubscriber(session, keys.fused_frame(), maxlen=4096), FusedFrameMsg),
            "truth": (AsyncSubscriber(session, keys.truth_world(), maxlen=8192), TruthFrameMsg),
            "bodies": (
                AsyncSubscriber(session, keys.sensor_bodies(main), maxlen=256),
                BodyFrameMsg,
            ),
            "regs": (
                AsyncSubscriber(session, keys.registration("*"), maxlen=256, latched=True),
                RegistrationMsg,
            ),
            "stats": (AsyncSubscriber(session, keys.stats("*", "*"), maxlen=4096), ServiceStatsMsg),
        }

        def on_stats(msg, _r) -> None:
            watch.stats.append((msg.t_ns, msg.service, dict(msg.counters)))

        handle = {
            "frames": on_frame,
            "truth": on_truth,
            "bodies": on_bodies,
            "regs": on_reg,
            "stats": on_stats,
        }
        tasks = [
            asyncio.ensure_future(_consume(sub, cls.decode, handle[name]))
            for name, (sub, cls) in subs.items()
        ]
        lo, hi = STAGES["starting"]
        progress("starting", lo)
        await _until(
            lambda: len(watch.shifts) >= SHIFT_FRAMES and bool(watch.frames),
            spec.start_timeout_s,
            f"the mesh published no fused frames within {spec.start_timeout_s:g} s",
        )
        subs["bodies"][0].close()  # the shift is known; the body frames are not needed
        shift = int(np.median(watch.shifts))
        seconds_to_start = time.monotonic() - t_start
        lo, hi = STAGES["registering"]

        def all_registered() -> bool:
            progress("registering", lo + (hi - lo) * len(watch.registered()) / len(rig.sensors))
            return watch.registered_ns is not None

        try:
            await _until(all_registered, spec.register_timeout_s, "")
        except TimeoutError:
            states = {s: (m.status if (m := watch.regs.get(s)) else "?") for s in watch.sensors}
            raise TimeoutError(
                f"not every sensor registered within {spec.register_timeout_s:g} s: {states}"
            ) from None
        at_registered = watch.transforms()
        assert watch.registered_ns is not None  # all_registered() returned true
        registered_s = (watch.registered_ns - shift) / 1e9
        # the window opens once the fuser fuses every sensor too: a registration can reach
        # it seconds after the registrar published it (measured: 1.5 s per sensor at load 4),
        # and a window begun before would score a fuser missing sensors the offline one has
        with contextlib.suppress(TimeoutError):
            await _until(lambda: watch.fused_by_all_ns is not None, PLACED_TIMEOUT_S, "")
        fused_all = watch.fused_by_all_ns
        fused_by_all_s = None if fused_all is None else (fused_all - shift) / 1e9
        reg_s = max(math.ceil(max(registered_s, fused_by_all_s or 0.0)), 1)
        window = (shift + reg_s * 1_000_000_000, shift + int((reg_s + spec.duration_s) * 1e9))
        lo, hi = STAGES["measuring"]

        def measured() -> bool:
            t = watch.frames[-1][0]
            progress(
                "measuring",
                lo + (hi - lo) * min(max((t - window[0]) / (window[1] - window[0]), 0), 1),
            )
            return t >= window[1] and bool(watch.truth_t) and watch.truth_t[-1] >= window[1]

        async def counters() -> dict[str, dict[str, int]]:
            out = {}
            for r in await aget(session, keys.stats("*", "*"), timeout_s=2.0):
                if r.ok:
                    m = ServiceStatsMsg.decode(r.payload)
                    out[m.service] = dict(m.counters)
            return out

        await _until(
            measured,
            (window[1] - time.time_ns()) / 1e9 + 30.0,
            "the fused frames stopped before the window ended",
        )
        # the services' counters around the window, from their own time-stamped stats (on a
        # busy machine this evaluator reads its buffered messages late); wait for the first
        # snapshot after the window (services put one every few seconds)
        with contextlib.suppress(TimeoutError):  # a missing one reads as not kept (no ticks)
            await _until(
                lambda: watch.counters_complete(*window),
                30.0,
                "the services put no stats after the window",
            )
        stats_at_window, stats_window_end = watch.counters_around(*window)
        replies = await aget(session, keys.config("fuser"), timeout_s=2.0)
        settings = FuserSettings()
        for r in replies:
            if r.ok:
                settings = FuserSettings.from_dict(dict(FuserConfigMsg.decode(r.payload).settings))
        stats = await counters()
    finally:
        for sub, _ in subs.values():
            sub.close()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await close_session(session)
    order = np.argsort(watch.truth_t, kind="stable")
    return LiveRun(
        shift_ns=shift,
        registered_s=registered_s,
        fused_by_all_s=fused_by_all_s,
        registration_s=reg_s,
        window_ns=window,
        frames=sorted(watch.frames, key=lambda f: f[0]),
        truth_t_ns=np.asarray(watch.truth_t, dtype=np.int64)[order],
        truth_world=np.asarray(watch.truth_x, dtype=np.float64).reshape(-1, JOINT_COUNT, 3)[order],
        registrations={"at_registered": at_registered, "final": watch.transforms()},
        settings=settings,
        status_changes=watch.status_changes,
        stats=stats,
        stats_at_window=stats_at_window,
        stats_window_end=stats_window_end,
        seconds_to_start=seconds_to_start,
    )


def mesh_environment(base: Mapping[str, str], **values: str) -> dict[str, str]:
    """The environment of the mesh started here: ``base`` (this process's) without any
    ``FUSIONKIT_*`` variable, so nothing outside (a state file, a Zenoh config, endpoints,
    fuser settings) reaches it, and with ``values`` set."""
    env = {k: v for k, v in base.items() if not k.startswith("FUSIONKIT_")}
    env.update(values)
    return env


async def _live(spec: OnlineSpec, progress: Progress, log, state_dir: Path) -> LiveRun:
    from fusionkit.supervisor import Supervisor, embedded_default

    port = _free_port()
    # the skeleton pipeline only: the exporter (fixed default ports, which a `fusionkit up` or
    # another evaluation on this machine may hold) and marker-extract do not take part
    pipeline = ("mesh-clock", "kinect-capture", "error-predict", "registrar", "fuser")
    procs = embedded_default(
        port=port, sensors=SENSORS, people=PEOPLE, motion=MOTION, seed=spec.seed, only=pipeline
    )
    missing = set(pipeline) - {p.name for p in procs}
    if missing:
        raise RuntimeError(f"eval --online: services not installed: {', '.join(sorted(missing))}")
    procs = [dataclasses.replace(p, args=(*p.args, "--prefix", spec.prefix)) for p in procs]
    state = {"FUSIONKIT_STATE_DIR": str(state_dir), "XDG_STATE_HOME": str(state_dir / "xdg")}
    sup = Supervisor(procs, out=log, env=mesh_environment(os.environ, **state))
    started = asyncio.Event()
    running = asyncio.ensure_future(sup.run(started))
    waiting = asyncio.ensure_future(started.wait())
    measuring = None
    try:
        await asyncio.wait({running, waiting}, return_when=asyncio.FIRST_COMPLETED)
        if not running.done():
            measuring = asyncio.ensure_future(_measure(spec, port, progress))
            await asyncio.wait({running, measuring}, return_when=asyncio.FIRST_COMPLETED)
        if measuring is None or not measuring.done():
            # the supervisor stops only on SIGINT / SIGTERM (its handlers): an interrupt
            raise _Interrupted
        live = measuring.result()
        live.restarts = {k: v for k, v in sup.restarts.items() if v}
        return live
    finally:
        for task in (waiting, measuring):
            if task is not None and not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        if not running.done():
            sup.stop()  # SIGINT to every child; a Ctrl-C now kills them (Supervisor)
        await asyncio.gather(running, return_exceptions=True)


class _Interrupted(Exception):
    """The mesh's supervisor was stopped by a signal before the measurement ended."""


def run_live(spec: OnlineSpec, progress: Progress | None = None, log_path: Path | None = None):
    """Start the mesh, measure, stop every child (also on errors and Ctrl-C); the LiveRun.

    The services' output goes to ``log_path`` (default: a file in the temporary state dir);
    an error quotes its last lines. Ctrl-C (or SIGTERM) stops the mesh and raises
    KeyboardInterrupt.
    """
    progress = progress or (lambda _s, _f: None)
    with tempfile.TemporaryDirectory(prefix="fusionkit-eval-online-") as tmp:
        path = Path(log_path) if log_path else Path(tmp) / "mesh.log"
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as log:
            try:
                return asyncio.run(_live(spec, progress, log, Path(tmp) / "state"))
            except _Interrupted:
                raise KeyboardInterrupt from None
            except TimeoutError as exc:
                log.flush()
                tail = path.read_text(errors="replace").splitlines()[-25:]
                raise RuntimeError(
                    f"eval --online: {exc}; the mesh's last lines:\n" + "\n".join(tail)
                ) from None
