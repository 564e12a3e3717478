"""The marker-extract coroutine (see the package docstring).

The loop decodes image frames and keeps the newest per sensor (drop-old, counted); one worker
thread runs the marker core on them (``fusionkit.markers.detect``) and the loop publishes the
candidates. Intrinsics come from each sensor's info queryable, asked when its first frame
arrives (and again at most every ``info_retry_s`` until it answers).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from functools import partial

import numpy as np
import zenoh

from fusionkit.frames import Intrinsics
from fusionkit.markers.corona import CoronaParams
from fusionkit.markers.detect import DetectParams, MarkerCandidates, detect_markers
from fusionkit.markers.extract import IR_FULL_SCALE, ExtractParams, amplified_binary
from fusionkit.markers.mask import MaskLearner, MaskRegion, keep_image
from fusionkit.mesh.buffer import LatestPerKey
from fusionkit.mesh.config import bind_config, config_group
from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import MessageError, SensorInfoMsg
from fusionkit.mesh.messages.images import ImageFrameMsg
from fusionkit.mesh.messages.markers import MarkerFrameMsg, MarkerMaskMsg
from fusionkit.mesh.queries import aget
from fusionkit.mesh.service import ServiceContext
from fusionkit.mesh.workers import MAX_WORKER_NICE, low_priority_executor

SERVICE = "marker-extract"


@dataclass(frozen=True)
class ExtractConfig:
    """marker-extract options (``--config`` JSON, ``FUSIONKIT_<NAME>`` env, flags).

    mask_regions: manual mask rectangles [x0, y0, x1, y1] px (the same for every sensor);
    learn_mask_frames: learn the automatic mask from each sensor's first N frames (no marker
    may be in view then; 0: none).
    """

    sensor_filter: str = "*"
    gain: float = 1.0
    threshold: int = 128
    min_area_px: int = 1
    max_area_px: int = 1500
    min_circularity: float = 0.45
    marker_diameters_m: tuple[float, float] = (0.01, 0.025)
    marker_radius_m: float | None = None
    mask_regions: tuple[tuple[int, int, int, int], ...] = ()
    learn_mask_frames: int = 0
    info_retry_s: float = 1.0
    info_timeout_s: float = 2.0
    #: How much nicer (0..19) than the service its worker thread runs: the extraction yields
    #: the CPU to the rest of the mesh, the loop (signals, queries, stats) does not
    worker_nice: int = 0

    def __post_init__(self) -> None:
        if self.sensor_filter != "*":
            validate_id("sensor_filter", self.sensor_filter)
        if self.learn_mask_frames < 0:
            raise ValueError(f"learn_mask_frames: must be >= 0, got {self.learn_mask_frames}")
        if not 0 <= self.worker_nice <= MAX_WORKER_NICE:
            raise ValueError(f"worker_nice: must be 0..{MAX_WORKER_NICE}, got {self.worker_nice}")
        for r in self.mask_regions:
            MaskRegion(*r)  # ValueError naming the region
        self.detect_params()  # the core's own checks, at start

    def detect_params(self) -> DetectParams:
        """The marker core's parameters from these options."""
        return DetectParams(
            ExtractParams(
                gain=self.gain,
                threshold=self.threshold,
                min_area_px=self.min_area_px,
                max_area_px=self.max_area_px,
                min_circularity=self.min_circularity,
            ),
            CoronaParams(
                marker_diameters_m=tuple(self.marker_diameters_m),  # type: ignore[arg-type]
                marker_radius_m=self.marker_radius_m,
            ),
        )


@dataclass
class _Sensor:
    """What the service knows of one sensor. learner: the mask being learned (its frames up to
    learn_frames), None when none is; learned: the automatic mask; keep: what extraction uses."""

    intrinsics: Intrinsics | None = None
    asked_at: float = -1e9
    asking: bool = False
    learner: MaskLearner | None = None
    learn_frames: int = 0
    learned: np.ndarray | None = None
    keep: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        assert self.intrinsics is not None
        return (self.intrinsics.height, self.intrinsics.width)


class Extractor:
    """Latest frame per sensor -> the marker core in one worker thread -> published markers."""

    def __init__(self, ctx: ServiceContext, cfg: ExtractConfig):
        self.ctx, self.cfg = ctx, cfg
        self.params = cfg.detect_params()
        self.sensors: dict[str, _Sensor] = {}
        self.pending: LatestPerKey[str, ImageFrameMsg] = LatestPerKey()  # one per sensor
        self.pubs: dict[str, object] = {}
        self.latest: dict[str, ImageFrameMsg] = {}  # the last frame extracted, per sensor
        self.worker = low_priority_executor(cfg.worker_nice, "extract")
        ctx.on_close(lambda: self.worker.shutdown(wait=False, cancel_futures=True))

    def sensor(self, sid: str) -> _Sensor:
        s = self.sensors.get(sid)
        if s is None:
            s = self.sensors[sid] = _Sensor()
        return s

    def learn(self, s: _Sensor, frames: int) -> None:
        """Learn the sensor's automatic mask afresh from its next ``frames`` frames."""
        s.learner, s.learn_frames = MaskLearner(s.shape, self.params.extract), frames

    def clear(self, s: _Sensor) -> None:
        """Drop the learned mask (and any learning); the manual regions stay."""
        s.learner, s.learned = None, None
        s.keep = keep_image(s.shape, self._regions())

    def state(self, sid: str, s: _Sensor) -> MarkerMaskMsg:
        left = s.learn_frames - s.learner.frames if s.learner is not None else 0
        masked = 0 if s.keep is None else int((s.keep == 0).sum())
        return MarkerMaskMsg("state", sid, left, masked, len(self.cfg.mask_regions))

    async def answer_mask(self, q) -> list[tuple[str, bytes]]:
        """``{p}/markers/mask``: a MarkerMaskMsg command (learn / clear) for one sensor or all,
        then every sensor's state; no payload: the state only. A bad one raises (reply_err)."""
        if q.payload:
            cmd = MarkerMaskMsg.decode(q.payload)
            chosen = [
                (sid, s)
                for sid, s in self.sensors.items()
                if s.intrinsics is not None and cmd.sensor in ("*", sid)
            ]
            if cmd.action != "state" and not chosen and cmd.sensor != "*":
                raise ValueError(f"sensor {cmd.sensor!r}: no frames from it here yet")
            for _sid, s in chosen:
                if cmd.action == "learn":
                    self.learn(s, cmd.frames)
                elif cmd.action == "clear":
                    self.clear(s)
            if cmd.action != "state":
                self.ctx.stats.count("mask_commands")
                self.ctx.log.info("mask %s for %s", cmd.action, cmd.sensor)
        key = self.ctx.keys.markers_mask()
        return [
            (key, self.state(sid, s).encode())
            for sid, s in self.sensors.items()
            if s.intrinsics is not None
        ]

    async def ask_info(self, sid: str, s: _Sensor) -> None:
        """Query the sensor's info for its intrinsics (one query in flight per sensor)."""
        s.asking, s.asked_at = True, time.monotonic()
        try:
            key = self.ctx.keys.sensor_info(sid)
            for reply in await aget(self.ctx.session, key, timeout_s=self.cfg.info_timeout_s):
                if not reply.ok:
                    continue
                try:
                    info = SensorInfoMsg.decode(reply.payload).info
                except MessageError as exc:
                    self.ctx.stats.count("decode_errors")
                    self.ctx.log.warning("bad sensor info from %s: %s", reply.key, exc)
                    continue
                s.intrinsics = info.intrinsics
                s.keep = keep_image(s.shape, self._regions())
                if self.cfg.learn_mask_frames:
                    self.learn(s, self.cfg.learn_mask_frames)
                self.ctx.log.info("intrinsics of %s: %dx%d", sid, s.shape[1], s.shape[0])
                return
        finally:
            s.asking = False

    def _regions(self) -> tuple[MaskRegion, ...]:
        return tuple(MaskRegion(*r) for r in self.cfg.mask_regions)

    def offer(self, frame: ImageFrameMsg) -> None:
        """A decoded frame from the loop: checked, then the newest of its sensor waits."""
        s = self.sensor(frame.sensor_id)
        intr = s.intrinsics
        if intr is None:
            self.ctx.stats.count("frames_no_intrinsics")
            if not s.asking and time.monotonic() - s.asked_at >= self.cfg.info_retry_s:
                self.ctx.spawn(self.ask_info(frame.sensor_id, s), f"info-{frame.sensor_id}")
            return
        if frame.shape != (intr.height, intr.width):
            self.ctx.stats.count("frames_wrong_size")
            self.ctx.log.warning(
                "dropped a %dx%d frame of %s: its sensor's images are %dx%d",
                frame.shape[1],
                frame.shape[0],
                frame.sensor_id,
                intr.width,
                intr.height,
            )
            return
        if self.pending.put(frame.sensor_id, frame):
            self.ctx.stats.count("frames_dropped")  # the worker is behind: keep the newest

    def _work(
        self,
        frame: ImageFrameMsg,
        intr: Intrinsics,
        learner: MaskLearner | None,
        keep: np.ndarray | None,
    ) -> MarkerCandidates | MaskLearner:
        """Worker thread: add the frame to the mask being learned, or extract its markers.
        Only reads the service's state (the loop applies what comes back)."""
        if learner is not None:
            learner.add(frame.ir)
            return learner
        return detect_markers(frame.ir, frame.depth, intr, self.params, keep)

    async def run(self) -> None:
        """Take the waiting frames (oldest sensor first) through the worker and publish."""
        while True:
            sid, frame = await self.pending.get()
            s = self.sensors[sid]
            assert s.intrinsics is not None
            t0 = time.perf_counter()
            learner = s.learner
            try:
                found = await asyncio.get_running_loop().run_in_executor(
                    self.worker, self._work, frame, s.intrinsics, learner, s.keep
                )
            except Exception as exc:  # a frame the core fails on: counted, never fatal
                self.ctx.stats.count("frames_refused")
                self.ctx.log.warning("could not extract %s seq %d: %s", sid, frame.seq, exc)
                continue
            self.ctx.stats.latency.add_ns(int((time.perf_counter() - t0) * 1e9))
            if isinstance(found, MaskLearner):
                self.ctx.stats.count("mask_frames")
                # done, unless a command replaced or cleared this learning meanwhile
                if s.learner is found and found.frames >= s.learn_frames:
                    s.learned, s.learner = found.mask(), None
                    s.keep = keep_image(s.shape, self._regions(), s.learned)
                    self.ctx.log.info(
                        "learned the mask of %s: %d pixels", sid, int(s.learned.sum())
                    )
                continue
            self.latest[sid] = frame
            self.publish(frame, found)

    def _debug_image(self, frame: ImageFrameMsg, keep: np.ndarray | None) -> bytes:
        """Worker thread: the frame as the extraction saw it (thresholded, masked: 0 / 8191)."""
        binary = amplified_binary(np.asarray(frame.ir), self.params.extract, keep)
        seen = np.where(binary > 0, IR_FULL_SCALE, 0).astype(np.uint16)
        depth = np.asarray(frame.depth)
        return ImageFrameMsg(frame.sensor_id, frame.seq, frame.t_capture_ns, seen, depth).encode()

    async def answer_debug(self, q) -> list[tuple[str, bytes]]:
        """``{p}/markers/debug/{sensor}``: each asked sensor's last frame, thresholded and
        masked (computed on request only)."""
        asked = zenoh.KeyExpr(q.key_expr)
        out = []
        for sid, frame in list(self.latest.items()):
            key = self.ctx.keys.markers_debug(sid)
            if zenoh.KeyExpr(key).intersects(asked):
                keep = self.sensors[sid].keep
                out.append((key, await asyncio.to_thread(self._debug_image, frame, keep)))
        return out

    def publish(self, frame: ImageFrameMsg, found: MarkerCandidates) -> None:
        msg = MarkerFrameMsg(
            frame.sensor_id,
            frame.seq,
            frame.t_capture_ns,
            found.positions,
            found.errors_cm,
            found.uv,
            found.area,
            found.samples,
            t_sent_ns=frame.t_capture_ns,
        )
        pub = self.pubs.get(frame.sensor_id)
        if pub is None:
            pub = self.pubs[frame.sensor_id] = self.ctx.publisher(
                self.ctx.keys.sensor_markers(frame.sensor_id)
            )
        pub.put(msg.encode())  # type: ignore[attr-defined]
        self.ctx.stats.count("frames_out")
        self.ctx.stats.count("markers_out", len(found))
        for reason, n in found.rejected.items():
            if n:
                self.ctx.stats.count(f"rejected_{reason}", n)


async def main(ctx: ServiceContext, cfg: ExtractConfig) -> None:
    ex = Extractor(ctx, cfg)
    ctx.queryable(ctx.keys.markers_mask(), ex.answer_mask)
    ctx.queryable(ctx.keys.markers_debug("*"), ex.answer_debug)
    ctx.spawn(ex.run(), "extract")
    # a small drop-oldest buffer: frames are 850 kB each and only the newest one matters
    sub = ctx.subscribe(ctx.keys.sensor_images(cfg.sensor_filter), maxlen=8)
    ctx.log.info("extracting markers", extra={"fields": {"sensors": cfg.sensor_filter}})
    async for _r, frame in ctx.decoded(sub, ImageFrameMsg.decode):
        ctx.stats.count("frames_in")
        ex.offer(frame)


def build(args) -> partial:
    """``main`` bound to the ExtractConfig from file, env and flags."""
    return bind_config(
        main,
        ExtractConfig,
        args,
        {
            "sensor_filter": args.sensors,
            "threshold": args.threshold,
            "learn_mask_frames": args.learn_mask_frames,
            "marker_radius_m": args.marker_radius,
            "worker_nice": args.worker_nice,
        },
    )


def add_arguments(parser) -> None:
    g = config_group(parser, "marker-extract")
    g.add_argument("--sensors", help="which sensors: an id or '*' (all)")
    g.add_argument("--threshold", type=int, help="IR threshold 1..255 after amplification (128)")
    learn = "learn the stray-reflection mask from each sensor's first N frames (0)"
    g.add_argument("--learn-mask-frames", type=int, metavar="N", help=learn)
    g.add_argument("--marker-radius", type=float, metavar="M", help="markers' radius (m)")
    nice = "extract on a thread N nicer than the service (0..19; 0)"
    g.add_argument("--worker-nice", type=int, metavar="N", help=nice)
