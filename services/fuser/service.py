"""The fuser coroutine: rated frames and registrations -> the fusion core -> fused frames and
users at a steady rate (see the package doc)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import time
import typing
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from fusionkit.frames import body_arrays
from fusionkit.fusion.fuser import FusedFrame, Fuser, FuserSettings
from fusionkit.fusion.settings import FilterSettings, setting_help, setting_unit
from fusionkit.geometry import RigidTransform
from fusionkit.mesh.bridge import (
    AsyncSubscriber,
    LatchedPublisher,
    QueryRequest,
    aget,
)
from fusionkit.mesh.clock import ClockPoll, ClockSync, clock_handler
from fusionkit.mesh.config import config_group
from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import (
    FusedFrameMsg,
    FusedUserMsg,
    FuserConfigMsg,
    MessageError,
    RatedFrameMsg,
    RegistrationMsg,
    fused_messages,
)
from fusionkit.mesh.service import ServiceContext
from fusionkit.pipeline.placement import usable_transform
from fusionkit.pipeline.schedule import AdaptiveDelay, TickSchedule, period_ns
from fusionkit.skeleton import JOINT_COUNT
from fusionkit_services.fuser.election import FuserElection
from fusionkit_services.fuser.identity import MAX_USER_ID, UserIdReservation, ids_file
from fusionkit_services.fuser.markers import MarkerStage, default_rigid_file

SERVICE = "fuser"
#: Ticks over which the least mesh - loop clock offset is taken (FuserService.output).
OFFSET_TICKS = 30
HOST_CLOCK = "host"
#: Rated frames buffered while a tick runs: over 2 s of 4 sensors at 30 fps.
FRAME_BUFFER = 256
#: How often the service logs its output rate.
REPORT_PERIOD_S = 10.0
#: Refusals / failures of one kind logged in full before they are only counted.
_LOGGED = 5


def _start_field(f: dataclasses.Field, hint: Any) -> tuple[str, Any, dataclasses.Field]:
    """A ``FuserSettings`` field as an optional start option (None: the core's default)."""
    typ = Mapping[str, Any] if f.name == "filters" else hint  # filters: a partial dict
    return f.name, typ | None, dataclasses.field(default=None, metadata=f.metadata)


#: Every ``FuserSettings`` field as an optional option of the same name, derived from the
#: dataclass, so a setting added to the core is in the file, the environment and the flags.
_HINTS = typing.get_type_hints(FuserSettings)
_StartSettings = dataclasses.make_dataclass(
    "_StartSettings",
    [_start_field(f, _HINTS[f.name]) for f in dataclasses.fields(FuserSettings)],
    frozen=True,
    namespace={"__module__": __name__},
)
SETTINGS_FIELDS = dataclasses.fields(_StartSettings)


@dataclass(frozen=True)
class FuserConfig(_StartSettings):
    """fuser options (``--config`` JSON, ``FUSIONKIT_<NAME>`` env, flags).

    The settings of the core at start: every ``FuserSettings`` field under its own name
    (None: the core's default), e.g. rate_hz (``--rate``, ``FUSIONKIT_RATE_HZ``), delay_s
    (``--delay``), and filters (a partial ``FilterSettings`` dict: a JSON object in the file,
    its JSON text in ``FUSIONKIT_FILTERS``, or flags such as ``--no-kalman-output``). Every
    setting can also be changed at run time (``fusionkit fuser config``).
    sensor_filter: which sensors' rated frames to fuse (``*``). clock: host the mesh clock on
    ``{p}/clock`` (False: poll it every clock_period_s like a capture node). rigid_file: the
    rigid-body definitions (TOML; None: ``default_rigid_file()``, beside the registration).
    """

    sensor_filter: str = "*"
    clock: bool = True
    clock_period_s: float = 10.0
    rigid_file: str | None = None

    def __post_init__(self) -> None:
        if self.sensor_filter != "*":
            validate_id("sensor_filter", self.sensor_filter)
        if self.rigid_file is not None and not self.rigid_file.strip():
            raise ValueError("rigid_file: must not be empty")
        if not (math.isfinite(self.clock_period_s) and self.clock_period_s > 0):
            raise ValueError(
                f"clock_period_s: must be a positive number of seconds, got {self.clock_period_s!r}"
            )
        # the core's checks (a ValueError naming the field), run once: settings() keeps them
        object.__setattr__(self, "_settings", FuserSettings().updated(self.overrides()))

    def overrides(self) -> dict[str, Any]:
        """The settings given (a partial ``FuserSettings`` dict)."""
        d = {f.name: getattr(self, f.name) for f in SETTINGS_FIELDS}
        d = {k: v for k, v in d.items() if v is not None}
        if d.get("filters") is not None:
            d["filters"] = dict(d["filters"])
        return d

    def settings(self) -> FuserSettings:
        """The core's settings at start (checked once, when the config was made)."""
        return self._settings


def frame_arrays(msg: RatedFrameMsg) -> tuple[np.ndarray, ...]:
    """(tracking ids (B,) int64, positions (B, 25, 3), states (B, 25), orientations (B, 25, 4),
    errors_cm (B, 25)) of a rated frame, for ``Fuser.add_frame``.

    Tracking ids are the SDK's unsigned 64-bit ids, reinterpreted as int64 (a bijection: the
    same body keeps the same id).
    """
    errors = np.asarray(msg.errors_cm, dtype=np.float64).reshape(-1, JOINT_COUNT)
    return (*body_arrays(msg.frame), errors)


def registration_transform(msg: RegistrationMsg) -> RigidTransform | None:
    """The transform the core gets for a registration (the pipeline's placement rule: its
    sensor2main when ``registered``, the identity for the main sensor, else None)."""
    return usable_transform(msg.sensor_id, msg.main_sensor, msg.status, msg.transform)


def to_message(
    frame: FusedFrame,
    settings: FuserSettings,
    t_published_ns: int,
    epoch_ns: int = 0,
    delay_ns: int | None = None,
) -> tuple[FusedFrameMsg, tuple[FusedUserMsg, ...]]:
    """The core's fused frame as the wire's frame and per-user messages
    (fusionkit.mesh.messages.fused_messages, the one converter)."""
    return fused_messages(frame, settings, t_published_ns, epoch_ns, delay_ns)


def _changes(old: dict, new: dict, at: str = "") -> list[str]:
    out = []
    for k, v in new.items():
        if isinstance(v, dict):
            out += _changes(old.get(k, {}), v, f"{at}{k}.")
        elif old.get(k) != v:
            out.append(f"{at}{k} {old.get(k)!r} -> {v!r}")
    return out


class Limited:
    """Log the first few occurrences of something in full, then every thousandth."""

    def __init__(self, log: Callable[..., None], first: int = _LOGGED):
        self._log, self._first, self.n = log, first, 0

    def __call__(self, msg: str, *args: Any, **kw: Any) -> None:
        self.n += 1
        if self.n <= self._first or self.n % 1000 == 0:
            more = " (further ones are only counted)" if self.n == self._first else ""
            self._log(msg + more, *args, **kw)


class FuserService:
    """The core on the event loop, its publishers, queryables and schedule."""

    def __init__(
        self,
        ctx: ServiceContext,
        cfg: FuserConfig,
        now_ns: Callable[[], int],
        election: FuserElection | None = None,
    ):
        """election: this fuser's part in choosing the one that publishes (main's; None: a
        fuser on its own, always active)."""
        self.ctx, self.cfg = ctx, cfg
        self.now_ns = now_ns
        # user ids never reused across restarts, and an epoch that says a restart happened
        self.ids = UserIdReservation.start(ids_file(ctx.instance), ctx.log)
        self.epoch_ns = election.epoch_ns if election else max(int(now_ns()), 0)
        self.fuser = Fuser(cfg.settings(), first_user_id=self.ids.first_id)
        # the oldest live fuser publishes, the others are warm standbys (election.py)
        self.election = election
        self.active = False  # the role at the last tick
        ctx.stats.gauge("active", lambda: int(self.active))
        path = Path(cfg.rigid_file) if cfg.rigid_file else default_rigid_file()
        self.markers = MarkerStage(ctx, cfg.settings(), path)
        self.frame_pub = ctx.publisher(ctx.keys.fused_frame())
        self._user_pubs: dict[int, LatchedPublisher] = {}
        self._user_payloads: dict[int, bytes] = {}
        self._user_seen: dict[int, float] = {}  # user id -> loop time last fused
        self._frame_payload: bytes | None = None
        self._registrations: dict[str, tuple] = {}  # sensor -> what was applied last
        self._refused = Limited(ctx.log.warning)
        self._failed = Limited(ctx.log.error)
        self.fuse_ms_max = 0
        self.ticks = 0
        # the output delay: the configured one, more while the inputs arrive later than it
        s = self.fuser.settings
        self.delay = AdaptiveDelay(s.delay_s, s.delay_max_s)
        ctx.stats.gauge("delay_ms", lambda: round(self.delay.current_ns / 1e6, 1))
        ctx.stats.gauge("users_merged", lambda: self.fuser.users_merged)
        # skeletons seen by one sensor only with too few joints tracked to start a user
        ctx.stats.gauge("new_users_refused", lambda: sum(self.fuser.new_users_refused.values()))
        ctx.stats.gauge("fuse_ms_max", lambda: self.fuse_ms_max)
        # how late the inputs were when read (the core's InputTiming): a pipeline slower than
        # the delay shows as extrapolated reads, which cost accuracy before any tick is missed
        timing = self.fuser.input_timing
        ctx.stats.gauge("samples_read", lambda: timing.samples)
        ctx.stats.gauge("samples_extrapolated", lambda: timing.extrapolated)
        ctx.stats.gauge("extrapolated_us", lambda: timing.extrapolated_us)
        ctx.stats.gauge("samples_past_cap", lambda: timing.past_cap)
        ctx.on_close(self._close_publishers)

    def _close_publishers(self) -> None:
        for pub in self._user_pubs.values():
            pub.close()
        self._user_pubs.clear()
        self._user_payloads.clear()
        self._user_seen.clear()
        self._frame_payload = None

    def _take_role(self, active: bool) -> None:
        """Become the active fuser (publish from this tick on) or a standby (withdraw every
        fused key: the active one publishes them)."""
        if active == self.active:
            return
        self.active = active
        e = self.election
        others = [k for k in e.candidates() if k != e.key] if e else []
        if active:
            self.ctx.stats.count("became_active")
            self.ctx.log.info("active: publishing the fused output (standbys: %d)", len(others))
        else:
            self._close_publishers()
            self.markers.withdraw()
            active_one = others[0] if others else "another fuser"
            self.ctx.log.info("standby: %s is active; fusing without publishing", active_one)
        self.markers.publishing = active

    async def follow_active(self, sub: AsyncSubscriber) -> None:
        """While a standby: the active fuser's frames give their users' ids to this fuser's
        tracks (``Fuser.adopt_ids``), so a takeover keeps them."""
        async for r in sub:
            if self.active:
                continue  # its own frames: not even decoded
            try:
                msg = FusedFrameMsg.decode(r.payload)
            except MessageError as exc:
                self.ctx.stats.count("decode_errors")
                self._refused("refused a fused frame on %s: %s", r.key, exc)
                continue
            if msg.epoch_ns == self.epoch_ns:
                continue  # a frame of its own from before it stepped down
            if any(u.user_id > MAX_USER_ID for u in msg.users):  # would run this fuser's ids up
                self.ctx.stats.count("frames_refused")
                self._refused("refused a fused frame with a user id over %d", MAX_USER_ID)
                continue
            changed = self.fuser.adopt_ids(msg.t_ns, [(u.user_id, u.positions) for u in msg.users])
            if changed:
                self.ctx.stats.count("ids_adopted", changed)

    # -- input ------------------------------------------------------------------------------

    def add(self, msg: RatedFrameMsg) -> bool:
        """One rated frame into the core; a frame it refuses is counted and dropped."""
        f = msg.frame
        try:
            self.fuser.add_frame(f.sensor_id, f.t_capture_ns, *frame_arrays(msg))
        except ValueError as exc:
            self.ctx.stats.count("frames_refused")
            self._refused("refused %s seq %d: %s", f.sensor_id, f.seq, exc)
            return False
        self.ctx.stats.count("frames_in")
        self.delay.arrived(self.now_ns() - f.t_capture_ns)
        return True

    async def consume(self, sub: AsyncSubscriber) -> None:
        async for _r, msg in self.ctx.decoded(sub, RatedFrameMsg.decode):
            self.add(msg)

    def set_registration(self, msg: RegistrationMsg) -> None:
        """Hand a sensor's registration to the core (the same one seen again is skipped)."""
        self.ctx.stats.count("registrations_in")
        transform = registration_transform(msg)
        matrix = None if transform is None else transform.matrix.tobytes()
        seen = (msg.main_sensor, msg.status, msg.revision, matrix)
        old = self._registrations.get(msg.sensor_id)
        if old == seen:
            return  # e.g. both the start query's reply and the latched history
        self._registrations[msg.sensor_id] = seen
        self.fuser.set_registration(msg.sensor_id, transform)
        self.markers.set_registration(msg.sensor_id, transform)
        if old is None or old[:2] != seen[:2] or (old[3] is None) != (matrix is None):
            if msg.sensor_id == msg.main_sensor:
                use = "the main sensor: its camera frame is the world"
            elif transform is not None:
                use = f"fused in {msg.main_sensor}'s frame"
            else:
                use = "not fused in the world frame until registered"
            self.ctx.log.info("sensor %s: %s, %s", msg.sensor_id, msg.status, use)

    async def registrations(self, sub: AsyncSubscriber) -> None:
        async for _r, msg in self.ctx.decoded(sub, RegistrationMsg.decode):
            self.set_registration(msg)

    async def query_registrations(self) -> int:
        """Ask the registrar once for every registration (the latched ones follow anyway)."""
        n = 0
        for r in await aget(self.ctx.session, self.ctx.keys.registration("*"), timeout_s=2.0):
            if not r.ok:
                continue
            try:
                msg = RegistrationMsg.decode(r.payload)
            except MessageError as exc:
                self.ctx.stats.count("decode_errors")
                self.ctx.log.warning("dropped a malformed registration from %s: %s", r.key, exc)
                continue
            self.set_registration(msg)
            n += 1
        return n

    # -- configuration ----------------------------------------------------------------------

    def configure(self, changes: Mapping[str, Any], origin: str) -> FuserSettings:
        """Apply a partial settings dict; ValueError (logged, counted) keeps the old ones."""
        old = self.fuser.settings
        try:
            new = old.updated(dict(changes))
            self.markers.configure(new)  # it may refuse too (a rigid body made ambiguous)
        except (TypeError, ValueError) as exc:
            self.ctx.stats.count("config_errors")
            self.ctx.log.error(
                "config from %s refused: %s; keeping the current settings", origin, exc
            )
            raise ValueError(str(exc)) from None
        self.fuser.configure(new)
        self.delay.configure(new.delay_s, new.delay_max_s)
        self.ctx.stats.count("config_changes")
        what = _changes(old.to_dict(), new.to_dict())
        self.ctx.log.info("config from %s: %s", origin, ", ".join(what) or "nothing changed")
        return new

    def settings_message(self) -> FuserConfigMsg:
        return FuserConfigMsg(self.fuser.settings.to_dict())

    async def config_puts(self, sub: AsyncSubscriber) -> None:
        async for r in sub:
            self.ctx.stats.count("messages_in")
            try:
                msg = FuserConfigMsg.decode(r.payload)
            except MessageError as exc:
                self.ctx.stats.count("decode_errors")
                self.ctx.stats.count("config_errors")
                self.ctx.log.error("config put refused: %s; keeping the current settings", exc)
                continue
            try:
                self.configure(msg.settings, "a put")
            except ValueError:
                continue

    async def answer_config(self, q: QueryRequest) -> list[tuple[str, bytes]]:
        """The current settings; a FuserConfigMsg payload is applied first (a refusal raises:
        the querier gets a reply error naming the field)."""
        if q.payload:
            try:
                msg = FuserConfigMsg.decode(q.payload)
            except MessageError as exc:
                self.ctx.stats.count("config_errors")
                self.ctx.log.error("config query refused: %s; keeping the current settings", exc)
                raise
            self.configure(msg.settings, "a query")
        return [(self.ctx.keys.config(SERVICE), self.settings_message().encode())]

    # -- output -----------------------------------------------------------------------------

    def tick(self, loop_now: float, t_tick_ns: int) -> None:
        """Fuse at the tick's mesh time ``t_tick_ns`` (when it was due, however late it runs)
        minus the delay, and publish: the fused times keep the schedule's steps, as offline
        (`in_arrival_order`)."""
        settings = self.fuser.settings
        delay_ns = self.delay.at_tick(period_ns(settings.rate_hz))
        t_fuse = t_tick_ns - delay_ns
        t0 = time.perf_counter_ns()
        try:
            frame = self.fuser.fuse(t_fuse)
        except Exception as exc:  # a core failure costs this tick, not the service
            self.ctx.stats.count("errors")
            self._failed("fuse(%d) failed: %r", t_fuse, exc, exc_info=True)
            self.fuser.skip_ticks(1)  # seen as a gap in the fused seq
            return
        took = time.perf_counter_ns() - t0
        self.ctx.stats.latency.add_ns(took)
        self.fuse_ms_max = max(self.fuse_ms_max, math.ceil(took / 1e6))
        self._take_role(self.election.active if self.election else True)
        if not self.active:  # a standby: the markers kept warm too, nothing published
            self._tick_markers(t_fuse, frame.seq, loop_now)
            self.ticks += 1
            return
        self.ids.cover(self.fuser.next_user_id)  # before any frame holding a new id goes out
        msg, users = to_message(frame, settings, self.now_ns(), self.epoch_ns, delay_ns)
        try:
            payload = msg.encode()
            user_payloads = [(u, u.encode()) for u in users]
        except MessageError as exc:
            self.ctx.stats.count("errors")
            self._failed("fused frame %d refused by its schema: %s", frame.seq, exc)
            return
        self.frame_pub.put(payload)
        self._frame_payload = payload
        for user, p in user_payloads:
            uid = user.user_id
            pub = self._user_pubs.get(uid)
            if pub is None:  # a new user: its own latched key
                pub = self._user_pubs[uid] = LatchedPublisher(
                    self.ctx.session,
                    self.ctx.keys.fused_user(str(uid)),
                    congestion_control=zenoh.CongestionControl.DROP,
                )
                self.ctx.log.info("user %d: fused (sensors %s)", uid, ",".join(user.sensors))
            pub.put(p)
            self._user_payloads[uid] = p
            self._user_seen[uid] = loop_now
        self._forget_users(loop_now, settings.user_timeout_s)
        self._tick_markers(t_fuse, frame.seq, loop_now)
        self.ticks += 1
        self.ctx.stats.count("frames_out")
        self.ctx.stats.count("users_out", len(users))
        self.ctx.stats.count("messages_out", 1 + len(users))

    def _tick_markers(self, t_fuse: int, seq: int, loop_now: float) -> None:
        try:
            self.markers.tick(t_fuse, seq, self.now_ns(), loop_now)
        except Exception as exc:  # the markers' failure costs their tick, not the skeletons'
            self.ctx.stats.count("errors")
            self._failed("markers at %d failed: %r", t_fuse, exc, exc_info=True)

    def _forget_users(self, loop_now: float, timeout_s: float) -> None:
        """Withdraw the keys of users gone longer than the core keeps them."""
        for uid, seen in list(self._user_seen.items()):
            if loop_now - seen > max(timeout_s, 0.5):
                del self._user_seen[uid]
                self._user_payloads.pop(uid, None)
                pub = self._user_pubs.pop(uid, None)
                if pub is not None:
                    pub.close()
                self.ctx.log.info("user %d: gone", uid)

    async def output(self) -> None:
        """Tick on the pipeline's :class:`TickSchedule` in loop time (monotonic ns): tick k at
        anchor + k * period, missed ticks skipped and counted; a new rate takes effect one new
        period after the next tick (the schedule is re-anchored there)."""
        loop = asyncio.get_running_loop()

        def loop_ns() -> int:
            return round(loop.time() * 1e9)

        schedule = TickSchedule(self.fuser.settings.rate_hz, loop_ns())
        # mesh - loop clock offsets of the last ticks: their least is the one read without
        # the process being preempted between the two reads (on a loaded machine a 5 ms
        # preemption there moved one fused time off the schedule's steps); a change of the
        # mesh clock's offset is followed within OFFSET_TICKS ticks (at once when it falls)
        offsets: deque[int] = deque(maxlen=OFFSET_TICKS)
        while True:
            schedule.set_rate(self.fuser.settings.rate_hz)
            tick = schedule.poll(loop_ns())
            if tick is None:
                await asyncio.sleep((schedule.next_due_ns - loop_ns()) / 1e9)
                continue
            if tick.missed:
                self.ctx.stats.count("ticks_missed", tick.missed)
                self.fuser.skip_ticks(tick.missed)  # a gap in the fused seq shows them
            at_loop = loop_ns()
            offsets.append(self.now_ns() - at_loop)
            self.tick(loop.time(), tick.due_ns + min(offsets))
            await asyncio.sleep(0)  # frames get their turn even when a tick was late

    async def report(self) -> None:
        """Every REPORT_PERIOD_S: the output rate, users and sensors (what `fusionkit up` shows)."""
        last = self.ticks
        read = self.fuser.input_timing.copy()
        while True:
            await asyncio.sleep(REPORT_PERIOD_S)
            n, last = self.ticks - last, self.ticks
            lat = self.ctx.stats.latency.summary()
            timing, read = self.fuser.input_timing.since(read), self.fuser.input_timing.copy()
            self.ctx.log.info(
                "fusing",
                extra={
                    "fields": {
                        "rate_hz": round(n / REPORT_PERIOD_S, 1),
                        "users": ",".join(str(u) for u in sorted(self._user_pubs)) or "-",
                        "registered": self.fuser.registered,
                        "fuse_p99_ms": round(lat.get("p99", 0.0), 2),
                        "read_ahead_ms": round(timing.mean_ahead_ms(), 1),
                        "delay_ms": round(self.delay.current_ns / 1e6, 1),
                    }
                },
            )
            if timing.past_cap > 0.1 * timing.samples:
                self.ctx.log.warning(
                    "inputs arrive later than the delay allows: %d of %d reads were past "
                    "max_extrapolation_s (mean %.0f ms ahead of the newest frame) at a delay "
                    "of %.0f ms; raise --delay-max (%.0f ms)",
                    timing.past_cap,
                    timing.samples,
                    timing.mean_ahead_ms(),
                    self.delay.current_ns / 1e6,
                    self.fuser.settings.delay_max_s * 1e3,
                )

    # -- queries ----------------------------------------------------------------------------

    async def answer_frame(self, _q: QueryRequest) -> list[tuple[str, bytes]]:
        if self._frame_payload is None or not self.active:
            return []
        return [(self.ctx.keys.fused_frame(), self._frame_payload)]

    async def answer_users(self, q: QueryRequest) -> list[tuple[str, bytes]]:
        asked = zenoh.KeyExpr(q.key_expr)
        replies = []
        for uid, payload in sorted(self._user_payloads.items()):
            key = self.ctx.keys.fused_user(str(uid))
            if zenoh.KeyExpr(key).intersects(asked):
                replies.append((key, payload))
        return replies


async def _mesh_clock(ctx: ServiceContext, cfg: FuserConfig) -> Callable[[], int]:
    """Mesh time: this host's clock when hosting the mesh clock, else the polled offset."""
    if cfg.clock:
        ctx.queryable(ctx.keys.clock(), clock_handler(ctx.keys))
        return time.time_ns
    sync = ClockSync(ctx.session, ctx.keys, ClockPoll(period_s=cfg.clock_period_s, samples=8))
    sync.add_clock(HOST_CLOCK, time.time_ns)
    ctx.spawn(sync.run(), "clock-sync")
    ctx.log.info("waiting for the mesh clock", extra={"fields": {"key": ctx.keys.clock()}})
    await sync.synced.wait()
    return lambda: sync.to_mesh(HOST_CLOCK, time.time_ns())


async def main(ctx: ServiceContext, cfg: FuserConfig) -> None:
    # Subscribers first, so nothing published while the rest starts is missed.
    frames = ctx.subscribe(ctx.keys.sensor_rated(cfg.sensor_filter), maxlen=FRAME_BUFFER)
    regs = AsyncSubscriber(ctx.session, ctx.keys.registration("*"), maxlen=256, latched=True)
    ctx.on_close(regs.close)
    ctx.stats.gauge("dropped", lambda: regs.dropped)
    configs = ctx.subscribe(ctx.keys.config(SERVICE), maxlen=16)
    now_ns = await _mesh_clock(ctx, cfg)
    election = FuserElection(ctx.session, ctx.keys, max(now_ns(), 0), ctx.instance)
    ctx.on_close(election.close)
    svc = FuserService(ctx, cfg, now_ns, election)
    ctx.queryable(ctx.keys.config(SERVICE), svc.answer_config)
    ctx.queryable(ctx.keys.fused_frame(), svc.answer_frame)
    ctx.queryable(ctx.keys.fused_user("*"), svc.answer_users)
    svc.markers.start(cfg.sensor_filter)
    active_frames = AsyncSubscriber(ctx.session, ctx.keys.fused_frame(), maxlen=8)
    ctx.on_close(active_frames.close)
    ctx.spawn(svc.follow_active(active_frames), "follow-active")
    await election.settle()  # an older fuser found first: this one starts as a standby
    known = await svc.query_registrations()
    ctx.spawn(svc.registrations(regs), "registrations")
    ctx.spawn(svc.config_puts(configs), "config")
    ctx.spawn(svc.output(), "output")
    ctx.spawn(svc.report(), "report")
    s = svc.fuser.settings
    ctx.log.info(
        "serving",
        extra={
            "fields": {
                "rate_hz": s.rate_hz,
                "delay_ms": round(s.delay_s * 1e3, 1),
                "data_model": s.data_model,
                "approach": s.approach,
                "sensors": cfg.sensor_filter,
                "clock": "hosting" if cfg.clock else "polling",
                "registrations": known,
                "role": "active" if election.active else "standby",
            }
        },
    )
    await svc.consume(frames)


# -- configuration from the command line ------------------------------------------------------


#: A settings unit -> the flag's metavar (a flag drops the unit from the name: ``--rate``).
_METAVARS = {"hz": "HZ", "s": "S", "m": "M"}


def _flag(f: dataclasses.Field) -> str:
    """``rate_hz`` -> ``--rate``, ``data_model`` -> ``--data-model``, ``max_speed_m_s`` (a
    filter, no unit declared) -> ``--max-speed-m-s``."""
    unit = setting_unit(f)
    name = f.name.removesuffix(f"_{unit}") if unit else f.name
    return "--" + name.replace("_", "-")


def _shown(v: Any) -> str:
    """A default as the help shows it: numbers with %g, tuples comma-separated."""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple):
        return ",".join(_shown(x) for x in v)
    return str(v)


def _add_setting(group, f: dataclasses.Field, default: Any, dest: str) -> None:
    """One flag of a settings field: its type from the default, its help from the field."""
    import argparse

    help = f"{setting_help(f)} ({_shown(default)})".lstrip()
    if isinstance(default, bool):
        group.add_argument(
            _flag(f), dest=dest, action=argparse.BooleanOptionalAction, default=None, help=help
        )
        return
    metavar = _METAVARS.get(setting_unit(f), "X")
    if isinstance(default, tuple):
        typ, metavar = str, ",".join([metavar] * len(default))  # comma-separated
    elif isinstance(default, str):
        typ, metavar = str, None
    else:
        typ = type(default)
    group.add_argument(_flag(f), dest=dest, type=typ, metavar=metavar, help=help)


def build(args) -> partial:
    from fusionkit.mesh.config import ConfigError, load_config

    flags = {f.name: getattr(args, f.name, None) for f in SETTINGS_FIELDS if f.name != "filters"}
    flags.update(sensor_filter=args.sensors, clock=args.clock, clock_period_s=args.clock_period)
    flags.update(rigid_file=getattr(args, "rigid_file", None))
    given = {
        f.name: getattr(args, f"filter_{f.name}")
        for f in dataclasses.fields(FilterSettings)
        if getattr(args, f"filter_{f.name}", None) is not None
    }
    cfg = load_config(FuserConfig, file=args.config, env=os.environ, flags=flags)
    if given:  # filter flags win over the file's and the environment's, one by one
        try:
            cfg = dataclasses.replace(cfg, filters={**(cfg.filters or {}), **given})
        except ValueError as exc:
            raise ConfigError(f"FuserConfig: {exc}") from None
    return partial(main, cfg=cfg)


def add_arguments(parser) -> None:
    d = FuserSettings()
    g = config_group(parser, "fuser (defaults: the fusion core's)")
    for f in dataclasses.fields(FuserSettings):
        if f.name != "filters":
            _add_setting(g, f, getattr(d, f.name), f.name)
    g.add_argument("--sensors", help="which sensors: an id or '*' (all)")
    g.add_argument(
        "--no-clock",
        dest="clock",
        action="store_const",
        const=False,
        help="do not host the mesh clock; poll it (fusionkit up, compose: mesh-clock hosts it)",
    )
    g.add_argument("--clock-period", type=float, metavar="S", help="clock poll period (10)")
    g.add_argument(
        "--rigid-file", metavar="FILE.toml", help="rigid-body definitions (beside the registration)"
    )
    f = parser.add_argument_group("fuser filters (FilterSettings; also `filters` in --config)")
    for field in dataclasses.fields(FilterSettings):
        _add_setting(f, field, getattr(d.filters, field.name), f"filter_{field.name}")
