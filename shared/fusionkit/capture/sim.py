"""The simulated rig as a live capture source: every sensor's frames, due when they would arrive.

Simulated true time maps to the host's wall clock by one shift,
``wall = sim_true - spec.epoch_ns + start_wall_ns``. Every time the source hands out is shifted
this way:

* ``due_ns``: the frame's simulated ARRIVAL time (capture + delivery delay), so pacing the
  stream in real time reproduces the delivery delay and its jitter;
* ``frame.t_capture_ns``: the sensor's node-clock reading at capture, shifted the same way.
  A node clock is linear (``local = true + offset + drift * (true - epoch)``), so shifting its
  input and output by one constant keeps its offset and drift against the wall clock;
* :meth:`SimulatedRigSource.local_clock`: that node clock read at the wall time now;
* truth (at ``spec.truth_hz``): ``t_ns`` shifted, due at that time.

The simulator always runs every sensor of the rig, also when only some are published, so
two sources of the same spec publishing different sensors give parts of one consistent rig.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace

from fusionkit.capture.base import (
    CapturedFrame,
    CapturedImages,
    CapturedTruth,
    CaptureEvent,
    OneStream,
    check_sensor_id,
    select_sensors,
    unknown_sensor,
)
from fusionkit.frames import SensorInfo
from fusionkit.sim.rig import RigSimulator, RigSpec

__all__ = ["CATCH_UP_MARGIN_S", "FALLEN_BEHIND_S", "SimulatedRigSource"]

#: A source opened this long (s) or more after its rig's start skips the scene up to this long
#: before now (the frames of the margin are made, and sent when not too late).
CATCH_UP_MARGIN_S = 0.5
#: A running source whose scene fell this far (s) behind now (a machine too loaded to simulate
#: in real time) skips it on to ``FALLEN_BEHIND_MARGIN_S`` before now, as a Kinect hands a slow
#: reader its newest frame: its frames were otherwise later and later (9.5 s at load 4). The
#: margin is under the capture's max_lateness_s (0.1 s): the frames after the skip are on
#: time, not skipped as late.
FALLEN_BEHIND_S = 1.0
FALLEN_BEHIND_MARGIN_S = 0.05


class SimulatedRigSource(OneStream):
    """A :class:`~fusionkit.sim.rig.RigSimulator` run chunk after chunk, as a capture source.

    spec: the rig. start_wall_ns: host wall time (ns) that ``spec.epoch_ns`` maps to.
    sensor_ids: the rig's sensors to publish (None = all), in this order in ``sensors``.
    publish_truth: also yield the truth frames (world joints at ``spec.truth_hz``).
    images: also yield every sensor frame's IR and depth images (:class:`CapturedImages`,
    rendered by :class:`fusionkit.sim.marker_rig.MarkerRigSim` with its default props when
    the event's ``render`` is called: 4-6 ms of CPU each), due with the frame.
    bodies: yield the body frames (off: an images-only source, whose trackers do not run).
    chunk_s: simulated seconds per simulator step (smaller = less work per ``next()``).
    wall_clock: the host wall clock, int ns (injectable for tests).
    catch_up: a live source opened after its rig's start (a restarted capture process of a
    running rig) moves the scene on unobserved to ``CATCH_UP_MARGIN_S`` before now, so its
    people are where the rig's other processes show them (``RigSimulator.skip``), and one
    whose scene falls ``FALLEN_BEHIND_S`` behind now while it runs moves it on to
    ``FALLEN_BEHIND_MARGIN_S`` before now (``skipped_s`` adds up the scene skipped so). Off
    (the default), the stream begins at the rig's start however late it is read, and never
    skips: an evaluation that reads the source as fast as it can, with wall time = simulated
    time.

    The event stream is infinite, in non-decreasing ``due_ns``; per sensor ``seq`` runs
    0, 1, 2, ... without gaps. Not blocking: a 0.1 s chunk of a 4-sensor rig takes ~10 ms.
    """

    kind = "sim"
    blocking = False

    def __init__(
        self,
        spec: RigSpec,
        *,
        start_wall_ns: int,
        sensor_ids: Sequence[str] | None = None,
        publish_truth: bool = True,
        images: bool = False,
        bodies: bool = True,
        chunk_s: float = 0.1,
        wall_clock: Callable[[], int] = time.time_ns,
        catch_up: bool = False,
    ) -> None:
        if not isinstance(spec, RigSpec):
            raise TypeError(f"spec: expected a RigSpec, got {type(spec).__name__}")
        if type(start_wall_ns) is not int:
            raise ValueError(f"start_wall_ns: expected an integer of ns, got {start_wall_ns!r}")
        if not (isinstance(chunk_s, int | float) and math.isfinite(chunk_s) and chunk_s > 0):
            raise ValueError(f"chunk_s: must be a positive number of seconds, got {chunk_s!r}")
        by_id = {s.sensor_id: s for s in spec.sensors}
        self._ids = select_sensors(by_id, sensor_ids)
        for sid in self._ids:
            check_sensor_id(sid, "spec.sensors.sensor_id")
        self.spec = spec
        self.sensors: tuple[SensorInfo, ...] = tuple(by_id[s].info() for s in self._ids)
        self._clocks = {s: by_id[s].clock for s in self._ids}
        self._start_wall_ns = start_wall_ns
        self._publish_truth = bool(publish_truth)
        self._images = bool(images)
        self._bodies = bool(bodies)
        if not (self._images or self._bodies):
            raise ValueError("a sim source without bodies must yield the images")
        self._chunk_s = float(chunk_s)
        self._wall_clock = wall_clock
        self._catch_up = bool(catch_up)
        self._closed = False
        #: Simulated seconds skipped unobserved because the stream had fallen behind now, and
        #: the frames of this source's sensors never made for it (gaps in their seq).
        self.skipped_s = 0.0
        self.frames_skipped = 0
        self._indices = [i for i, s in enumerate(spec.sensors) if s.sensor_id in self._ids]

    def to_wall_ns(self, sim_ns: int) -> int:
        """Simulated (true or node-clock) time -> the host wall-time axis."""
        return int(sim_ns) - self.spec.epoch_ns + self._start_wall_ns

    def to_sim_ns(self, wall_ns: int) -> int:
        """Inverse of :meth:`to_wall_ns`."""
        return int(wall_ns) - self._start_wall_ns + self.spec.epoch_ns

    def local_clock(self, sensor_id: str) -> Callable[[], int]:
        """``sensor_id``'s node clock now: ``node.local_ns(sim(wall_now))`` mapped to wall."""
        clock = self._clocks.get(sensor_id)
        if clock is None:
            raise unknown_sensor(sensor_id, self._ids)

        def read() -> int:
            return self.to_wall_ns(clock.local_ns(self.to_sim_ns(self._wall_clock())))

        return read

    def close(self) -> None:
        self._closed = True

    def _behind_s(self, rig: RigSimulator) -> float:
        """How far the scene made so far is behind now (s)."""
        return (self.to_sim_ns(self._wall_clock()) - self.spec.epoch_ns) / 1e9 - rig.time_s

    def _keep_up(self, rig: RigSimulator, skip: Callable[[float], None]) -> None:
        """Skip the scene on when it fell ``FALLEN_BEHIND_S`` behind now (see the class doc)."""
        behind_s = self._behind_s(rig)
        if behind_s > FALLEN_BEHIND_S:
            before = rig.next_frames
            skip(behind_s - FALLEN_BEHIND_MARGIN_S)
            self.skipped_s += behind_s - FALLEN_BEHIND_MARGIN_S
            after = rig.next_frames
            self.frames_skipped += sum(after[i] - before[i] for i in self._indices)

    def _generate(self) -> Iterator[CaptureEvent]:
        if self._images:
            from fusionkit.sim.marker_rig import MarkerRigSim

            image_sim: MarkerRigSim | None = MarkerRigSim(self.spec, observe=self._bodies)
        else:
            image_sim, sim = None, RigSimulator(self.spec)
        rig = image_sim.rig if image_sim is not None else sim
        skip = image_sim.skip if image_sim is not None else sim.skip
        # started after the rig's start (a restarted process of a running rig, --start-at):
        # the scene is moved on unobserved to shortly before now, so the people are where the
        # other processes of the rig show them, and no frame long due is made (issue 17)
        behind_s = self._behind_s(rig)
        if self._catch_up and behind_s > CATCH_UP_MARGIN_S:
            skip(behind_s - CATCH_UP_MARGIN_S)
        pending: list[tuple[int, int, CaptureEvent]] = []  # (due, tiebreak, event)
        order = itertools.count()
        horizon: int | None = None  # every event due at or before this is final (wall ns)
        while not self._closed:
            if self._catch_up:
                self._keep_up(rig, skip)
            marked = image_sim.step(self._chunk_s, lazy=True) if image_sim is not None else None
            chunk = marked.sim if marked is not None else sim.step(self._chunk_s)
            for sid in self._ids:
                sc = chunk.sensors[sid]
                bodies = sc.body_frames() if self._bodies else ()
                arrivals = sc.t_arrival_ns if self._bodies else ()
                for frame, arrival in zip(bodies, arrivals, strict=True):
                    due = self.to_wall_ns(arrival)
                    frame = replace(frame, t_capture_ns=self.to_wall_ns(frame.t_capture_ns))
                    heapq.heappush(pending, (due, next(order), CapturedFrame(frame, due)))
                if marked is not None:
                    for img, arrival in zip(marked.frames[sid], sc.t_arrival_ns, strict=True):
                        due = self.to_wall_ns(arrival)
                        t_cap = self.to_wall_ns(img.t_capture_ns)
                        ev = CapturedImages(sid, img.seq, t_cap, img.images, due)
                        heapq.heappush(pending, (due, next(order), ev))
            if len(chunk.truth_t_ns):
                if self._publish_truth:
                    for truth in chunk.truth_frames():
                        due = self.to_wall_ns(truth.t_ns)
                        event = CapturedTruth(replace(truth, t_ns=due), due)
                        heapq.heappush(pending, (due, next(order), event))
                # Later chunks capture strictly after this chunk's last grid sample (and truth
                # lies on that grid), and a delivery delay is >= 0: nothing later can be due
                # at or before the last truth instant, so what is due by then is final.
                horizon = self.to_wall_ns(chunk.truth_t_ns[-1])
            while pending and horizon is not None and pending[0][0] <= horizon:
                yield heapq.heappop(pending)[2]
                if self._closed:
                    return
