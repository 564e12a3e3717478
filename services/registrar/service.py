"""The registrar coroutine: rated frames -> the registration core -> latched registrations
(see the package doc)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import TypeVar

import zenoh

from fusionkit.atomic import free_name, remove_leftovers
from fusionkit.mesh.bridge import AsyncSubscriber, LatchedPublisher, QueryRequest, put_blocking
from fusionkit.mesh.config import bind_config, config_group, state_dir
from fusionkit.mesh.heap import heap_trimmer
from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import (
    MAX_NOTES,
    USER_MODES,
    Diversity,
    MessageError,
    RatedFrameMsg,
    RegistrationCommandMsg,
    RegistrationMsg,
    RegistrationStateMsg,
)
from fusionkit.mesh.service import ServiceContext
from fusionkit.registration.registrar import (
    Registrar,
    RegistrarSettings,
    SensorRegistration,
)
from fusionkit.registration.store import StateFileError, load_state, save_state
from fusionkit_services.registrar.markers import (
    MARKER_BUFFER,
    REGISTRATION_METHODS,
    consume_markers,
    parse_methods,
    takes,
)

T = TypeVar("T")

SERVICE = "registrar"
STATE_FILE_NAME = "registration.json"
#: The subscriber's buffer: 4 s of 4 sensors at 30 fps. The solve runs in its worker thread, so
#: the loop keeps taking frames during it; a registrar that cannot keep up (a machine too
#: loaded) drops the oldest, counted in ``dropped``, rather than queue up to a minute of them:
#: 4096 took tens of MB of payloads and put the registrations 33 s behind their frames in the
#: 30-minute soak with 3 people (issue 17).
FRAME_BUFFER = 512
#: A sensor restored from the state file but unheard this long while others are heard is
#: said (s): another rig's registration, a camera unplugged, a sensor renamed.
UNHEARD_WARN_S = 30.0
#: How often the restored sensors are checked (s).
UNHEARD_CHECK_S = 5.0


def default_state_file(env: Mapping[str, str] | None = None) -> Path:
    """Where the registration is kept when ``--state-file`` is not given:
    ``registration.json`` in the state directory (:func:`fusionkit.mesh.config.state_dir`:
    ``$FUSIONKIT_STATE_DIR``, else ``$XDG_STATE_HOME/fusionkit``, else
    ``~/.local/state/fusionkit``).
    """
    return state_dir(os.environ if env is None else env) / STATE_FILE_NAME


class DaemonWorker:
    """One daemon thread that runs computations one after another, each as a future of the
    loop that submits it (the registrar's solves).

    Not an executor: a pool's worker threads are joined when the process exits, so a stop
    during a long solve (seconds on a loaded machine) waited for it, past the supervisor's
    grace; a daemon thread is not. A solve still running at the stop is simply abandoned (its
    result would be discarded anyway); the state saved is the one applied on the loop. One
    thread for every solve, not a thread per solve: glibc gives threads malloc arenas of their
    own, and a new thread each second left the freed snapshot copies of the clouds spread over
    arenas it keeps (issue 17's soak: about 30 MB more resident memory, measured on a
    stand-in of the solve).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    def submit(self, compute: Callable[[], T]) -> asyncio.Future[T]:
        """``compute()`` on the worker thread, after those submitted before it."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[T] = loop.create_future()
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name=self.name, daemon=True)
            self._thread.start()
        self._jobs.put((loop, future, compute))
        return future

    def _work(self) -> None:
        while True:
            loop, future, compute = self._jobs.get()
            try:
                result, exc = compute(), None
            except BaseException as e:  # handed to the awaiting coroutine
                result, exc = None, e
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: nobody waits
                loop.call_soon_threadsafe(_settle, future, result, exc)


def _settle(future: asyncio.Future, result: object, exc: BaseException | None) -> None:
    """On the loop's thread: the computation's outcome into its future."""
    if future.done():  # cancelled: the service is stopping
        return
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(result)


@dataclass(frozen=True)
class RegistrarConfig:
    """registrar options (``--config`` JSON, ``FUSIONKIT_<NAME>`` env, flags).

    main_sensor: the sensor whose camera frame is the world (None: the first one heard).
    user_mode: "auto" (default: one user's rule while each sensor sees one skeleton, pose
    matching when several), "single" (one user in the area) or "pose" (several users, told
    apart by their bones and pose). solve_interval_s: wall seconds between solves;
    solve_interval_max_s: how far apart they may grow while every sensor stays registered and
    nothing changes (doubling from solve_interval_s; any change brings it back). state_file: the
    persistence file (None: :func:`default_state_file`). sensor_filter: which sensors ("*").
    method: what registers a sensor, skeleton, marker or both (markers.py); methods: per
    sensor, "kinect-2=marker,kinect-3=skeleton".
    """

    main_sensor: str | None = None
    user_mode: str = "auto"
    solve_interval_s: float = 1.0
    solve_interval_max_s: float = 8.0
    state_file: str | None = None
    sensor_filter: str = "*"
    method: str = "both"
    methods: str = ""

    def __post_init__(self) -> None:
        if self.method not in REGISTRATION_METHODS:
            raise ValueError(f"method: expected one of {REGISTRATION_METHODS}, got {self.method!r}")
        parse_methods(self.methods)  # a ValueError naming the bad item
        if self.main_sensor is not None:
            validate_id("main_sensor", self.main_sensor)
        if self.user_mode not in USER_MODES:
            raise ValueError(
                f"user_mode: expected one of {', '.join(USER_MODES)}, got {self.user_mode!r}"
            )
        for name in ("solve_interval_s", "solve_interval_max_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a positive number of seconds, got {value!r}")
        if self.state_file is not None and not self.state_file.strip():
            raise ValueError("state_file: must not be empty")
        if self.sensor_filter != "*":
            validate_id("sensor_filter", self.sensor_filter)

    def settings(self) -> RegistrarSettings:
        return RegistrarSettings(
            main_sensor=self.main_sensor,
            user_mode=self.user_mode,
            solve_interval_s=self.solve_interval_s,
            # never below the base interval: --solve-interval 10 alone means no back-off
            solve_interval_max_s=max(self.solve_interval_max_s, self.solve_interval_s),
        )

    def state_path(self) -> Path:
        return Path(self.state_file) if self.state_file else default_state_file()


def to_message(reg: SensorRegistration) -> RegistrationMsg:
    """The core's registration as the wire message (the one converter, core -> message)."""
    status, transform, notes = reg.status, reg.transform, tuple(reg.notes)
    if status == "unregistered":
        transform = None
    elif transform is None:
        # The wire requires a transform for every status but "unregistered"; a registration
        # that lost its transform is reported as unregistered, saying why.
        notes = (f"{status}: no transform to publish; re-registering", *notes)
        status = "unregistered"
    else:
        transform = replace(transform, source=reg.sensor_id, target=reg.main_sensor)
    d = reg.diversity
    return RegistrationMsg(
        sensor_id=reg.sensor_id,
        main_sensor=reg.main_sensor,
        status=status,
        transform=transform,
        source=reg.source,
        path=tuple(reg.path),
        rms_cm=None if reg.rms_cm is None else float(reg.rms_cm),
        samples=int(reg.samples),
        diversity=Diversity(tuple(float(x) for x in d.extent_m), int(d.floor_cells), bool(d.poor)),
        frozen=bool(reg.frozen),
        revision=int(reg.revision),
        t_updated_ns=None if reg.t_updated_ns is None else int(reg.t_updated_ns),
        notes=notes[:MAX_NOTES],
    )


def _utc_stamp() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


class RegistrarService:
    """The core on the event loop, its latched publishers and its state file."""

    def __init__(self, ctx: ServiceContext, cfg: RegistrarConfig, state_file: Path | None):
        self.ctx, self.cfg = ctx, cfg
        self.state_file = state_file
        self.registrar = Registrar(cfg.settings())
        self._pubs: dict[str, LatchedPublisher] = {}
        self._state_pub = LatchedPublisher(ctx.session, ctx.keys.registrar_state())
        ctx.on_close(self._close_publishers)
        self._status: dict[str, str] = {}
        self._newest_ns: int | None = None
        self._newest_at: float = 0.0  # the loop's time when the newest frame was taken
        self._save_failing = False
        # state hygiene: the sensors restored from the file, and when each sensor was first
        # heard (loop time), so that a file naming other sensors than the rig's is said
        self.restored: set[str] = set()
        self._first_heard: dict[str, float] = {}
        self._unheard_said: set[str] = set()
        ctx.stats.gauge("restored_unheard", lambda: len(self._unheard_said))
        self._publishing = asyncio.Lock()
        # what commands changed, published after their replies (publish_requested)
        self._unpublished: set[str] = set()
        self._publish_wanted = asyncio.Event()
        self.solve_ms_max = 0
        self.solver = DaemonWorker("registrar-solve")  # at most one solve in flight
        self.trim_heap = heap_trimmer()
        ctx.stats.gauge("solve_ms_max", lambda: self.solve_ms_max)
        # how the user modes matched the unregistered pairs' frames (registration.state)
        for name in ("pose_matched", "ignored_multi_user", "ghosts_skipped"):
            ctx.stats.gauge(f"frames_{name}", partial(self._pair_frames, name))

    def _pair_frames(self, name: str) -> int:
        """A PairStats counter summed over the pairs."""
        return sum(getattr(p.stats, name) for p in list(self.registrar.pairs.values()))

    def _close_publishers(self) -> None:
        for pub in self._pubs.values():
            pub.close()
        self._state_pub.close()

    def now_ns(self) -> int:
        """Mesh time for the core: the newest frame's capture time; before any frame, this
        host's clock (close to mesh time on the mesh-clock host; only stamps updates)."""
        return self._newest_ns if self._newest_ns is not None else time.time_ns()

    # -- persistence ------------------------------------------------------------------------

    def _move_aside(self, reason: str, why: str = "corrupt") -> None:
        path = self.state_file
        aside = free_name(path.with_name(f"{path.name}.{why}-{_utc_stamp()}"))
        try:
            os.replace(path, aside)
        except OSError as exc:
            self.ctx.log.error(
                "%s; could not move it aside (%s): not saving the registration, so as not to "
                "overwrite it; move or delete it and restart",
                reason,
                exc.strerror,
            )
            self.state_file = None
            return
        self.ctx.log.error(
            "%s; moved it to %s and starting with no registration (inspect it, or delete it)",
            reason,
            aside,
        )

    def restore(self) -> list[str]:
        """Resume from the state file, if there is one; the sensors it restored."""
        if self.state_file is None:
            return []
        for tmp in remove_leftovers(self.state_file):  # a save cut short by a kill
            self.ctx.log.warning("removed %s, left by a save that was cut short", tmp)
        try:
            snap = load_state(self.state_file)
        except StateFileError as exc:
            self._move_aside(str(exc))
            return []
        if snap is None:
            self.ctx.log.info("no registration file at %s yet: starting empty", self.state_file)
            return []
        if self._other_main(snap):
            return []
        try:
            self.registrar.restore(snap, self.now_ns())
        except ValueError as exc:
            self.registrar = Registrar(self.cfg.settings())  # restore may have half-applied
            self._move_aside(f"registration file {self.state_file}: cannot restore it: {exc}")
            return []
        restored = list(self.registrar.sensors)
        self.restored = set(restored)
        self.ctx.log.info(
            "restored the registration of %d sensor(s) from %s", len(restored), self.state_file
        )
        return restored

    def _other_main(self, snap: dict) -> bool:
        """Whether the file's main sensor differs from ``--main-sensor`` (said, never silent).

        A file that does not know the sensor asked for is another rig's (or an old simulator
        run's): it is moved aside, not overwritten, and registration starts empty (True). One
        that knows it was re-based by a ``registration main`` command, the more recent choice:
        it is kept, with a warning naming both and the command that changes it (False)."""
        saved, asked = snap.get("main_sensor"), self.cfg.main_sensor
        if saved is None or asked is None or saved == asked:
            return False
        sensors = snap.get("sensors")
        where = f"registration file {self.state_file}: its main sensor is {saved!r}"
        if isinstance(sensors, dict) and asked in sensors:
            self.ctx.log.warning(
                "%s (a `fusionkit registration main` command), not %r as --main-sensor asks: "
                "keeping it; `fusionkit registration main %s` changes it",
                where,
                asked,
                asked,
            )
            return False
        self._move_aside(
            f"{where} and it does not know --main-sensor {asked!r} (another rig's state?)",
            "other-main",
        )
        return True

    def save(self) -> None:
        """Write the state file (atomically). A failure is logged once and counted."""
        if self.state_file is None:
            return
        try:
            save_state(self.state_file, self.registrar.snapshot())
        except (OSError, TypeError, ValueError) as exc:
            self.ctx.stats.count("errors")
            if not self._save_failing:
                self.ctx.log.error(
                    "could not save the registration to %s: %s", self.state_file, exc
                )
            self._save_failing = True
            return
        if self._save_failing:
            self.ctx.log.info("saving the registration to %s works again", self.state_file)
        self._save_failing = False
        self.ctx.stats.count("saves")

    # -- publishing -------------------------------------------------------------------------

    def messages(self) -> dict[str, RegistrationMsg]:
        """Every sensor's message; one the wire refuses is logged, counted and left out."""
        out = {}
        for s, reg in self.registrar.registrations().items():
            msg = to_message(reg)
            try:
                msg.encode()
            except MessageError as exc:
                self.ctx.stats.count("errors")
                self.ctx.log.warning("registration of %s refused by its schema: %s", s, exc)
                continue
            out[s] = msg
        return out

    def state(self, messages: dict[str, RegistrationMsg] | None = None) -> RegistrationStateMsg:
        messages = self.messages() if messages is None else messages
        r = self.registrar
        return RegistrationStateMsg(
            main_sensor=r.main_sensor,
            user_mode=r.user_mode,
            frozen=bool(r.frozen),
            sensors=tuple(messages.values()),
            t_ns=self.now_ns(),
            service=self.ctx.name,
            instance=self.ctx.instance,
        )

    def _log_status(self, msg: RegistrationMsg) -> None:
        if self._status.get(msg.sensor_id) == msg.status:
            return
        self._status[msg.sensor_id] = msg.status
        rms = "" if msg.rms_cm is None else f", rms {msg.rms_cm:.2f} cm"
        path = " > ".join(msg.path) or "-"
        self.ctx.log.info(
            "sensor %s: %s (%s%s, path %s)", msg.sensor_id, msg.status, msg.source, rms, path
        )

    async def publish(self, sensors: Iterable[str]) -> None:
        """Put the current registration of ``sensors`` and then the whole state.

        One publish at a time, the core read under the lock: what goes out is one consistent
        state, and the last put on each key always carries the latest state.
        """
        async with self._publishing:
            await self._publish(sensors)

    def publish_soon(self, sensors: Iterable[str]) -> None:
        """Have :meth:`publish_requested` put ``sensors`` and the state (coalesced: a burst of
        commands is one publish of all they changed)."""
        self._unpublished.update(sensors)
        self._publish_wanted.set()

    async def publish_requested(self) -> None:
        """Publish what :meth:`publish_soon` was given, one publish at a time."""
        while True:
            await self._publish_wanted.wait()
            self._publish_wanted.clear()
            sensors, self._unpublished = self._unpublished, set()
            await self.publish(sorted(sensors))

    async def _publish(self, sensors: Iterable[str]) -> None:
        messages = self.messages()
        state = self.state(messages).encode()
        out = []
        for s in sensors:
            msg = messages.get(s)
            if msg is None:
                continue
            pub = self._pubs.get(s)
            if pub is None:
                pub = self._pubs[s] = LatchedPublisher(
                    self.ctx.session, self.ctx.keys.registration(s)
                )
            out.append((pub, msg.encode()))
            self._log_status(msg)
        for pub, payload in out:
            await put_blocking(pub, payload)
        await put_blocking(self._state_pub, state)
        self.ctx.stats.count("messages_out", len(out) + 1)

    # -- queries ----------------------------------------------------------------------------

    async def answer_registration(self, q: QueryRequest) -> list[tuple[str, bytes]]:
        asked = zenoh.KeyExpr(q.key_expr)
        replies = []
        for s, msg in self.messages().items():
            key = self.ctx.keys.registration(s)
            if zenoh.KeyExpr(key).intersects(asked):
                replies.append((key, msg.encode()))
        return replies

    async def answer_state(self, _q: QueryRequest) -> list[tuple[str, bytes]]:
        return [(self.ctx.keys.registrar_state(), self.state().encode())]

    def apply(self, cmd: RegistrationCommandMsg) -> list[str]:
        """Run one command on the core; CommandError (a ValueError) says why it is refused."""
        r, t = self.registrar, self.now_ns()
        if cmd.command == "reset":
            return r.reset(cmd.sensor, t)
        if cmd.command == "set":
            return r.set_transform(cmd.sensor, cmd.transform, t)
        if cmd.command == "main":
            return r.set_main(cmd.sensor, t)
        if cmd.command == "freeze":
            return r.freeze(cmd.sensor, t)
        if cmd.command == "unfreeze":
            return r.unfreeze(cmd.sensor, t)
        raise ValueError(f"command: {cmd.command!r} is not handled")  # the schema forbids it

    async def answer_command(self, q: QueryRequest) -> list[tuple[str, bytes]]:
        """Apply a ``RegistrationCommandMsg``, save, and reply with the state after it; a bad
        one raises (the querier gets reply_err). The changed registrations are published
        after the reply: a put blocked by a slow subscriber never holds the reply past the
        querier's timeout (issue 17: an applied unfreeze printed "refused: Timeout"); a query
        of the registrations answers from the registrar's state at once."""
        if not q.payload:
            raise ValueError("empty query: the payload must be a RegistrationCommandMsg")
        cmd = RegistrationCommandMsg.decode(q.payload)
        changed = self.apply(cmd)
        self.ctx.stats.count("commands")
        self.ctx.log.info(
            "command %s%s: %s",
            cmd.command,
            f" {cmd.sensor}" if cmd.sensor else "",
            f"changed {', '.join(changed)}" if changed else "nothing changed",
        )
        self.save()
        self.publish_soon(changed)
        return [(self.ctx.keys.registrar_command(), self.state().encode())]

    # -- the loops --------------------------------------------------------------------------

    def solve_clock_ns(self) -> int | None:
        """Mesh time for the solve schedule: the newest frame's capture time, advanced by the
        loop's clock since that frame was taken (so a solve still falls due when frames stop);
        None before any frame."""
        if self._newest_ns is None:
            return None
        return self._newest_ns + round((asyncio.get_running_loop().time() - self._newest_at) * 1e9)

    def _wait_s(self) -> float:
        """How long the solve loop sleeps: until the schedule's next solve, at most (and, when
        nothing is due yet or no frame came in since the last solve, exactly) one interval."""
        interval_s = self.cfg.solve_interval_s  # at most: a command or a new sensor is seen soon
        now, due = self.solve_clock_ns(), self.registrar.schedule.next_due_ns
        if now is None or due is None or due <= now:
            return interval_s
        return min((due - now) / 1e9, interval_s)

    async def solve(self, now_ns: int) -> list[str]:
        """One solve: the clouds copied on the loop, solved in the worker thread (frames keep
        being taken meanwhile), the result applied on the loop; the sensors that changed."""
        r = self.registrar
        job = r.begin_solve(now_ns)
        t0 = time.perf_counter()
        # at most one solve in flight: the solve loop awaits it
        result = await self.solver.submit(job.compute)
        ms = (time.perf_counter() - t0) * 1e3
        changed = r.finish_solve(result)
        # the snapshot and the fit's temporaries are garbage now: their pages go back to the
        # system (off the loop), or the resident memory drifts up (fusionkit.mesh.heap)
        del job, result
        await self.solver.submit(self.trim_heap)
        self.solve_ms_max = max(self.solve_ms_max, math.ceil(ms))
        self.ctx.stats.count("solves")
        self.ctx.log.debug("solve: %.1f ms, %d changed", ms, len(changed))
        return changed

    async def solve_periodically(self) -> None:
        """Solve when the registrar's schedule says so, on :meth:`solve_clock_ns`. A solve that
        fell due while the previous one ran waits for the next schedule point (counted)."""
        while True:
            await asyncio.sleep(self._wait_s())
            r, now = self.registrar, self.solve_clock_ns()
            if now is None or not r.solve_due(now):
                continue
            changed = await self.solve(now)
            after = self.solve_clock_ns()
            if r.solve_due(after):
                r.schedule.skip(after)
                self.ctx.stats.count("solves_skipped")
            if changed:
                await self.publish(changed)
                self.save()

    async def heard(self, sensor: str, t_ns: int) -> None:
        """A frame of ``sensor`` captured at t_ns was used: the solve clock, and a sensor first
        heard of listed at once."""
        if self._newest_ns is None or t_ns > self._newest_ns:
            self._newest_ns = t_ns
            self._newest_at = asyncio.get_running_loop().time()
        if sensor not in self._first_heard:
            self._first_heard[sensor] = asyncio.get_running_loop().time()
            if self.restored and sensor not in self.restored:
                self.ctx.log.info(
                    "sensor %s is not in the registration restored from %s: registering it",
                    sensor,
                    self.state_file,
                )
        if sensor not in self._pubs:
            await self.publish([sensor])

    def unheard_restored(self, now: float) -> list[str]:
        """Sensors restored from the file (not the main one) never heard, while another has
        been heard for :data:`UNHEARD_WARN_S` (loop time ``now``)."""
        if not self._first_heard or now - min(self._first_heard.values()) < UNHEARD_WARN_S:
            return []
        main = self.registrar.main_sensor
        return sorted(s for s in self.restored - set(self._first_heard) if s != main)

    async def watch_restored(self) -> None:
        """Say, once per sensor, a restored sensor the rig does not seem to have."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(UNHEARD_CHECK_S)
            for s in self.unheard_restored(loop.time()):
                if s in self._unheard_said:
                    continue
                self._unheard_said.add(s)
                heard = ", ".join(sorted(self._first_heard))
                self.ctx.log.warning(
                    "sensor %s, restored from %s, has not been heard in %.0f s while %s have: "
                    "another rig's registration, or the camera is off? `fusionkit registration "
                    "reset %s` forgets its registration",
                    s,
                    self.state_file,
                    UNHEARD_WARN_S,
                    heard,
                    s,
                )

    async def consume(self, sub) -> None:
        methods = parse_methods(self.cfg.methods)
        async for rec, msg in self.ctx.decoded(sub, RatedFrameMsg.decode):
            f = msg.frame
            if not takes(methods, self.cfg.method, f.sensor_id, "skeleton"):
                self.ctx.stats.count("frames_unused")
                continue
            try:
                self.registrar.add_body_frame(f, msg.errors_cm)
            except ValueError as exc:
                self.ctx.stats.count("errors")
                self.ctx.log.warning("could not use %s seq %d: %s", f.sensor_id, f.seq, exc)
                continue
            self.ctx.stats.count("frames_in")
            await self.heard(f.sensor_id, f.t_capture_ns)
            self.ctx.stats.latency.add_ns(time.time_ns() - rec.t_received_ns)


async def main(ctx: ServiceContext, cfg: RegistrarConfig) -> None:
    svc = RegistrarService(ctx, cfg, cfg.state_path())
    restored = svc.restore()
    # The registrar's own subscriber before anything is announced (no frame is missed).
    sub = ctx.subscribe(ctx.keys.sensor_rated(cfg.sensor_filter), maxlen=FRAME_BUFFER)
    marker_sub = AsyncSubscriber(
        ctx.session, ctx.keys.sensor_markers(cfg.sensor_filter), maxlen=MARKER_BUFFER
    )
    ctx.on_close(marker_sub.close)
    ctx.stats.gauge("marker_frames_dropped", lambda: marker_sub.dropped)
    # Every sensor known at start (the configured main sensor, those restored) at once.
    await svc.publish(sorted({*restored, *svc.registrar.sensors}))
    ctx.queryable(ctx.keys.registration("*"), svc.answer_registration)
    ctx.queryable(ctx.keys.registrar_state(), svc.answer_state)
    ctx.queryable(ctx.keys.registrar_command(), svc.answer_command)
    ctx.on_close(svc.save)  # once more on the way out
    ctx.spawn(svc.solve_periodically(), "solve")
    ctx.spawn(svc.publish_requested(), "publish")
    ctx.spawn(svc.watch_restored(), "restored-watch")
    methods = parse_methods(cfg.methods)
    ctx.spawn(
        consume_markers(ctx, svc.registrar, marker_sub, methods, cfg.method, svc.heard), "markers"
    )
    ctx.log.info(
        "serving",
        extra={
            "fields": {
                "main_sensor": cfg.main_sensor or "(first heard)",
                "user_mode": cfg.user_mode,
                "sensors": cfg.sensor_filter,
                "state_file": str(svc.state_file),
                "restored": len(restored),
            }
        },
    )
    await svc.consume(sub)


def build(args) -> partial:

    flags = {
        "main_sensor": args.main_sensor,
        "user_mode": args.user_mode,
        "solve_interval_s": args.solve_interval,
        "solve_interval_max_s": args.solve_interval_max,
        "state_file": args.state_file,
        "sensor_filter": args.sensors,
        "method": args.method,
        "methods": args.methods,
    }
    return bind_config(main, RegistrarConfig, args, flags)


def add_arguments(parser) -> None:
    g = config_group(parser, "registrar")
    g.add_argument(
        "--main-sensor", metavar="ID", help="the sensor defining the world frame (first heard)"
    )
    g.add_argument(
        "--user-mode",
        metavar="MODE",
        help="auto (default: single while each sensor sees one skeleton, pose when several), "
        "single (one user) or pose (several users, matched by bones and pose)",
    )
    g.add_argument("--solve-interval", type=float, metavar="S", help="seconds between solves (1)")
    g.add_argument(
        "--solve-interval-max",
        type=float,
        metavar="S",
        help="while every sensor is registered and nothing changes, solves back off to this far "
        "apart (8; at most --solve-interval: no back-off)",
    )
    g.add_argument(
        "--state-file",
        metavar="FILE",
        help="where the registration persists ($FUSIONKIT_STATE_DIR/registration.json, else "
        "$XDG_STATE_HOME/fusionkit/registration.json, else "
        "~/.local/state/fusionkit/registration.json)",
    )
    g.add_argument("--sensors", help="which sensors: an id or '*' (all)")
    g.add_argument("--method", help="what registers the sensors: skeleton, marker or both (both)")
    g.add_argument("--methods", metavar="S=M,...", help="per sensor, e.g. kinect-2=marker")
