"""The error-predict coroutine: heuristics -> ONNX model -> rated frames (see the package doc).

The loop decodes, hands frames to the rating thread (``worker``) and publishes what it rated."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from fusionkit.errormodel.onnx_model import ErrorModel, ModelRefused
from fusionkit.errormodel.rating import rate_frame
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.mesh.bridge import LatchedPublisher, Received
from fusionkit.mesh.buffer import DropOldestBuffer
from fusionkit.mesh.clock import ClockPoll, ClockSync
from fusionkit.mesh.config import bind_config, config_group
from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import (
    BodyFrameMsg,
    MessageError,
    ModelInfoMsg,
    ModelStatusMsg,
    ModelSwapMsg,
    RatedFrameMsg,
)
from fusionkit.mesh.service import ServiceContext

from .active import active_model_file, save_active, saved_active, set_aside
from .models import (
    Candidate,
    ModelSlot,
    Serving,
    load_candidate,
    models_dir_from,
    read_candidate,
)
from .worker import RatingWorker, WorkerFailed

SERVICE = "error-predict"
HOST_CLOCK = "host"
#: Frames that may wait for the rating thread, and rated frames for the loop to publish: about
#: a quarter second of 4 sensors at 30 fps, which bounds how stale a rated frame can get when
#: rating falls behind; beyond it the oldest is dropped (counted in ``dropped``).
RATING_QUEUE = 32
#: A frame that waited longer than this for the rating thread is skipped, not rated (counted
#: in ``frames_stale``): the fuser reads each sensor 35 ms behind its ticks, extrapolates at
#: most 0.1 s past a sensor's newest frame and drops a sensor silent for 0.5 s, so a frame
#: rated later only makes it extrapolate, and rating it takes the CPU the fresh frames need.
#: When the machine cannot rate every frame, the rated stream thins out but stays fresh (the
#: queue bounds the wait only at full speed: 32 frames are 1 s at 30 frames/s).
MAX_WAIT_S = 0.2


@dataclass(frozen=True)
class PredictConfig:
    """error-predict options (``--config`` JSON, ``FUSIONKIT_<NAME>`` env, flags)."""

    sensor_filter: str = "*"  # which sensors to rate (env FUSIONKIT_SENSOR_FILTER)
    model: str = "error-boosting.onnx"
    models_dir: str | None = None
    clock_period_s: float = 10.0

    def __post_init__(self) -> None:
        if self.sensor_filter != "*":
            validate_id("sensor_filter", self.sensor_filter)


def _info(ctx: ServiceContext, model: ErrorModel) -> ModelInfoMsg:
    """What the service answers about ``model``, going live now."""
    i = model.info
    return ModelInfoMsg(
        name=i.name,
        kind=i.kind,
        version=i.version,
        sha256=i.sha256,
        feature_names=tuple(i.feature_names),
        metrics=dict(i.metrics),
        source=i.source[-200:],
        t_loaded_ns=time.time_ns(),
        service=ctx.name,
        instance=ctx.instance,
    )


class Swapper:
    """Takes swap requests from the mesh, one at a time, and reports each outcome.

    ``last`` is the encoded status a query of ``{p}/models/error/status`` gets: the last swap's
    outcome (also put on the latched key), or before any swap the model loaded at start (only
    answered, never put: ``fusionkit model swap`` waits on the latched key for its own swap).
    """

    def __init__(
        self,
        ctx: ServiceContext,
        slot: ModelSlot,
        models_dir,
        status: LatchedPublisher,
        first: Candidate,
        keep: Path | None = None,
    ):
        self.ctx, self.slot, self.models_dir, self.status = ctx, slot, models_dir, status
        self.keep = keep  # where an accepted model is saved for the next start (None: nowhere)
        i = slot.current.info
        started = f"serving {i.name} {i.version} ({i.kind}) from {first.label} since start"
        self.last = self._status(True, first.label, f"{started} (no swap yet)")

    def _status(self, accepted: bool, candidate: str, message: str) -> bytes:
        return ModelStatusMsg(
            accepted=accepted,
            candidate=candidate[-200:],
            message=message,
            t_ns=time.time_ns(),
            serving=self.slot.current.info,
            service=self.ctx.name,
            instance=self.ctx.instance,
        ).encode()

    def _report(self, accepted: bool, candidate: str, message: str) -> None:
        (self.ctx.log.info if accepted else self.ctx.log.warning)("model %s", message)
        self.ctx.stats.count("model_swaps" if accepted else "model_refusals")
        self.last = self._status(accepted, candidate, message)
        self.status.put(self.last)

    async def answer_status(self, _q) -> list[tuple[str, bytes]]:
        """A plain get of the latched status key answers too (as every latched key does)."""
        return [(self.ctx.keys.model_status(), self.last)]

    async def offer(self, candidate: Candidate) -> None:
        try:
            serving = await self.slot.swap(candidate)
        except ModelRefused as exc:
            self._report(False, candidate.label, f"refused {candidate.label}: {exc}")
            return
        i = serving.info
        self._report(
            True, candidate.label, f"serving {i.name} {i.version} ({i.kind}) from {candidate.label}"
        )
        if self.keep is not None:
            try:
                await asyncio.to_thread(save_active, self.keep, candidate)
            except OSError as exc:  # serving goes on; only the next start would not have it
                self.ctx.log.error(
                    "could not save the model to %s (%s): a restart would serve --model again",
                    self.keep,
                    exc.strerror or exc,
                )

    async def from_uploads(self) -> None:
        sub = self.ctx.subscribe(self.ctx.keys.model_upload(), maxlen=4)
        async for r in sub:
            self.ctx.stats.count("messages_in")
            name = (r.attachment or b"upload").decode(errors="replace")[:120]
            await self.offer(Candidate(r.payload, f"upload {name}"))

    async def from_swap_requests(self) -> None:
        sub = self.ctx.subscribe(self.ctx.keys.model_swap(), maxlen=4)
        async for _r, req in self.ctx.decoded(sub, ModelSwapMsg.decode):
            try:
                candidate = await asyncio.to_thread(read_candidate, self.models_dir, req.path)
            except ModelRefused as exc:
                self._report(False, req.path, f"refused {req.path}: {exc}")
                continue
            await self.offer(candidate)


async def main(ctx: ServiceContext, cfg: PredictConfig) -> None:
    models_dir = models_dir_from(cfg.models_dir)
    keep = active_model_file(ctx.instance)
    first, model = await _first_model(ctx, models_dir, cfg.model, keep)
    describe = partial(_info, ctx)
    slot = ModelSlot(Serving(model, describe(model)), describe)
    ctx.on_close(slot.close)
    status = LatchedPublisher(ctx.session, ctx.keys.model_status())
    ctx.on_close(status.close)
    swapper = Swapper(ctx, slot, models_dir, status, first, keep)
    info = slot.current.info
    ctx.log.info(
        "serving",
        extra={
            "fields": {
                "model": info.name,
                "version": info.version,
                "sha256": info.sha256[:12],
                "sensors": cfg.sensor_filter,
            }
        },
    )

    async def answer_model(_q):
        return [(ctx.keys.model_active(), slot.current.info.encode())]

    ctx.queryable(ctx.keys.model_active(), answer_model)
    ctx.queryable(ctx.keys.model_status(), swapper.answer_status)
    ctx.spawn(swapper.from_uploads(), "uploads")
    ctx.spawn(swapper.from_swap_requests(), "swap-requests")
    sync = ClockSync(ctx.session, ctx.keys, ClockPoll(period_s=cfg.clock_period_s, samples=8))
    sync.add_clock(HOST_CLOCK, time.time_ns)
    ctx.spawn(sync.run(), "clock-sync")

    rate = partial(_rate, HeuristicsTracker(), slot, sync)
    worker = RatingWorker(rate, DropOldestBuffer(RATING_QUEUE), maxlen=RATING_QUEUE)
    ctx.stats.gauge("dropped", lambda: worker.dropped + worker.results.dropped)
    worker.start()
    ctx.on_close(worker.close)
    ctx.spawn(_publish(ctx, worker.results), "publish-rated")
    sub = ctx.subscribe(ctx.keys.sensor_bodies(cfg.sensor_filter))
    async for r, msg in ctx.decoded(sub, BodyFrameMsg.decode):
        worker.submit((r, msg))


async def _first_model(
    ctx: ServiceContext, models_dir: Path, configured: str, keep: Path
) -> tuple[Candidate, ErrorModel]:
    """The model to serve at start: the one saved at the last accepted swap (``keep``), else
    ``--model``. A saved one that no longer validates is set aside and said."""
    try:
        saved = await asyncio.to_thread(saved_active, keep)
        if saved is not None:
            model = await asyncio.to_thread(load_candidate, saved)
            ctx.log.info("serving the model of the last swap before the restart: %s", saved.label)
            return saved, model
    except (ModelRefused, OSError) as exc:
        why = str(exc)
        try:
            aside = await asyncio.to_thread(set_aside, keep)
            where = f"moved it to {aside}"
        except OSError as err:
            where = f"could not move it aside ({err.strerror or err})"
        ctx.log.error("the saved model %s is refused (%s); %s; serving --model", keep, why, where)
    first = await asyncio.to_thread(read_candidate, models_dir, configured)
    return first, await asyncio.to_thread(load_candidate, first)


@dataclass(frozen=True)
class Rated:
    """A frame's outcome, from the rating thread to the loop: the payload or why there is none."""

    received: Received
    sensor_id: str
    payload: bytes | None
    problem: str | None = None
    stale: bool = False  # skipped: it waited longer than MAX_WAIT_S


def _rate(
    tracker: HeuristicsTracker,
    slot: ModelSlot,
    sync: ClockSync,
    item: tuple[Received, object],
    *,
    max_wait_s: float | None = MAX_WAIT_S,
) -> Rated:
    """The rating thread's work on one frame: heuristics, the model, the encoded RatedFrameMsg;
    nothing (``stale``) for a frame received more than ``max_wait_s`` ago (None: no bound).

    ``slot.current`` is read once per frame: a swap (one assignment on the loop) takes effect
    between two frames, and a frame is rated by exactly one model, named in its message.
    """
    r, msg = item
    frame = msg.frame
    if max_wait_s is not None and time.time_ns() - r.t_received_ns > max_wait_s * 1e9:
        return Rated(r, frame.sensor_id, None, stale=True)
    serving = slot.current
    try:
        errors = rate_frame(tracker, serving.model, frame)
    except Exception as exc:  # any frame the heuristics or the model choke on: counted, dropped
        return Rated(
            r,
            frame.sensor_id,
            None,
            f"could not rate {frame.sensor_id} seq {frame.seq}: {type(exc).__name__}: {exc}",
        )
    t_rated = sync.to_mesh(HOST_CLOCK, time.time_ns()) if sync.synced.is_set() else None
    out = RatedFrameMsg(
        frame=frame,
        errors_cm=errors,
        model=serving.info.ref(),
        t_sent_ns=msg.t_sent_ns,
        t_rated_ns=t_rated,
    )
    try:
        return Rated(r, frame.sensor_id, out.encode())
    except MessageError as exc:
        return Rated(r, frame.sensor_id, None, f"rated frame refused by its schema: {exc}")


async def _publish(ctx: ServiceContext, results: DropOldestBuffer) -> None:
    """Loop side: publish each rated frame on its sensor's key, in the order rated."""
    pubs: dict[str, object] = {}
    while True:
        rated = await results.get()
        if isinstance(rated, WorkerFailed):
            raise rated.error
        if rated.stale:
            ctx.stats.count("frames_stale")  # the CPU could not rate it in time
            continue
        if rated.payload is None:
            ctx.stats.count("errors")
            ctx.log.warning("%s", rated.problem)
            continue
        pub = pubs.get(rated.sensor_id)
        if pub is None:
            pub = pubs[rated.sensor_id] = ctx.publisher(ctx.keys.sensor_rated(rated.sensor_id))
        pub.put(rated.payload)
        ctx.stats.count("messages_out")
        ctx.stats.latency.add_ns(time.time_ns() - rated.received.t_received_ns)


def build(args) -> partial:

    flags = {
        "sensor_filter": args.sensors,
        "model": args.model,
        "models_dir": args.models_dir,
        "clock_period_s": args.clock_period,
    }
    return bind_config(main, PredictConfig, args, flags)


def add_arguments(parser) -> None:
    g = config_group(parser, "error-predict")
    g.add_argument("--sensors", help="which sensors: an id or '*' (all)")
    g.add_argument("--model", help="model file in the models directory (error-boosting.onnx)")
    g.add_argument("--models-dir", help="the models directory (default: the shipped models)")
    g.add_argument("--clock-period", type=float, metavar="S", help="clock poll period (10)")
