"""The live mesh's pipeline in one process, over a stream of body frames already captured.

What ``fusionkit export RECORDING`` fuses a recording with: each body frame, in arrival order,
is rated as error-predict rates it (the heuristics, then the error model), goes to the
registrar core (a solve whenever its schedule says so, as the registrar service) and to the
Fuser core, which gets each sensor's registration by the placement rule (as the fuser
service) and fuses on the output ticks of :class:`~.schedule.TickSchedule`, its delay
(:class:`~.schedule.AdaptiveDelay`: ``delay_s``, more while frames arrived late) behind
them, through :func:`~.schedule.in_arrival_order` (the one offline tick driver). The stream
is read lazily; fused frames come out as their ticks pass.

Pure and synchronous: the caller reads the frames (e.g. ``fusionkit.capture.replay``).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from itertools import chain

from fusionkit.errormodel.rating import rate_frame
from fusionkit.frames import BodyFrame, body_arrays
from fusionkit.fusion.fuser import FusedFrame, Fuser, FuserSettings
from fusionkit.geometry import RigidTransform
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.pipeline.placement import usable_transform
from fusionkit.pipeline.schedule import (
    AdaptiveDelay,
    Tick,
    TickSchedule,
    in_arrival_order,
    period_ns,
)
from fusionkit.registration.registrar import Registrar, RegistrarSettings

__all__ = ["OfflinePipeline", "fuse_frames"]

#: in_arrival_order's end: none (the stream's end ends the run).
_NO_END = 2**62


def fuse_frames(
    arrivals: Iterable[tuple[int, BodyFrame]],
    model,
    settings: FuserSettings | None = None,
    registrar_settings: RegistrarSettings | None = None,
    pipeline: OfflinePipeline | None = None,
) -> Iterator[FusedFrame]:
    """Fused frames of a stream of ``(arrival_ns, frame)`` sorted by arrival (ns on the
    frames' capture clock), from the first tick after the first arrival to the tick that
    fuses the last arrival. model: an error model (``rate_frame``'s). The frames' own
    ``t_capture_ns`` are their capture times (as kinect-capture stamps them). pipeline: one
    prepared by the caller (e.g. with a registration restored), else a new one.
    """
    settings = settings or FuserSettings()
    stream = iter(arrivals)
    first = next(stream, None)
    if first is None:
        return
    events = chain([first], stream)
    last = [first[0]]

    def arrival(event: tuple[int, BodyFrame]) -> int:
        last[0] = max(last[0], event[0])
        return event[0]

    pipeline = pipeline or OfflinePipeline(model, settings, registrar_settings)
    # the first tick one period after the first arrival; each fuses its delay behind its
    # tick: delay_s, more while the frames arrived later than it (as the fuser service)
    schedule = TickSchedule(settings.rate_hz, first[0] + period_ns(settings.rate_hz))
    delay = AdaptiveDelay(settings.delay_s, settings.delay_max_s)
    for ev in in_arrival_order(schedule, events, arrival, _NO_END):
        if isinstance(ev, Tick):
            t_fuse = ev.due_ns - delay.at_tick(schedule.period_ns)
            # past the last arrival: while frames remain, the one read ahead arrived after
            # this tick, so this holds only once the stream is drained
            if t_fuse > last[0]:
                return
            yield pipeline.fuser.fuse(t_fuse)
            continue
        pipeline.add(ev[1])
        delay.arrived(ev[0] - ev[1].t_capture_ns)


class OfflinePipeline:
    """The live mesh's work on one body frame, in one process: rated as error-predict rates
    it (the heuristics, then the error model), given to the registrar core (a solve whenever
    its schedule says so, as the registrar service) and to the Fuser core, which gets each
    sensor's registration by the placement rule (as the fuser service).

    model: an error model (``rate_frame``'s). ``fuser`` fuses at the caller's ticks;
    ``placed``: sensor -> the transform the fuser has (None: not placed).
    """

    def __init__(
        self,
        model,
        settings: FuserSettings | None = None,
        registrar_settings: RegistrarSettings | None = None,
    ):
        self.model = model
        self.tracker = HeuristicsTracker()
        self.registrar = Registrar(registrar_settings or RegistrarSettings())
        self.fuser = Fuser(settings or FuserSettings())
        self.placed: dict[str, RigidTransform | None] = {}

    def add(self, frame: BodyFrame) -> bool:
        """One frame (``t_capture_ns`` its capture time); True when a solve or a new sensor
        changed what the fuser may place (the placements were applied)."""
        errors = rate_frame(self.tracker, self.model, frame)
        n_known = len(self.registrar.sensors)
        self.registrar.add_body_frame(frame, errors, frame.t_capture_ns)
        self.fuser.add_frame(frame.sensor_id, frame.t_capture_ns, *body_arrays(frame), errors)
        solved = self.registrar.solve_if_due(frame.t_capture_ns) is not None
        if solved or len(self.registrar.sensors) != n_known:
            self.place()
            return True
        return False

    def place(self) -> None:
        """Every known sensor's usable transform to the fuser (only what changed)."""
        main = self.registrar.main_sensor
        for s in self.registrar.sensors:
            r = self.registrar.registration(s)
            t = usable_transform(s, main, r.status, r.transform) if main is not None else None
            if s not in self.placed or self.placed[s] is not t:
                self.fuser.set_registration(s, t)
                self.placed[s] = t
