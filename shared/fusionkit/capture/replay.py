"""A recording (``docs/recording-format.md``) played back as a live capture source.

Timing. A recording's frames are placed on one timeline, the *key*: their ``t_arrival_ns``
(the recorder's mesh clock) when every selected frame has one, else their ``t_capture_ns``.
Events are yielded in key order. With ``k0`` the key and ``t0`` the ``t_capture_ns`` of the
first frame (in key order), pass ``p`` of the playback maps::

    due_ns       = start_wall_ns + (key          - k0 + p * pass_ns) / speed
    t_capture_ns = start_wall_ns + (t_capture_ns - t0 + p * pass_ns) / speed

so the first frame is captured and due at ``start_wall_ns`` and relative timing is kept
(divided by ``speed``). Sensor clocks that disagreed in the recording still disagree by the same
amounts. ``pass_ns`` is the span of the recording's events plus one frame period (of the
fastest selected sensor), so a looped pass starts one frame period after the previous one
ended. With ``speed=None`` events are due at once (``due_ns`` None) and stamped as at speed 1.

Truth frames (``include_truth=True``, when the recording has them) are true time; they are
mapped like keys (``t_ns - k0``). For a simulated recording the arrival times are true time too,
so truth stays aligned with the frames exactly; a recording without arrival times aligns truth
only to within the first sensor's clock offset.

The source's local clock is the host's: a replayed frame was "captured" by this host.
Sequence numbers are renumbered 0, 1, 2, ... per sensor, continuing across loops.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

from fusionkit.capture.base import (
    CapturedFrame,
    CapturedTruth,
    OneStream,
    check_sensor_id,
    check_speed,
    scale_ns,
    select_sensors,
    unknown_sensor,
)
from fusionkit.formats.recording import BodyRecord, read_recording
from fusionkit.frames import SensorInfo, TruthFrame

__all__ = ["ReplaySource"]


class ReplaySource(OneStream):
    """Plays a FusionKit recording back, re-stamped onto the host's wall clock.

    path: the recording (``.jsonl`` or ``.jsonl.gz``); read and validated on construction, so
    a bad file raises the reader's :class:`~fusionkit.formats.recording.RecordingError`
    (``path:line: field: problem``) here; a missing one FileNotFoundError.
    start_wall_ns: host wall time (ns) of the first frame.
    speed: playback rate (2 = twice as fast); None = as fast as possible.
    loop: start over at the end, forever.
    sensor_ids: the recording's sensors to publish (None = all).
    include_truth: also yield the recording's truth frames as :class:`CapturedTruth`.
    wall_clock: the host wall clock, int ns (injectable for tests).

    The stream ends after one pass (without ``loop``), or at once if the selected sensors have
    no frames.
    """

    kind = "replay"
    blocking = False

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        start_wall_ns: int,
        speed: float | None = 1.0,
        loop: bool = False,
        sensor_ids: Sequence[str] | None = None,
        include_truth: bool = False,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        if type(start_wall_ns) is not int:
            raise ValueError(f"start_wall_ns: expected an integer of ns, got {start_wall_ns!r}")
        self._speed = check_speed(speed)
        self.path = Path(path)
        recording = read_recording(self.path, include_truth=include_truth)
        infos = {s.sensor_id: s for s in recording.sensors}
        self._ids = select_sensors(infos, sensor_ids)
        for sid in self._ids:
            check_sensor_id(sid, f"{self.path}: rig.sensors.sensor_id")
        self.sensors: tuple[SensorInfo, ...] = tuple(
            replace(
                infos[s],
                source="replay",
                extra={
                    **infos[s].extra,
                    "recording": str(self.path),
                    "recorded_source": infos[s].source,
                },
            )
            for s in self._ids
        )
        self.truncated = recording.truncated
        self._start_wall_ns = start_wall_ns
        self._loop = bool(loop)
        self._wall_clock = wall_clock
        self._closed = False

        selected = set(self._ids)
        frames = [r for r in recording.body_records if r.frame.sensor_id in selected]
        #: True when the timeline is the recorded arrival times, False: the capture times.
        self.by_arrival = bool(frames) and all(r.t_arrival_ns is not None for r in frames)

        def key(item: BodyRecord | TruthFrame) -> int:
            if isinstance(item, TruthFrame):
                return item.t_ns
            # by_arrival: every record has its arrival time
            if self.by_arrival and item.t_arrival_ns is not None:
                return item.t_arrival_ns
            return item.frame.t_capture_ns

        # Stable sort: items with equal keys keep file order.
        items: list[BodyRecord | TruthFrame] = [*frames, *recording.truth] if frames else []
        self._items = sorted(items, key=key)
        self._keys = [key(i) for i in self._items]
        if frames:
            first = next(i for i in self._items if isinstance(i, BodyRecord))
            self._k0, self._t0 = key(first), first.frame.t_capture_ns
            period_ns = round(1e9 / max(infos[s].fps for s in self._ids))
            #: Recording time from the start of one pass to the start of the next, ns.
            self.pass_ns = self._keys[-1] - self._keys[0] + period_ns
        else:
            self._k0 = self._t0 = 0
            self.pass_ns = 0

    def local_clock(self, sensor_id: str) -> Callable[[], int]:
        """The host wall clock (a replayed frame is stamped as captured by this host)."""
        if sensor_id not in self._ids:
            raise unknown_sensor(sensor_id, self._ids)
        return self._wall_clock

    def close(self) -> None:
        self._closed = True

    def _generate(self) -> Iterator[CapturedFrame | CapturedTruth]:
        start, speed = self._start_wall_ns, self._speed
        seq = dict.fromkeys(self._ids, 0)
        p = 0
        while self._items and not self._closed:
            shift = p * self.pass_ns
            for item, k in zip(self._items, self._keys, strict=True):
                due = start + scale_ns(k - self._k0 + shift, speed)
                if isinstance(item, TruthFrame):
                    yield CapturedTruth(replace(item, t_ns=due), None if speed is None else due)
                else:
                    frame = item.frame
                    t_capture = start + scale_ns(frame.t_capture_ns - self._t0 + shift, speed)
                    out = replace(frame, seq=seq[frame.sensor_id], t_capture_ns=t_capture)
                    seq[frame.sensor_id] += 1
                    yield CapturedFrame(out, None if speed is None else due)
                if self._closed:
                    return
            if not self._loop:
                return
            p += 1
