"""The FusionKit recording's constants, its error and its record types (see `.recording`)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from fusionkit.frames import BodyFrame, SensorInfo, TruthFrame
from fusionkit.geometry import RigidTransform

FORMAT_NAME = "fusionkit-recording"
#: The version this module writes, and the only one it reads (see the versioning policy in docs).
FORMAT_VERSION = 1
#: Decimals kept for positions in metres (0.1 mm) and for quaternion components.
POSITION_DECIMALS = 4
QUAT_DECIMALS = 5
#: Record types that carry ground truth; skipped by readers with ``include_truth=False``.
TRUTH_RECORD_TYPES = frozenset({"truth", "truth_extrinsics"})
_RECORD_TYPES = frozenset({"header", "bodies", "end"}) | TRUTH_RECORD_TYPES
_COUNTED_TYPES = ("bodies", "truth", "truth_extrinsics")
_UINT64_MAX = 2**64 - 1
_GZIP_MAGIC = b"\x1f\x8b"


class RecordingError(ValueError):
    """A recording file is malformed. ``path``, ``line`` (1-based, or None) and ``field`` say where.

    The message reads ``<path>:<line>: <field>: <what is wrong>``.
    """

    def __init__(self, path: str | os.PathLike, line: int | None, field: str | None, msg: str):
        self.path = Path(path)
        self.line = line
        self.field = field
        where = f"{self.path}" + (f":{line}" if line is not None else "")
        super().__init__(f"{where}: {field}: {msg}" if field else f"{where}: {msg}")


@dataclass(frozen=True)
class RecordingHeader:
    """Line 1 of a recording. ``created_utc``: ISO 8601 with a ``Z`` suffix."""

    version: int
    created_utc: str
    sensors: tuple[SensorInfo, ...]
    description: str = ""
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class BodyRecord:
    """One ``bodies`` record: a sensor's frame and, if the recorder knew it, its arrival time.

    t_arrival_ns: when the frame reached the recorder, in the recorder's (mesh) clock; None if
    not recorded. ``frame.t_capture_ns`` is in the sensor's node clock.
    """

    frame: BodyFrame
    t_arrival_ns: int | None = None


@dataclass(frozen=True)
class SensorTruth:
    """The truth about one sensor: its true pose and its true clock error.

    cam2world: maps the sensor's camera space to the world frame (metres).
    offset_ns, drift_ppm, epoch_ns: the sensor's node-clock error, in the model of
    :class:`fusionkit.sim.clock.NodeClock`: ``local = true + offset_ns + drift_ppm * 1e-6 *
    (true - epoch_ns)`` (all ns). Each is None when unknown (e.g. a real capture).
    """

    cam2world: RigidTransform
    offset_ns: int | None = None
    drift_ppm: float | None = None
    epoch_ns: int | None = None


@dataclass(frozen=True)
class TruthExtrinsics:
    """A ``truth_extrinsics`` record: sensor id -> :class:`SensorTruth`, valid from ``t_ns``.

    t_ns: true time from which these values hold (None = the whole recording).
    """

    sensors: Mapping[str, SensorTruth]
    t_ns: int | None = None


@dataclass(frozen=True)
class RecordingEnd:
    """Always the last item of :func:`iter_records`.

    counts: the end record's counts per record type (``bodies``, ``truth``,
    ``truth_extrinsics``), or None when the file is truncated (it had no end record).
    """

    counts: Mapping[str, int] | None
    truncated: bool = False


Record = RecordingHeader | BodyRecord | TruthFrame | TruthExtrinsics | RecordingEnd
