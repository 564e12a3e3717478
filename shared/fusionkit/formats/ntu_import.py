"""NTU RGB+D files to multi-camera recordings: ``fusionkit import ntu FILES... --out PATH``.

The data set recorded each performance (a *take*: setup, performer, replication, action) with
three Kinect v2 at once and wrote one ``.skeleton`` file per camera; the files differ in their
name only by ``Cccc``. :func:`ntu_takes` groups files by take; :func:`import_take` writes one
take as one recording (docs/recording-format.md) with:

* **sensor ids from the camera numbers**: ``C001`` -> ``kinect-0``, ``C002`` -> ``kinect-1``,
  ``C003`` -> ``kinect-2`` (:func:`camera_sensor_id`), so camera 1 is the main sensor the
  registrar takes by default, as ``kinect-0`` is in ``fusionkit up``;
* **one time base**: frame i of every camera captured at i / 30 s after the take's start
  (:func:`~fusionkit.formats.ntu.frame_time_ns`), and arriving then. The files carry no
  timestamps; the cameras recorded together, so frame index is the best alignment the data
  give. Their lengths can differ by a frame or two (a camera that started or stopped a frame
  late): reported, as the spread of the frame counts, and left as they are; a residual offset
  of a frame (33 ms) is below what the fuser's interpolation notices.
* the nominal Kinect v2 intrinsics (the files carry none), as ``--source ntu`` uses.

Bodies, tracking ids and states are the files' own. Every error names the file (and, from the
reader, the line).
"""

from __future__ import annotations

import heapq
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from fusionkit.capture.base import NOMINAL_KINECT2_SERIAL, nominal_kinect2_intrinsics
from fusionkit.formats.ntu import NTU_FPS, NtuName, parse_ntu_name, read_ntu_skeleton
from fusionkit.formats.recording_writer import RecordingWriter
from fusionkit.frames import SensorInfo

__all__ = [
    "TakeKey",
    "TakeReport",
    "camera_sensor_id",
    "import_take",
    "ntu_sensor_info",
    "ntu_takes",
    "take_name",
]


@dataclass(frozen=True, order=True)
class TakeKey:
    """One performance of the data set: everything of the file name but the camera."""

    setup: int
    performer: int
    replication: int
    action: int

    @classmethod
    def of(cls, name: NtuName) -> TakeKey:
        return cls(name.setup, name.performer, name.replication, name.action)


@dataclass(frozen=True)
class TakeReport:
    """What :func:`import_take` wrote: the recording, frames and bodies per sensor id."""

    path: Path
    frames: dict[str, int]
    bodies: dict[str, int]

    @property
    def frame_spread(self) -> int:
        """How many frames the cameras' files differ in length (0: all the same)."""
        return max(self.frames.values()) - min(self.frames.values())

    @property
    def duration_s(self) -> float:
        return max(self.frames.values()) / NTU_FPS


def camera_sensor_id(camera: int) -> str:
    """``C001`` (camera 1) -> ``kinect-0``: the data set's camera numbers from 0."""
    if camera < 1:
        raise ValueError(f"camera: NTU cameras are numbered from 1, got {camera}")
    return f"kinect-{camera - 1}"


def take_name(key: TakeKey) -> str:
    """``S001P002R001A003``: the files' name without the camera."""
    return f"S{key.setup:03d}P{key.performer:03d}R{key.replication:03d}A{key.action:03d}"


def ntu_takes(paths: Iterable[str | os.PathLike]) -> dict[TakeKey, dict[int, Path]]:
    """The files grouped by take: {take: {camera number: file}}, takes in name order.

    ValueError naming the file for a name that is not the data set's, and naming both files
    for one camera given twice for the same take.
    """
    takes: dict[TakeKey, dict[int, Path]] = {}
    for p in map(Path, paths):
        name = parse_ntu_name(p)  # ValueError naming the file
        cameras = takes.setdefault(TakeKey.of(name), {})
        if name.camera in cameras:
            raise ValueError(
                f"{p}: camera {name.camera} of take {take_name(TakeKey.of(name))} is also "
                f"{cameras[name.camera]}"
            )
        cameras[name.camera] = p
    return dict(sorted(takes.items()))


def ntu_sensor_info(sensor_id: str, **extra) -> SensorInfo:
    """The SensorInfo of a camera of the data set: the nominal Kinect v2 intrinsics (its files
    carry none), 30 fps, source ``ntu``; ``extra`` added to its ``extra``."""
    note = (
        "nominal: NTU RGB+D files carry no intrinsics; these are the calibration of "
        f"Kinect v2 unit {NOMINAL_KINECT2_SERIAL} (fusionkit.sim.intrinsics)"
    )
    return SensorInfo(
        sensor_id,
        serial="unknown",
        intrinsics=nominal_kinect2_intrinsics(),
        fps=float(NTU_FPS),
        source="ntu",
        extra={"intrinsics": note, **extra},
    )


def import_take(
    key: TakeKey,
    cameras: dict[int, Path],
    out: str | os.PathLike,
    shifts_s: dict[str, float] | None = None,
) -> TakeReport:
    """Write one take's files (``{camera: file}``) as the recording ``out`` (gzip when it ends
    in ``.gz``), its frames in capture-time order (see the module doc). shifts_s: {sensor id:
    seconds} moves that camera's frames later (negative: earlier), to align a file that
    started late or early (``fusionkit register`` measures it); the take's time base then
    starts at its earliest frame. ValueError for a shift of a camera not in the take."""
    out = Path(out)
    shifts = {s: int(round(v * 1e9)) for s, v in (shifts_s or {}).items()}
    ids = {camera_sensor_id(c) for c in cameras}
    unknown = sorted(set(shifts) - ids)
    if unknown:
        raise ValueError(
            f"--shift: {', '.join(unknown)} not in take {take_name(key)} ({', '.join(sorted(ids))})"
        )
    base = -min(0, *shifts.values()) if shifts else 0  # every time stays >= 0
    streams = {
        camera_sensor_id(c): read_ntu_skeleton(
            p, camera_sensor_id(c), start_ns=base + shifts.get(camera_sensor_id(c), 0)
        )
        for c, p in sorted(cameras.items())
    }
    sensors = [
        ntu_sensor_info(camera_sensor_id(c), ntu_file=p.name) for c, p in sorted(cameras.items())
    ]
    meta = {
        "source": "ntu",
        "take": take_name(key),
        "files": {camera_sensor_id(c): p.name for c, p in sorted(cameras.items())},
        "time_base": "frame i of every camera at i / 30 s (the files carry no timestamps)",
        **({"shifts_s": dict(shifts_s)} if shifts_s else {}),
    }
    # the cameras' frames merged by capture time (ties: camera order)
    merged = heapq.merge(
        *(((f.t_capture_ns, s, f) for f in frames) for s, frames in streams.items()),
        key=lambda e: (e[0], e[1]),
    )
    description = f"NTU RGB+D take {take_name(key)}, {len(streams)} Kinect v2"
    with RecordingWriter(out, sensors, meta, description=description) as writer:
        for t_ns, _, frame in merged:
            writer.write_bodies(frame, t_arrival_ns=t_ns)
    return TakeReport(
        out,
        frames={s: len(f) for s, f in streams.items()},
        bodies={s: sum(len(x.bodies) for x in f) for s, f in streams.items()},
    )
