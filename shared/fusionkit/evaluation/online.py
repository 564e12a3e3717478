"""``fusionkit eval --online``: the fuser through the live mesh, beside the same run offline.

The live run starts the embedded mesh (the services of ``fusionkit up``: mesh-clock,
kinect-capture with the simulated rig ``default_rig(4, 1, "natural", seed)``, error-predict,
registrar, fuser) as supervised child processes on a free loopback port, with a fresh state
directory (the registrar starts unregistered and registers live). The evaluator joins the
mesh as a loopback peer, watches the registrations until every sensor is ``registered``, then
scores every fused frame of the next ``duration_s`` seconds against the simulator's truth
(published on the truth key; only the evaluator reads it).

The offline counterpart is the same pipeline in one process on simulated time
(:func:`run_offline`): the events of the capture source kinect-capture runs (the same
stream, chunk by chunk: the simulator's noise depends on its chunking, so this is what gives
the same frames; ``record_session`` steps 1 s chunks, another realisation), each frame rated
as error-predict rates it, given to the registrar core (a solve every second) and to the
:class:`~fusionkit.fusion.fuser.Fuser` core, which places a sensor while it is
``registered`` and fuses at its rate from the start. Ticks whose fused time falls in the
live window ``[T_reg, T_reg + duration_s)`` simulated seconds are scored (``T_reg``: the
simulated second by which the live registrar had registered every sensor, rounded up).

Both are scored alike: the user nearest the truth, the truth interpolated at the fused time
and moved into the main sensor's frame with its true pose, per-joint errors -> ``summarise``.
The verdict (:data:`RULE`): the means agree when their difference is at most two standard
errors of the difference (each mean's standard error from 1 s blocks of per-frame mean
errors) plus :data:`REGISTRATION_ALLOWANCE_CM` for the live registration differing from the
offline one.

Live mesh time and simulated time differ by one shift (the capture source maps the rig's
epoch to its start time): the evaluator reads it from the main sensor's first body frames
(their ``seq`` gives the true capture time in the rig; their ``t_capture_ns`` is mesh time).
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
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusionkit.errormodel.onnx_model import ErrorModel
from fusionkit.evaluation.fusion import (
    Session,
    nearest_user,
    summarise,
    table1_joints,
    truth_at,
)
from fusionkit.evaluation.registration import transform_error, true_sensor2main
from fusionkit.fusion.fuser import Fuser
from fusionkit.fusion.settings import FuserSettings
from fusionkit.geometry import RigidTransform
from fusionkit.sim.rig import RigSpec, default_rig
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "REGISTRATION_ALLOWANCE_CM",
    "RULE",
    "LiveRun",
    "OnlineSpec",
    "evaluate_online",
    "format_online",
    "run_live",
    "run_offline",
    "verdict",
]

#: Added to the noise bound: the live registration is not the offline one (another solve
#: schedule, refined while the window runs), which moves the fused joints by a few mm.
REGISTRATION_ALLOWANCE_CM = 0.3
#: Block length (s) for the standard error of a mean of autocorrelated per-frame errors.
BLOCK_S = 1.0
RULE = (
    "agrees when |online.mean_cm - offline.mean_cm| <= 2 * sqrt(SE_online^2 + SE_offline^2) "
    f"+ {REGISTRATION_ALLOWANCE_CM} cm, where SE is the standard error of the mean of per-frame "
    f"mean errors (Table 1 joints) estimated from {BLOCK_S:g} s blocks: "
    "SD(block means) / sqrt(blocks)"
)

#: The default rig of ``fusionkit up`` (what kinect-capture simulates from its defaults).
SENSORS, PEOPLE, MOTION = 4, 1, "natural"
STAGES = {"starting": (0.0, 0.05), "registering": (0.05, 0.55), "measuring": (0.55, 0.8)}
OFFLINE_STAGE = (0.8, 1.0)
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
    seconds at which every sensor was registered; registration_s: that rounded up (the
    window's start); frames: (t_ns, seq, [user positions (25, 3)]) of every fused frame;
    truth_t_ns / truth_world: the truth key's frames (person 0, world frame);
    registrations: {"at_registered": ..., "final": ...}: sensor -> sensor2main of every
    registered sensor when all were registered and at the end; settings: the live fuser's.
    """

    shift_ns: int
    registered_s: float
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


# -- scoring (both runs) ------------------------------------------------------------------------


def _nearest_user_errors(users: list[np.ndarray], truth: np.ndarray) -> np.ndarray | None:
    """Per-joint errors (25,) cm of the user nearest the truth (as run_config picks it)."""
    return nearest_user(users, truth)[1] if users else None


def _block_se(t_ns: np.ndarray, E: np.ndarray, t0_ns: int) -> tuple[float, int]:
    """(standard error of the mean of per-frame mean errors from BLOCK_S blocks, blocks)."""
    with warnings.catch_warnings():  # a frame without any Table 1 joint: NaN, left out
        warnings.simplefilter("ignore", RuntimeWarning)
        per_frame = np.nanmean(E[:, table1_joints()], axis=1)
    ok = np.isfinite(per_frame)
    block = ((t_ns[ok] - t0_ns) // int(BLOCK_S * 1e9)).astype(np.int64)
    means = [per_frame[ok][block == b].mean() for b in np.unique(block)]
    if len(means) < 2:
        return float("nan"), len(means)
    return float(np.std(means, ddof=1) / math.sqrt(len(means))), len(means)


def _scored(t_ns: list[int], errs: list[np.ndarray], total: int, t0_ns: int) -> dict | None:
    E = np.array(errs, dtype=np.float64).reshape(-1, JOINT_COUNT)
    s = summarise(E, len(E) / max(total, 1))
    if s is None:
        return None
    s["se_cm"], s["blocks"] = _block_se(np.asarray(t_ns, dtype=np.int64), E, t0_ns)
    s["frames"], s["frames_scored"] = total, len(E)
    return s


def _registration_errors(
    rig: RigSpec, regs: dict[str, RigidTransform]
) -> dict[str, dict[str, float]]:
    main = rig.sensors[0].sensor_id
    out = {}
    for s, t in sorted(regs.items()):
        rot, trans = transform_error(t, true_sensor2main(rig, s, main))
        out[s] = {"rotation_error_deg": round(rot, 4), "translation_error_cm": round(trans, 3)}
    return out


def score_live(live: LiveRun, rig: RigSpec) -> dict | None:
    """The live fused frames of the window against the live truth (mesh time)."""
    world2main = rig.sensors[0].cam2world.inverse()
    a, b = live.window_ns
    tt = live.truth_t_ns
    truth = Session(rig, [], tt, live.truth_world)
    gap_ns = int(3e9 / rig.truth_hz)  # a lost truth frame or two is interpolated over
    t_ok, errs, total, seqs = [], [], 0, []
    for t, seq, users in live.frames:
        if not a <= t < b:
            continue
        total += 1
        seqs.append(seq)
        i = int(np.searchsorted(tt, t))
        if not 0 < i < len(tt) or tt[i] - tt[i - 1] > gap_ns:
            continue  # no truth around t: not scored (counted in frames, not frames_scored)
        e = _nearest_user_errors(users, truth_at(truth, np.array([t]), world2main)[0])
        if e is not None:
            t_ok.append(t)
            errs.append(e)
    s = _scored(t_ok, errs, total, a)
    if s is not None:
        seqs = sorted(seqs)
        s["frames_lost"] = int(seqs[-1] - seqs[0] + 1 - len(set(seqs))) if seqs else 0
    return s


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
        self.status_changes: list[str] = []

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
        }
        handle = {"frames": on_frame, "truth": on_truth, "bodies": on_bodies, "regs": on_reg}
        tasks = [
            asyncio.ensure_future(_consume(sub, cls.decode, handle[name]))
            for name, (sub, cls) in subs.items()
        ]
        lo, hi = STAGES["starting"]
        progress("starting", lo)
        await _until(
            lambda: len(watch.shifts) >= SHIFT_FRAMES and watch.frames,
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
        registered_s = (watch.registered_ns - shift) / 1e9
        reg_s = max(math.ceil(registered_s), 1)
        window = (shift + reg_s * 1_000_000_000, shift + int((reg_s + spec.duration_s) * 1e9))
        lo, hi = STAGES["measuring"]

        def measured() -> bool:
            t = watch.frames[-1][0]
            progress(
                "measuring",
                lo + (hi - lo) * min(max((t - window[0]) / (window[1] - window[0]), 0), 1),
            )
            return t >= window[1] and watch.truth_t and watch.truth_t[-1] >= window[1]

        await _until(
            measured,
            (window[1] - time.time_ns()) / 1e9 + 30.0,
            "the fused frames stopped before the window ended",
        )
        replies = await aget(session, keys.config("fuser"), timeout_s=2.0)
        settings = FuserSettings()
        for r in replies:
            if r.ok:
                settings = FuserSettings.from_dict(dict(FuserConfigMsg.decode(r.payload).settings))
        stats = {}
        for r in await aget(session, keys.stats("*", "*"), timeout_s=2.0):
            if r.ok:
                m = ServiceStatsMsg.decode(r.payload)
                stats[m.service] = dict(m.counters)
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
        registration_s=reg_s,
        window_ns=window,
        frames=sorted(watch.frames, key=lambda f: f[0]),
        truth_t_ns=np.asarray(watch.truth_t, dtype=np.int64)[order],
        truth_world=np.asarray(watch.truth_x, dtype=np.float64).reshape(-1, JOINT_COUNT, 3)[order],
        registrations={"at_registered": at_registered, "final": watch.transforms()},
        settings=settings,
        status_changes=watch.status_changes,
        stats=stats,
        seconds_to_start=seconds_to_start,
    )


@contextlib.contextmanager
def _environment(**values: str):
    """``os.environ`` (which the supervisor hands its children) with ``values`` set and every
    other ``FUSIONKIT_*`` variable removed, so nothing outside (a state file, a Zenoh config,
    endpoints, fuser settings) reaches the mesh started here."""
    old = dict(os.environ)
    for k in [k for k in os.environ if k.startswith("FUSIONKIT_")]:
        del os.environ[k]
    os.environ.update(values)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(old)


async def _live(spec: OnlineSpec, progress: Progress, log, state_dir: Path) -> LiveRun:
    from fusionkit.supervisor import Supervisor, embedded_default

    port = _free_port()
    procs = embedded_default(
        port=port, sensors=SENSORS, people=PEOPLE, motion=MOTION, seed=spec.seed
    )
    missing = {"mesh-clock", "kinect-capture", "error-predict", "registrar", "fuser"} - {
        p.name for p in procs
    }
    if missing:
        raise RuntimeError(f"eval --online: services not installed: {', '.join(sorted(missing))}")
    procs = [dataclasses.replace(p, args=(*p.args, "--prefix", spec.prefix)) for p in procs]
    sup = Supervisor(procs, out=log)
    started = asyncio.Event()
    env = {"FUSIONKIT_STATE_DIR": str(state_dir), "XDG_STATE_HOME": str(state_dir / "xdg")}
    with _environment(**env):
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


# -- the offline counterpart ------------------------------------------------------------------


def run_offline(
    rig: RigSpec,
    registration_s: int,
    duration_s: float,
    model: ErrorModel,
    settings: FuserSettings,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """The live mesh's pipeline in one process on simulated time, scored over the window
    ``[registration_s, registration_s + duration_s)`` simulated seconds (fused time).

    The events are those of the capture source kinect-capture runs (the same stream, chunk
    by chunk, so the same frames: the simulator's noise depends on its chunking), with the
    rig's epoch on the wall-time axis; each frame, stamped with its true capture time (what
    the mesh clock gives to about a millisecond), is rated as error-predict rates it and goes
    to the registrar core (a solve every ``solve_interval_s``, as the registrar service) and
    to the Fuser core, which gets every sensor's registration while it is ``registered`` (as
    the fuser service) and fuses at its rate from the start, ``delay_s`` behind the arrivals.
    """
    from fusionkit.capture.base import CapturedTruth
    from fusionkit.capture.sim import SimulatedRigSource
    from fusionkit.errormodel.rating import rate_frame
    from fusionkit.frames import body_arrays
    from fusionkit.heuristics import HeuristicsTracker
    from fusionkit.registration.registrar import Registrar, RegistrarSettings

    main = rig.sensors[0].sensor_id
    clocks = {x.sensor_id: x.clock for x in rig.sensors}
    epoch = rig.epoch_ns
    a = epoch + registration_s * 1_000_000_000
    b = epoch + int((registration_s + duration_s) * 1e9)
    period = int(1e9 / settings.rate_hz)
    delay = int(settings.delay_s * 1e9)
    source = SimulatedRigSource(rig, start_wall_ns=epoch)  # wall time = simulated time
    tracker = HeuristicsTracker()
    reg_settings = RegistrarSettings(main_sensor=main)
    registrar = Registrar(reg_settings)
    fuser = Fuser(settings)
    placed: dict[str, RigidTransform | None] = {}
    tt, tx, fused_t, fused_users = [], [], [], []
    registered_ns: int | None = None
    t0: int | None = None
    f = epoch + period  # the next fused time
    shown = epoch  # the progress shown

    def place() -> None:
        for s in registrar.sensors:
            r = registrar.registration(s)
            t = r.transform if r.status == "registered" else None
            if s not in placed or placed[s] is not t:
                fuser.set_registration(s, t)
                placed[s] = t

    for ev in source.events():
        while f + delay < ev.due_ns and f < b:  # the ticks before this event arrives
            fused = fuser.fuse(int(f))
            if f >= a:
                fused_t.append(f)
                fused_users.append([u.positions for u in fused.users])
            f += period
        if f >= b:
            break
        if isinstance(ev, CapturedTruth):
            ids = [int(i) for i in ev.frame.person_ids]
            if 0 in ids:
                tt.append(ev.frame.t_ns)
                tx.append(ev.frame.positions[ids.index(0)])
            continue
        t_cap = clocks[ev.frame.sensor_id].true_ns(ev.frame.t_capture_ns)
        frame = dataclasses.replace(ev.frame, t_capture_ns=t_cap)
        errors = rate_frame(tracker, model, frame)
        t0 = t_cap if t0 is None else t0
        n_known = len(registrar.sensors)
        registrar.add_body_frame(frame, errors, t_cap)
        fuser.add_frame(frame.sensor_id, t_cap, *body_arrays(frame), errors)
        if registrar.due(t_cap) and t_cap - t0 >= reg_settings.solve_interval_s * 1e9:
            registrar.solve(t_cap)
            place()
            if registered_ns is None and all(placed.get(s) is not None for s in clocks):
                registered_ns = t_cap
        elif len(registrar.sensors) != n_known:
            place()
        if progress is not None and ev.due_ns - shown >= 1_000_000_000:  # every simulated s
            shown = ev.due_ns
            progress(min(max((shown - epoch) / (b - epoch), 0.0), 1.0))
    source.close()
    world2main = rig.sensors[0].cam2world.inverse()
    truth = truth_at(
        Session(rig, [], np.asarray(tt, dtype=np.int64), np.asarray(tx, dtype=np.float64)),
        np.asarray(fused_t, dtype=np.int64),
        world2main,
    )
    t_ok, errs = [], []
    for t, users, X in zip(fused_t, fused_users, truth, strict=True):
        e = _nearest_user_errors(users, X)
        if e is not None:
            t_ok.append(t)
            errs.append(e)
    out = _scored(t_ok, errs, len(fused_t), a) or {}
    out["registration"] = _registration_errors(
        rig, {s: t for s, t in placed.items() if t is not None}
    )
    out["seconds_to_registered"] = (
        None if registered_ns is None else round((registered_ns - epoch) / 1e9, 3)
    )
    return out


# -- the whole evaluation ---------------------------------------------------------------------


def verdict(online: dict | None, offline: dict | None) -> dict:
    """The comparison of the two means by :data:`RULE`."""
    on = (online or {}).get("mean_cm", float("nan"))
    off = (offline or {}).get("mean_cm", float("nan"))
    se = math.hypot(
        (online or {}).get("se_cm", float("nan")), (offline or {}).get("se_cm", float("nan"))
    )
    tol = 2 * se + REGISTRATION_ALLOWANCE_CM
    diff = on - off
    ok = all(math.isfinite(x) for x in (on, off, tol)) and abs(diff) <= tol
    return {
        "difference_cm": diff,
        "abs_difference_cm": abs(diff),
        "relative_difference": diff / off if off else float("nan"),
        "se_difference_cm": se,
        "tolerance_cm": tol,
        "agrees": bool(ok),
        "rule": RULE,
    }


def evaluate_online(
    spec: OnlineSpec,
    model: ErrorModel,
    progress: Progress | None = None,
    log_path: Path | None = None,
) -> dict:
    """The live run and its offline counterpart; the report (see the module docstring)."""
    t0 = time.monotonic()
    progress = progress or (lambda _s, _f: None)
    rig = spec.rig()
    live = run_live(spec, progress, log_path)
    online = score_live(live, rig)
    if online is not None:
        online["registration"] = _registration_errors(rig, live.registrations["final"])
        online["registration_when_registered"] = _registration_errors(
            rig, live.registrations["at_registered"]
        )
    lo, hi = OFFLINE_STAGE
    offline = run_offline(
        rig,
        live.registration_s,
        spec.duration_s,
        model,
        live.settings,
        lambda f: progress("offline", lo + (hi - lo) * f),
    )
    progress("offline", hi)
    report = {
        "spec": dataclasses.asdict(spec),
        "rig": {"sensors": SENSORS, "people": PEOPLE, "motion": MOTION, "seed": spec.seed},
        "settings": live.settings.to_dict(),
        "seconds_to_registered": round(live.registered_s, 3),
        "window_s": [live.registration_s, live.registration_s + spec.duration_s],
        "online": online,
        "offline": offline or None,
        **verdict(online, offline),
        "mesh": {
            "seconds_to_first_fused_frame": round(live.seconds_to_start, 2),
            "restarts": live.restarts,
            "status_changes": live.status_changes,
            "counters": live.stats,
        },
        "seconds": round(time.monotonic() - t0, 1),
    }
    return report


def _f(x, fmt: str = ".2f") -> str:
    return "–" if x is None or not math.isfinite(x) else format(x, fmt)


def format_online(report: dict) -> str:
    """A short Markdown table of the report."""
    on, off = report["online"] or {}, report["offline"] or {}
    rows = [
        ("mean error (cm)", _f(on.get("mean_cm")), _f(off.get("mean_cm"))),
        ("SD (cm)", _f(on.get("sd_cm")), _f(off.get("sd_cm"))),
        (
            "SE of the mean, 1 s blocks (cm)",
            _f(on.get("se_cm"), ".3f"),
            _f(off.get("se_cm"), ".3f"),
        ),
        (
            "frames scored / in the window",
            f"{on.get('frames_scored', 0)} / {on.get('frames', 0)}",
            f"{off.get('frames_scored', 0)} / {off.get('frames', 0)}",
        ),
        (
            "seconds to registered",
            _f(report["seconds_to_registered"], ".1f"),
            _f(off.get("seconds_to_registered"), ".1f"),
        ),
    ]
    lines = [
        f"## fusionkit eval --online (seed {report['spec']['seed']}, window "
        f"{report['window_s'][0]:g}-{report['window_s'][1]:g} simulated s)",
        "",
        "| | online (live mesh) | offline (cores) |",
        "| --- | ---: | ---: |",
        *(f"| {a} | {b} | {c} |" for a, b, c in rows),
        "",
        f"Difference {_f(report['difference_cm'], '+.2f')} cm "
        f"({_f(100 * report['relative_difference'], '+.1f')} %), tolerance "
        f"{_f(report['tolerance_cm'])} cm: **{'agrees' if report['agrees'] else 'DISAGREES'}**.",
        "",
        f"Rule: {report['rule']}.",
    ]
    return "\n".join(lines)
