"""The kinect-capture coroutine: pace the source, stamp mesh time, publish (see the package doc)."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import time
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import zenoh

from fusionkit.capture import (
    CapturedFrame,
    CapturedImages,
    CapturedTruth,
    CaptureSource,
    SimulatedRigSource,
    open_source,
)
from fusionkit.mesh.buffer import LatestPerKey
from fusionkit.mesh.clock import ClockPoll, ClockSync
from fusionkit.mesh.clock_cache import DEFAULT_MAX_AGE_S, ClockCache
from fusionkit.mesh.config import bind_config, config_group, state_dir
from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import BodyFrameMsg, SensorInfoMsg, TruthFrameMsg
from fusionkit.mesh.messages.images import ImageFrameMsg
from fusionkit.mesh.publishers import stream_publisher
from fusionkit.mesh.service import ServiceContext
from fusionkit.mesh.workers import MAX_WORKER_NICE, low_priority_executor
from fusionkit.sim.motion import MOTION_TYPES

SERVICE = "kinect-capture"
#: What a capture imports only once it runs: the simulator's random generators and the other
#: sources (imported when opened); a warm spare imports them all ahead, whichever its flags
#: open (fusionkit.mesh.entry).
SPARE_IMPORTS = (
    "numpy.random",
    "fusionkit.capture.replay",
    "fusionkit.capture.ntu",
    "fusionkit.capture.kinect_v2",
)
SOURCES = ("sim", "replay", "ntu", "kinect")
HOST_CLOCK = "host"

#: Start the simulated rig this far in the future, so the first clock sync is done by then.
_START_LEAD_S = 1.0
#: A given start time further in the past than this is not caught up with (ns): the simulated
#: scene is moved on unobserved (RigSimulator.skip, about 2 ms of CPU per second: 7 s for
#: this hour), so a restarted process rejoins its rig's scene.
_MAX_START_BEHIND_NS = 3_600_000_000_000


@dataclass(frozen=True)
class CaptureConfig:
    """kinect-capture options (``--config`` JSON, ``FUSIONKIT_<NAME>`` env, flags)."""

    source: str = "sim"
    sensors: int = 4
    people: int = 1
    motion: str = "natural"
    seed: int = 0
    sensor_id: tuple[str, ...] = ()
    recording: str | None = None
    speed: str = "1"
    loop: bool = False
    ntu: tuple[str, ...] = ()
    truth: bool = True
    #: sim: also publish every frame's IR + depth images on {p}/sensors/{sensor}/images (for
    #: marker-extract; 868 kB a frame, about 6 ms of CPU to render: off by default)
    images: bool = False
    #: publish the body frames (off: an instance that only renders images, beside one that
    #: publishes the bodies of the same rig: the rendering then never slows the bodies; it
    #: does not answer {p}/sensors/*/info then, the bodies instance does)
    bodies: bool = True
    #: sim: the host wall time (ns) the simulation starts at, so two instances of one rig (one
    #: for the bodies, one for the images) play the same people at the same moments; None: 1 s
    #: from now. One more than an hour in the past starts from now instead; one less is
    #: caught up with (the scene moved on unobserved: a restarted process rejoins its rig).
    start_wall_ns: int | None = None
    clock_period_s: float = 10.0
    clock_samples: int = 16
    #: Keep the measured clock offsets in ``{state dir}/kinect-capture-{instance}.clock.json``
    #: and, restarted within this many seconds, publish on them until the first poll
    #: (fusionkit.mesh.clock_cache); 0: no cache
    clock_cache_s: float = DEFAULT_MAX_AGE_S
    #: A paced frame whose publication is already this late (s) is skipped, not sent: a real
    #: Kinect's SDK hands a slow reader its newest frame, never one from a third of a second
    #: ago, and a frame later than the fuser's delay plus its extrapolation only costs the
    #: mesh work; still, each sensor sends a late frame when it sent nothing for this long
    #: (``LateFrames``: a loop that cannot keep real time sends fewer frames, never none).
    #: None: send every frame however late (a recording read for the record).
    max_lateness_s: float | None = 0.1
    #: How much nicer (0..19) than the service the image rendering thread runs: the images
    #: yield the CPU to the rest of the mesh, the loop (signals, clock, queries) does not
    worker_nice: int = 0

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if not 1 <= self.sensors <= 16:
            raise ValueError(f"sensors must be 1..16, got {self.sensors}")
        if not 1 <= self.people <= 6:
            raise ValueError(f"people must be 1..6, got {self.people}")
        if self.motion not in (*MOTION_TYPES, "mocap"):
            raise ValueError(f"motion must be one of {', '.join((*MOTION_TYPES, 'mocap'))}")
        if self.source == "replay" and not self.recording:
            raise ValueError("source replay needs --recording PATH")
        if self.source == "ntu" and not self.ntu:
            raise ValueError("source ntu needs at least one --ntu PATH")
        if self.images and self.source != "sim":
            raise ValueError(f"images: only the sim source renders images, not {self.source!r}")
        if not (self.bodies or self.images):
            raise ValueError("bodies: an instance without bodies (--no-bodies) needs --images")
        self.speed_factor()  # validates
        if self.max_lateness_s is not None and not 0 < self.max_lateness_s <= 60:
            raise ValueError(f"max_lateness_s must be in (0, 60] s, got {self.max_lateness_s!r}")
        if not 0 <= self.clock_cache_s <= 3600:
            raise ValueError(f"clock_cache_s must be in [0, 3600] s, got {self.clock_cache_s!r}")
        if not 0 <= self.worker_nice <= MAX_WORKER_NICE:
            raise ValueError(f"worker_nice must be 0..{MAX_WORKER_NICE}, got {self.worker_nice}")

    def speed_factor(self) -> float | None:
        """Replay speed: a factor > 0, or None for as fast as possible (``fast``)."""
        if self.speed == "fast":
            return None
        try:
            f = float(self.speed)
        except ValueError:
            raise ValueError(
                f"speed must be a factor like 1 or 0.5, or 'fast'; got {self.speed!r}"
            ) from None
        if not f > 0:
            raise ValueError(f"speed must be > 0, got {self.speed!r}")
        return f


def open_capture_source(cfg: CaptureConfig, start_wall_ns: int) -> CaptureSource:
    """The configured source (a CaptureSourceError says what a source needs to work)."""
    if cfg.source == "sim":
        from fusionkit.sim.rig import default_rig

        spec = default_rig(
            n_sensors=cfg.sensors, n_people=cfg.people, motion=cfg.motion, seed=cfg.seed
        )
        return open_source(
            "sim",
            spec=spec,
            start_wall_ns=start_wall_ns,
            sensor_ids=cfg.sensor_id or None,
            publish_truth=cfg.truth,
            images=cfg.images,
            bodies=cfg.bodies,
            catch_up=True,  # a restart of a running rig rejoins its scene
        )
    if cfg.source == "replay":
        return open_source(
            "replay",
            path=cfg.recording,
            start_wall_ns=start_wall_ns,
            speed=cfg.speed_factor(),
            loop=cfg.loop,
            sensor_ids=cfg.sensor_id or None,
            include_truth=cfg.truth,
        )
    if cfg.source == "ntu":
        return open_source(
            "ntu",
            paths=cfg.ntu,
            sensor_id=(cfg.sensor_id or ("ntu-1",))[0],
            start_wall_ns=start_wall_ns,
            speed=cfg.speed_factor(),
            loop=cfg.loop,
        )
    return open_source("kinect", sensor_id=(cfg.sensor_id or ("kinect-1",))[0])


def _info_handler(ctx: ServiceContext, source: CaptureSource, sync: ClockSync):
    infos = {i.sensor_id: i for i in source.sensors}

    async def answer(query) -> list[tuple[str, bytes]]:
        asked = zenoh.KeyExpr(query.key_expr)
        replies = []
        for sid, info in infos.items():
            key = ctx.keys.sensor_info(sid)
            if zenoh.KeyExpr(key).intersects(asked):
                replies.append((key, SensorInfoMsg(info=info, clock=sync.status(sid)).encode()))
        return replies

    return answer


async def _next_event(source: CaptureSource, events):
    if source.blocking:  # a real device read may wait for the next frame
        return await asyncio.to_thread(next, events, None)
    return next(events, None)


async def main(ctx: ServiceContext, cfg: CaptureConfig) -> None:
    now = time.time_ns()
    start_wall_ns = now + int(_START_LEAD_S * 1e9)
    if cfg.start_wall_ns is not None:
        if cfg.start_wall_ns >= now - _MAX_START_BEHIND_NS:
            start_wall_ns = cfg.start_wall_ns
        else:  # a restart long after the start: catching up would take minutes
            ctx.log.warning(
                "start_wall_ns is %.0f s in the past; starting from now",
                (now - cfg.start_wall_ns) / 1e9,
            )
    source = await asyncio.to_thread(open_capture_source, cfg, start_wall_ns)
    try:
        await _run(ctx, cfg, source, start_wall_ns)
    finally:
        source.close()


def clock_identities(
    cfg: CaptureConfig, source: CaptureSource, start_wall_ns: int, prefix: str
) -> dict[str, str]:
    """What decides each local clock of ``source``, for the clock cache: a simulated sensor's
    clock is the rig's (everything default_rig draws it from, and the start); every other
    source stamps with the host clock. Both are measured against the clock host of the mesh
    ``prefix``."""
    ids = {HOST_CLOCK: f"host clock, mesh {prefix}"}
    for info in source.sensors:
        sid = info.sensor_id
        if cfg.source == "sim":
            rig = (
                f"sim seed={cfg.seed} sensors={cfg.sensors} people={cfg.people} "
                f"motion={cfg.motion} start={start_wall_ns}"
            )
            ids[sid] = f"{rig} sensor={sid}, mesh {prefix}"
        else:
            ids[sid] = ids[HOST_CLOCK]
    return ids


def clock_cache_file(instance: str) -> Path:
    """Where capture instance ``instance`` keeps its clock offsets (the id checked)."""
    validate_id("instance", instance)
    return state_dir(os.environ) / f"{SERVICE}-{instance}.clock.json"


async def _run(
    ctx: ServiceContext, cfg: CaptureConfig, source: CaptureSource, start_wall_ns: int
) -> None:
    cache = None
    if cfg.clock_cache_s > 0:
        ids = clock_identities(cfg, source, start_wall_ns, ctx.keys.prefix)
        cache = ClockCache(clock_cache_file(ctx.instance), ids, cfg.clock_cache_s)
    sync = ClockSync(
        ctx.session,
        ctx.keys,
        ClockPoll(period_s=cfg.clock_period_s, samples=cfg.clock_samples),
        cache,
        ctx.log,
    )
    for info in source.sensors:
        sync.add_clock(info.sensor_id, source.local_clock(info.sensor_id))
    sync.add_clock(HOST_CLOCK, time.time_ns)
    assumed = sync.assume_cached()
    if assumed:
        ctx.log.info(
            "clock offsets from the cache until the first poll",
            extra={"fields": {"clocks": ",".join(assumed), "synced": sync.synced.is_set()}},
        )
    pubs = {i.sensor_id: ctx.publisher(ctx.keys.sensor_bodies(i.sensor_id)) for i in source.sensors}
    if isinstance(source, SimulatedRigSource):  # the scene it skipped, too far behind now
        ctx.stats.gauge("scene_skipped_ms", lambda: round(source.skipped_s * 1e3))
        ctx.stats.gauge("frames_skipped", lambda: source.frames_skipped)  # never made
    truth_pub = ctx.publisher(ctx.keys.truth_world()) if cfg.truth else None
    images = _ImagePublisher(ctx, cfg, sync, source) if cfg.images else None
    if cfg.bodies:
        # an images-only instance leaves the sensors' info to the one publishing their
        # bodies: one answer per sensor (marker-extract reads the intrinsics from it)
        ctx.queryable(ctx.keys.sensor_info("*"), _info_handler(ctx, source, sync))
    ctx.spawn(sync.run(), "clock-sync")
    ctx.log.info(
        "waiting for the mesh clock",
        extra={"fields": {"key": ctx.keys.clock(), "source": source.kind}},
    )
    await sync.synced.wait()
    sent: Counter[str] = Counter()
    ctx.log.info(
        "publishing",
        extra={"fields": {"sensors": ",".join(pubs), "offset_ms": _offsets_ms(sync, pubs)}},
    )
    ctx.spawn(_report_rates(ctx, sent), "rates")
    if images is not None:
        ctx.spawn(images.run(), "images")
    events = iter(source.events())
    late = LateFrames(cfg.max_lateness_s, keep_every_s=cfg.max_lateness_s or 0.0)
    while True:
        ev = await _next_event(source, events)
        if ev is None:
            ctx.log.info("source finished")
            return
        if ev.due_ns is not None:
            wait_ns = ev.due_ns - time.time_ns()
            # behind schedule, still give the loop a turn (clock polls, queries, signals)
            await asyncio.sleep(wait_ns / 1e9 if wait_ns > 0 else 0)
        now_ns = time.time_ns()
        if isinstance(ev, CapturedFrame) and late.skip(ev.frame.sensor_id, ev.due_ns, now_ns):
            ctx.stats.count("frames_stale")  # skipped: the CPU could not keep real time
            continue
        if isinstance(ev, CapturedImages):
            if images is not None:
                images.offer(ev)
            continue
        if isinstance(ev, CapturedFrame) and not cfg.bodies:
            continue
        if isinstance(ev, CapturedFrame):
            frame = ev.frame
            sid = frame.sensor_id
            stamped = dataclasses.replace(frame, t_capture_ns=sync.to_mesh(sid, frame.t_capture_ns))
            msg = BodyFrameMsg(frame=stamped, t_sent_ns=sync.to_mesh(HOST_CLOCK, now_ns))
            pubs[sid].put(msg.encode())
            late.sent(sid, now_ns)
            sent[sid] += 1
            ctx.stats.count("frames_out")
        elif isinstance(ev, CapturedTruth):
            if truth_pub is None:
                continue
            t = ev.frame
            truth = dataclasses.replace(t, t_ns=sync.to_mesh(HOST_CLOCK, t.t_ns))
            truth_pub.put(TruthFrameMsg(frame=truth).encode())
        ctx.stats.count("messages_out")
        if ev.due_ns is not None:
            ctx.stats.latency.add_ns(time.time_ns() - ev.due_ns)


class _ImagePublisher:
    """Images off the capture loop: the newest event per sensor waits (an older one is dropped,
    counted in ``images_dropped``); one worker thread (``worker_nice`` nicer than the loop)
    renders and encodes, the loop puts. An image already too late when its turn comes is
    skipped unrendered (``images_stale``), so rendering never holds up the body frames;
    each sensor still sends one a second when every one is late (``LateFrames``)."""

    def __init__(self, ctx: ServiceContext, cfg: CaptureConfig, sync: ClockSync, source):
        self.ctx, self.cfg, self.sync = ctx, cfg, sync
        self.pending: LatestPerKey[str, CapturedImages] = LatestPerKey()
        # rendering is the costly part: a loaded machine still gets an image a second
        self.late = LateFrames(cfg.max_lateness_s, keep_every_s=1.0)
        self.worker = low_priority_executor(cfg.worker_nice, "render")
        ctx.on_close(lambda: self.worker.shutdown(wait=False, cancel_futures=True))
        self.pubs = {}
        for i in source.sensors:
            pub = stream_publisher(
                ctx.session,
                ctx.keys.sensor_images(i.sensor_id),
                encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            )
            ctx.on_close(pub.undeclare)
            self.pubs[i.sensor_id] = pub

    def offer(self, ev: CapturedImages) -> None:
        if self.pending.put(ev.sensor_id, ev):
            self.ctx.stats.count("images_dropped")

    def _encode(self, ev: CapturedImages, t_capture: int, t_sent: int) -> bytes:
        ir, depth = ev.render()
        return ImageFrameMsg(ev.sensor_id, ev.seq, t_capture, ir, depth, t_sent).encode()

    async def run(self) -> None:
        while True:
            sid, ev = await self.pending.get()  # the sensor waiting longest
            now_ns = time.time_ns()
            if self.late.skip(sid, ev.due_ns, now_ns):
                self.ctx.stats.count("images_stale")
                continue
            t_capture = self.sync.to_mesh(sid, ev.t_capture_ns)
            t_sent = self.sync.to_mesh(HOST_CLOCK, now_ns)
            loop = asyncio.get_running_loop()
            payload = await loop.run_in_executor(self.worker, self._encode, ev, t_capture, t_sent)
            self.pubs[sid].put(payload)
            self.late.sent(sid, now_ns)
            self.ctx.stats.count("images_out")


def _stale(due_ns: int | None, now_ns: int, max_lateness_s: float | None) -> bool:
    """Whether a frame due at ``due_ns`` (host ns) is too late to send at ``now_ns``."""
    return (
        due_ns is not None and max_lateness_s is not None and now_ns - due_ns > max_lateness_s * 1e9
    )


class LateFrames:
    """Which late frames are skipped: one due more than ``max_lateness_s`` ago is, unless its
    sensor has sent nothing for ``keep_every_s``. A loop that keeps real time sends every
    frame; one that no longer can (a loaded machine) drops its backlog but still sends each
    sensor's newest frame at least every ``keep_every_s``, late, rather than none at all (a
    test's capture at load 6 skipped every frame for 20 s)."""

    def __init__(self, max_lateness_s: float | None, keep_every_s: float):
        self.max_lateness_s = max_lateness_s
        self._keep_ns = int(keep_every_s * 1e9)
        self._last_sent: dict[str, int] = {}  # sensor -> host ns of its last frame sent

    def skip(self, sensor_id: str, due_ns: int | None, now_ns: int) -> bool:
        if not _stale(due_ns, now_ns, self.max_lateness_s):
            return False
        last = self._last_sent.get(sensor_id)
        return last is not None and now_ns - last < self._keep_ns

    def sent(self, sensor_id: str, now_ns: int) -> None:
        self._last_sent[sensor_id] = now_ns


async def _report_rates(ctx: ServiceContext, sent: Counter[str], period_s: float = 10.0) -> None:
    """Log each sensor's frame rate every ``period_s``: what `fusionkit up` shows it is alive."""
    last = Counter(sent)
    while True:
        await asyncio.sleep(period_s)
        now = Counter(sent)
        rates = {sid: (now[sid] - last[sid]) / period_s for sid in sorted(now)}
        last = now
        lat = ctx.stats.latency.summary()
        ctx.log.info(
            "rates",
            extra={
                "fields": {
                    "fps": ",".join(f"{sid}:{r:.1f}" for sid, r in rates.items()),
                    "late_p99_ms": round(lat.get("p99", 0.0), 2),
                }
            },
        )


def _offsets_ms(sync: ClockSync, sensors) -> str:
    parts = []
    for sid in sensors:
        st = sync.status(sid)
        parts.append(f"{sid}:{st.offset_ns / 1e6:+.2f}" if st else f"{sid}:?")
    return ",".join(parts)


def build(args) -> partial:
    """``main`` bound to the CaptureConfig from file, env and flags."""

    flags = {
        "source": args.source,
        "sensors": args.sensors,
        "people": args.people,
        "motion": args.motion,
        "seed": args.seed,
        "sensor_id": tuple(args.sensor_id) if args.sensor_id else None,
        "recording": args.recording,
        "speed": args.speed,
        "loop": args.loop,
        "ntu": tuple(args.ntu) if args.ntu else None,
        "truth": args.truth,
        "images": args.images,
        "bodies": args.bodies,
        "start_wall_ns": args.start_at,
        "clock_period_s": args.clock_period,
        "clock_cache_s": args.clock_cache,
        "max_lateness_s": args.max_lateness,
        "worker_nice": args.worker_nice,
    }
    return bind_config(main, CaptureConfig, args, flags)


def add_arguments(parser) -> None:
    g = config_group(parser, "capture")
    g.add_argument("--source", choices=SOURCES, help="sim (default), replay, ntu or kinect")
    g.add_argument("--sensors", type=int, help="sim: sensors in the rig (4)")
    g.add_argument("--people", type=int, help="sim: people in the area (1)")
    g.add_argument("--motion", help="sim: motion type (natural)")
    g.add_argument("--seed", type=int, help="sim: seed (0)")
    g.add_argument(
        "--sensor-id",
        action="append",
        metavar="ID",
        help="sim/replay: publish only these sensors; ntu/kinect: the sensor's id",
    )
    g.add_argument("--recording", metavar="PATH", help="replay: the recording")
    g.add_argument("--speed", help="replay/ntu: speed factor, or 'fast' (1)")
    g.add_argument("--loop", action="store_const", const=True, help="replay/ntu: repeat")
    g.add_argument("--ntu", action="append", metavar="PATH", help="ntu: a .skeleton file")
    g.add_argument(
        "--no-truth",
        dest="truth",
        action="store_const",
        const=False,
        help="do not publish simulator truth",
    )
    g.add_argument(
        "--images",
        action="store_const",
        const=True,
        help="sim: also publish IR + depth images per frame (for marker-extract)",
    )
    g.add_argument(
        "--no-bodies",
        dest="bodies",
        action="store_const",
        const=False,
        help="do not publish body frames (an instance for the images only)",
    )
    g.add_argument(
        "--start-at",
        type=int,
        metavar="NS",
        help="sim: the wall time (ns) the rig starts at (two instances of one rig)",
    )
    g.add_argument("--clock-period", type=float, metavar="S", help="clock poll period (10)")
    g.add_argument(
        "--clock-cache",
        type=float,
        metavar="S",
        help="restarted within S s, publish on the cached clock offsets until the first poll (300)",
    )
    g.add_argument(
        "--no-clock-cache",
        action="store_true",
        help="keep no clock offsets across restarts (wait for the first poll)",
    )
    g.add_argument(
        "--max-lateness",
        type=float,
        metavar="S",
        help="skip a paced frame already this late instead of sending it (0.1)",
    )
    g.add_argument(
        "--worker-nice",
        type=int,
        metavar="N",
        help="images: render on a thread N nicer than the service (0..19; 0)",
    )
