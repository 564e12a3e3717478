"""NTU RGB+D ``.skeleton`` files (real Kinect v2 body tracking) played back as one live sensor.

The files are played back to back at the Kinect body-stream rate, 30 fps: frame ``g`` of the
whole playback (counting across files and loops) is captured and due at
``start_wall_ns + frame_time_ns(g) / speed`` (:func:`fusionkit.formats.ntu.frame_time_ns`:
exact multiples of 1/30 s), and has ``seq == g``. NTU stores no timestamps, so there is no
other timing to keep. With ``speed=None`` frames are due at once and stamped as at speed 1.

Files are read one at a time as the playback reaches them (a long list costs no memory); a
malformed file raises :class:`~fusionkit.formats.ntu.NtuFormatError` (file, line) from
``next()`` when its turn comes. The local clock is the host's.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

from fusionkit.capture.base import (
    CapturedFrame,
    OneStream,
    check_sensor_id,
    check_speed,
    scale_ns,
    unknown_sensor,
)
from fusionkit.formats.ntu import frame_time_ns, read_ntu_skeleton
from fusionkit.formats.ntu_import import ntu_sensor_info
from fusionkit.frames import SensorInfo

__all__ = ["NtuSource"]


class NtuSource(OneStream):
    """NTU RGB+D skeleton files as the frames of one Kinect v2.

    paths: ``.skeleton`` files, played in this order (one path alone is accepted too).
    sensor_id: the id to publish them under. start_wall_ns: host wall time (ns) of frame 0.
    speed: playback rate (2 = twice as fast); None = as fast as possible.
    loop: start over after the last file, forever (``seq`` and time keep counting).
    wall_clock: the host wall clock, int ns (injectable for tests).
    """

    kind = "ntu"
    blocking = False

    def __init__(
        self,
        paths: Sequence[str | os.PathLike],
        *,
        sensor_id: str = "ntu-1",
        start_wall_ns: int,
        speed: float | None = 1.0,
        loop: bool = False,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        if isinstance(paths, str | os.PathLike):
            paths = (paths,)
        self.paths = tuple(Path(p) for p in paths)
        if not self.paths:
            raise ValueError("paths: no NTU RGB+D .skeleton files given")
        missing = [str(p) for p in self.paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"paths: no such NTU .skeleton file(s): {missing}")
        if type(start_wall_ns) is not int:
            raise ValueError(f"start_wall_ns: expected an integer of ns, got {start_wall_ns!r}")
        self._sensor_id = check_sensor_id(sensor_id)
        self._speed = check_speed(speed)
        self._start_wall_ns = start_wall_ns
        self._loop = bool(loop)
        self._wall_clock = wall_clock
        self._closed = False
        self.sensors: tuple[SensorInfo, ...] = (
            ntu_sensor_info(sensor_id, ntu_files=len(self.paths), first_file=self.paths[0].name),
        )

    def local_clock(self, sensor_id: str) -> Callable[[], int]:
        """The host wall clock (the frames are stamped as captured by this host)."""
        if sensor_id != self._sensor_id:
            raise unknown_sensor(sensor_id, [self._sensor_id])
        return self._wall_clock

    def close(self) -> None:
        self._closed = True

    def _generate(self) -> Iterator[CapturedFrame]:
        g = 0  # frame index of the whole playback
        while not self._closed:
            g_pass = g
            for path in self.paths:
                for frame in read_ntu_skeleton(path, self._sensor_id):
                    t = self._start_wall_ns + scale_ns(frame_time_ns(g), self._speed)
                    due = None if self._speed is None else t
                    yield CapturedFrame(replace(frame, seq=g, t_capture_ns=t), due)
                    g += 1
                    if self._closed:
                        return
            if not self._loop or g == g_pass:  # a pass of empty files would spin forever
                return
