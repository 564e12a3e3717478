"""The FusionKit recording: a capture of body frames (and, apart, ground truth) as JSON lines.

A recording is a text file of one JSON object per line, gzip-compressed when the file name ends in
``.gz``, written with :mod:`orjson`. Line 1 is the header (format name, version, the rig's sensors),
then records in the order they were written, then an end record with the counts. The full
specification, with an example of every line, is ``docs/recording-format.md``; in short:

* ``header``: format, version, created_utc, rig (sensors, description), meta;
* ``bodies``: one :class:`~fusionkit.frames.BodyFrame` (and, optionally, its arrival time);
* ``truth`` (**truth**): one :class:`~fusionkit.frames.TruthFrame`, world-frame joints;
* ``truth_extrinsics`` (**truth**): per sensor the true cam2world and the true clock error;
* ``end``: the count of every record type, written by :meth:`RecordingWriter.close`.

Truth records are for training and evaluation only. A service reads a recording with
``include_truth=False`` and never receives one (design rule 8).

Floats are rounded on write: positions to 4 decimals (0.1 mm, in metres), quaternion components
to 5 decimals; extrinsics and intrinsics are written at full precision. Timestamps are integers of
nanoseconds and exact.

Writing is atomic: :class:`RecordingWriter` writes ``<path>.tmp``, syncs it to disk every
``sync_interval_s`` (so a crash leaves a readable, truncated ``.tmp``) and on :meth:`close` writes
the end record, fsyncs and renames it to ``<path>``. A file without its end record is
*truncated*: the reader yields what it read and reports it (or raises with ``strict=True``).

Reading validates every line and raises :class:`RecordingError` naming the file, the line and the
field of the first problem.
"""

from __future__ import annotations

import gzip
import logging
import math
import os
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

from fusionkit.frames import Body, BodyFrame, Intrinsics, SensorInfo, TruthFrame
from fusionkit.geometry import RigidTransform
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "POSITION_DECIMALS",
    "QUAT_DECIMALS",
    "TRUTH_RECORD_TYPES",
    "RecordingError",
    "RecordingHeader",
    "BodyRecord",
    "SensorTruth",
    "TruthExtrinsics",
    "RecordingEnd",
    "Record",
    "Recording",
    "RecordingWriter",
    "iter_records",
    "read_recording",
    "intrinsics_to_dict",
    "intrinsics_from_dict",
    "sensor_info_to_dict",
    "sensor_info_from_dict",
]

log = logging.getLogger(__name__)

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


# --------------------------------------------------------------------------------------------
# Errors and field validation
# --------------------------------------------------------------------------------------------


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


class _FieldError(ValueError):
    """A value failed validation; ``field`` is its dotted path inside the JSON object."""

    def __init__(self, field: str, msg: str):
        self.field = field
        self.msg = msg
        super().__init__(f"{field}: {msg}")


def _get(d: Mapping, key: str, where: str) -> Any:
    if not isinstance(d, Mapping):
        raise _FieldError(where or "record", f"expected an object, got {type(d).__name__}")
    try:
        return d[key]
    except KeyError:
        raise _FieldError(_join(where, key), "missing") from None


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _int(v: Any, name: str, lo: int | None = None, hi: int | None = None) -> int:
    if type(v) is not int:  # excludes bool and float
        raise _FieldError(name, f"expected an integer, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        allowed = f">= {lo}" if hi is None else f"<= {hi}" if lo is None else f"in {lo}..{hi}"
        raise _FieldError(name, f"must be {allowed}, got {v}")
    return v


def _opt_int(d: Mapping, key: str) -> int | None:
    """An optional integer field: None when absent or null."""
    v = d.get(key)
    return None if v is None else _int(v, key)


def _float(v: Any, name: str) -> float:
    if type(v) not in (int, float):
        raise _FieldError(name, f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise _FieldError(name, f"non-finite number {v!r}")
    return float(v)


def _str(v: Any, name: str) -> str:
    if not isinstance(v, str):
        raise _FieldError(name, f"expected a string, got {v!r}")
    return v


def _array(v: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` from nested JSON lists (-1 = any length)."""
    if not isinstance(v, list):
        raise _FieldError(name, f"expected an array of shape {_shape_str(shape)}, got {v!r:.40}")
    if len(v) == 0 and shape[0] in (0, -1):
        return np.zeros((0, *shape[1:]), dtype=np.float64)
    try:
        a = np.asarray(v)
    except (ValueError, TypeError, OverflowError):
        raise _FieldError(name, f"expected shape {_shape_str(shape)}, got a ragged array") from None
    if a.dtype.kind not in "iuf":
        raise _FieldError(name, "expected numbers only (no strings, booleans or nulls)")
    if a.ndim != len(shape) or any(e not in (-1, g) for e, g in zip(shape, a.shape, strict=True)):
        raise _FieldError(name, f"expected shape {_shape_str(shape)}, got {a.shape}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise _FieldError(name, "contains non-finite numbers")
    return a


def _shape_str(shape: tuple[int, ...]) -> str:
    dims = ["N" if s == -1 else str(s) for s in shape]
    return f"({dims[0]},)" if len(dims) == 1 else "(" + ", ".join(dims) + ")"


def _states(v: Any, name: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != JOINT_COUNT:
        n = len(v) if isinstance(v, list) else type(v).__name__
        raise _FieldError(name, f"expected {JOINT_COUNT} tracking states, got {n}")
    for j, s in enumerate(v):
        if type(s) is not int or not 0 <= s <= 2:
            raise _FieldError(f"{name}[{j}]", f"tracking state must be an integer 0..2, got {s!r}")
    return np.asarray(v, dtype=np.int8)


# --------------------------------------------------------------------------------------------
# SensorInfo / Intrinsics <-> dict
# --------------------------------------------------------------------------------------------


def intrinsics_to_dict(intr: Intrinsics) -> dict:
    """Intrinsics -> a JSON-ready dict (pixels; ``dist`` = OpenCV k1, k2, p1, p2, k3)."""
    return {
        "fx": float(intr.fx),
        "fy": float(intr.fy),
        "cx": float(intr.cx),
        "cy": float(intr.cy),
        "dist": [float(k) for k in intr.dist],
        "width": int(intr.width),
        "height": int(intr.height),
    }


def intrinsics_from_dict(d: Mapping, where: str = "intrinsics") -> Intrinsics:
    """Inverse of :func:`intrinsics_to_dict`; raises ValueError naming the bad field."""
    vals = {k: _float(_get(d, k, where), _join(where, k)) for k in ("fx", "fy", "cx", "cy")}
    for k in ("fx", "fy"):
        if vals[k] <= 0:
            raise _FieldError(_join(where, k), f"focal length must be positive, got {vals[k]}")
    dist = _array(_get(d, "dist", where), (5,), _join(where, "dist"))
    width = _int(_get(d, "width", where), _join(where, "width"), lo=1)
    height = _int(_get(d, "height", where), _join(where, "height"), lo=1)
    return Intrinsics(**vals, dist=tuple(float(k) for k in dist), width=width, height=height)


def sensor_info_to_dict(info: SensorInfo) -> dict:
    """SensorInfo -> a JSON-ready dict. ``extra`` must itself be JSON-serialisable."""
    return {
        "sensor_id": info.sensor_id,
        "serial": info.serial,
        "intrinsics": intrinsics_to_dict(info.intrinsics),
        "fps": float(info.fps),
        "source": info.source,
        "extra": dict(info.extra),
    }


def sensor_info_from_dict(d: Mapping, where: str = "sensor") -> SensorInfo:
    """Inverse of :func:`sensor_info_to_dict`; raises ValueError naming the bad field.

    ``source`` and ``extra`` may be absent (defaults ``"sim"`` and ``{}``).
    """
    sensor_id = _str(_get(d, "sensor_id", where), _join(where, "sensor_id"))
    if not sensor_id:
        raise _FieldError(_join(where, "sensor_id"), "must not be empty")
    serial = _str(_get(d, "serial", where), _join(where, "serial"))
    intr = intrinsics_from_dict(_get(d, "intrinsics", where), _join(where, "intrinsics"))
    fps = _float(_get(d, "fps", where), _join(where, "fps"))
    if fps <= 0:
        raise _FieldError(_join(where, "fps"), f"must be positive, got {fps}")
    source = _str(d.get("source", "sim"), _join(where, "source"))
    extra = d.get("extra", {})
    if not isinstance(extra, dict):
        raise _FieldError(_join(where, "extra"), f"expected an object, got {extra!r:.40}")
    return SensorInfo(sensor_id, serial, intr, fps=fps, source=source, extra=dict(extra))


# --------------------------------------------------------------------------------------------
# Record types
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def _round(a: np.ndarray, decimals: int) -> np.ndarray:
    r = np.round(np.asarray(a, dtype=np.float64), decimals)
    r += 0.0  # turn -0.0 into 0.0: same value, one byte shorter
    return r


def _check_finite(a: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values; a recording stores finite numbers")


def _encode_body(body: Body, where: str) -> dict:
    tid = body.tracking_id
    is_int = isinstance(tid, int | np.integer) and not isinstance(tid, bool)
    if not is_int or not 0 <= tid <= _UINT64_MAX:
        raise ValueError(f"{where}.tracking_id: expected an unsigned 64-bit integer, got {tid!r}")
    _check_finite(body.positions, f"{where}.positions")
    _check_finite(body.orientations, f"{where}.orientations")
    if np.any((body.states < 0) | (body.states > 2)):
        bad = body.states.tolist()
        raise ValueError(f"{where}.states: tracking states must be 0..2, got {bad}")
    return {
        "id": int(tid),
        "p": _round(body.positions, POSITION_DECIMALS),
        "s": body.states,
        "q": _round(body.orientations, QUAT_DECIMALS),
    }


def _encode_sensor_truth(sensor_id: str, st: SensorTruth) -> dict:
    if not isinstance(st, SensorTruth):
        raise TypeError(f"truth_extrinsics[{sensor_id!r}]: expected SensorTruth, got {st!r:.60}")
    d: dict[str, Any] = {"cam2world": st.cam2world.to_dict()}
    if st.offset_ns is not None:
        d["offset_ns"] = int(st.offset_ns)
    if st.drift_ppm is not None:
        if not math.isfinite(st.drift_ppm):
            raise ValueError(f"truth_extrinsics[{sensor_id!r}].drift_ppm: non-finite")
        d["drift_ppm"] = float(st.drift_ppm)
    if st.epoch_ns is not None:
        d["epoch_ns"] = int(st.epoch_ns)
    return d


_DUMPS_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_APPEND_NEWLINE


class RecordingWriter:
    """Writes a recording atomically: to ``<path>.tmp``, renamed to ``path`` on :meth:`close`.

    path: destination; gzip-compressed when its name ends in ``.gz`` (e.g. ``run.jsonl.gz``).
    sensors: the rig, written in the header; every written body frame must name one of them.
    meta: free JSON-serialisable information (scenario, seed, software version, ...).
    description: a human-readable description of the rig.
    sync_interval_s: flush and fsync the ``.tmp`` file at most this often (seconds, checked on
    each write), so that a crash loses little; None syncs only on :meth:`flush` and close.

    Use as a context manager. When the ``with`` block raises, the file is flushed and closed
    *without* its end record and left at ``<path>.tmp``, where :func:`read_recording` reads it as
    truncated; ``path`` is never replaced by a partial file. An existing ``<path>.tmp`` (perhaps
    a crashed capture) is never overwritten: the constructor raises FileExistsError.
    Not thread-safe: one writer per thread.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        sensors: Iterable[SensorInfo],
        meta: Mapping | None = None,
        *,
        description: str = "",
        sync_interval_s: float | None = 5.0,
    ) -> None:
        self.path = Path(path)
        self.tmp_path = self.path.with_name(self.path.name + ".tmp")
        self.sensors: tuple[SensorInfo, ...] = tuple(sensors)
        ids = [s.sensor_id for s in self.sensors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"sensors: duplicate sensor ids in {ids}")
        self._sensor_ids = frozenset(ids)
        self._sync_interval_s = sync_interval_s
        self._counts = dict.fromkeys(_COUNTED_TYPES, 0)
        self._closed = False
        header = {
            "type": "header",
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "created_utc": datetime.now(UTC)
            .isoformat(timespec="microseconds")
            .replace("+00:00", "Z"),
            "rig": {
                "sensors": [sensor_info_to_dict(s) for s in self.sensors],
                "description": str(description),
            },
            "meta": dict(meta) if meta is not None else {},
        }
        try:
            header_line = orjson.dumps(header, option=_DUMPS_OPTIONS)
        except TypeError as e:  # orjson.JSONEncodeError is a TypeError
            raise ValueError(f"header: meta or sensor extra is not JSON-serialisable: {e}") from e
        try:
            self._raw: IO[bytes] = open(self.tmp_path, "xb")  # noqa: SIM115 - closed by close()
        except FileExistsError:
            raise FileExistsError(
                f"{self.tmp_path} exists: an unfinished recording (a crashed writer?) — read it "
                "with read_recording(), then move or delete it"
            ) from None
        self._out: IO[bytes] = (
            gzip.GzipFile(filename="", mode="wb", fileobj=self._raw, mtime=0)
            if self.path.name.endswith(".gz")
            else self._raw
        )
        self._last_sync = time.monotonic()
        self._write(header_line)

    # -- context manager ------------------------------------------------------------------------

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- writing --------------------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Records written so far, per type (``bodies``, ``truth``, ``truth_extrinsics``)."""
        return dict(self._counts)

    def write_bodies(self, frame: BodyFrame, t_arrival_ns: int | None = None) -> None:
        """Append one body frame (any number of bodies, including none).

        t_arrival_ns: when the frame reached the recorder (recorder/mesh clock), if known.
        Raises ValueError for an unknown sensor, non-finite values or states outside 0..2.
        """
        if frame.sensor_id not in self._sensor_ids:
            raise ValueError(
                f"bodies: sensor {frame.sensor_id!r} is not in the rig {sorted(self._sensor_ids)}"
            )
        rec: dict[str, Any] = {
            "type": "bodies",
            "sensor": frame.sensor_id,
            "seq": int(frame.seq),
            "t_capture_ns": int(frame.t_capture_ns),
        }
        if t_arrival_ns is not None:
            rec["t_arrival_ns"] = int(t_arrival_ns)
        rec["bodies"] = [_encode_body(b, f"bodies[{i}]") for i, b in enumerate(frame.bodies)]
        self._write_record(rec)

    def write_truth(self, frame: TruthFrame) -> None:
        """Append one ground-truth frame (world-frame joints of every person, true time)."""
        _check_finite(frame.positions, "truth.positions")
        self._write_record(
            {
                "type": "truth",
                "t_ns": int(frame.t_ns),
                "ids": frame.person_ids,
                "p": _round(frame.positions, POSITION_DECIMALS),
            }
        )

    def write_truth_extrinsics(
        self, sensors: Mapping[str, SensorTruth], t_ns: int | None = None
    ) -> None:
        """Append the true cam2world and clock error of some or all sensors (a truth record).

        sensors: sensor id -> :class:`SensorTruth`; every id must be in the rig.
        t_ns: true time from which the values hold (None = the whole recording).
        """
        unknown = set(sensors) - self._sensor_ids
        if unknown:
            raise ValueError(f"truth_extrinsics: sensors {sorted(unknown)} are not in the rig")
        rec: dict[str, Any] = {"type": "truth_extrinsics"}
        if t_ns is not None:
            rec["t_ns"] = int(t_ns)
        rec["sensors"] = {sid: _encode_sensor_truth(sid, st) for sid, st in sensors.items()}
        self._write_record(rec)

    def flush(self, fsync: bool = True) -> None:
        """Push everything written so far to the ``.tmp`` file (and to disk with ``fsync``)."""
        self._check_open()
        self._out.flush()  # GzipFile.flush does a zlib Z_SYNC_FLUSH: the stream stays readable
        if self._out is not self._raw:
            self._raw.flush()
        if fsync:
            os.fsync(self._raw.fileno())
        self._last_sync = time.monotonic()

    def close(self) -> None:
        """Write the end record, fsync, and rename ``<path>.tmp`` to ``path``. Idempotent."""
        if self._closed:
            return
        try:
            self._write(orjson.dumps({"type": "end", "counts": self.counts}, option=_DUMPS_OPTIONS))
        except BaseException:
            self.abort()
            raise
        self._finish()
        os.replace(self.tmp_path, self.path)
        _fsync_dir(self.path.parent)

    def abort(self) -> None:
        """Flush and close without an end record, leaving the truncated ``<path>.tmp``."""
        if self._closed:
            return
        self._finish()
        log.warning("recording aborted; the unfinished file is kept at %s", self.tmp_path)

    # -- internals ------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is closed")

    def _write_record(self, rec: dict) -> None:
        self._check_open()
        line = orjson.dumps(rec, option=_DUMPS_OPTIONS)
        self._write(line)
        self._counts[rec["type"]] += 1
        if (
            self._sync_interval_s is not None
            and time.monotonic() - self._last_sync >= self._sync_interval_s
        ):
            self.flush()

    def _write(self, line: bytes) -> None:
        self._out.write(line)

    def _finish(self) -> None:
        self._closed = True
        try:
            if self._out is not self._raw:
                self._out.close()  # writes the gzip trailer; leaves the raw file open
            self._raw.flush()
            os.fsync(self._raw.fileno())
        finally:
            self._raw.close()


def _fsync_dir(directory: Path) -> None:
    """Make a rename durable (POSIX); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


def _decode_header(d: Mapping) -> RecordingHeader:
    fmt = _get(d, "format", "")
    if fmt != FORMAT_NAME:
        raise _FieldError("format", f"expected {FORMAT_NAME!r}, got {fmt!r}")
    version = _int(_get(d, "version", ""), "version")
    if version != FORMAT_VERSION:
        raise _FieldError(
            "version", f"unsupported version {version} (this reader reads {FORMAT_VERSION})"
        )
    created = _str(_get(d, "created_utc", ""), "created_utc")
    rig = _get(d, "rig", "")
    raw_sensors = _get(rig, "sensors", "rig")
    if not isinstance(raw_sensors, list):
        raise _FieldError("rig.sensors", f"expected an array, got {raw_sensors!r:.40}")
    sensors = tuple(
        sensor_info_from_dict(s, f"rig.sensors[{i}]") for i, s in enumerate(raw_sensors)
    )
    ids = [s.sensor_id for s in sensors]
    if len(set(ids)) != len(ids):
        raise _FieldError("rig.sensors", f"duplicate sensor ids in {ids}")
    description = _str(rig.get("description", ""), "rig.description")
    meta = d.get("meta", {})
    if not isinstance(meta, dict):
        raise _FieldError("meta", f"expected an object, got {meta!r:.40}")
    return RecordingHeader(version, created, sensors, description, meta)


def _decode_bodies(d: Mapping, sensor_ids: frozenset[str]) -> BodyRecord:
    sensor = _str(_get(d, "sensor", ""), "sensor")
    if sensor not in sensor_ids:
        raise _FieldError("sensor", f"{sensor!r} is not a sensor of the header's rig")
    seq = _int(_get(d, "seq", ""), "seq", lo=0)
    t_capture = _int(_get(d, "t_capture_ns", ""), "t_capture_ns")
    t_arrival = _opt_int(d, "t_arrival_ns")
    raw_bodies = _get(d, "bodies", "")
    if not isinstance(raw_bodies, list):
        raise _FieldError("bodies", f"expected an array, got {raw_bodies!r:.40}")
    bodies = []
    for i, b in enumerate(raw_bodies):
        w = f"bodies[{i}]"
        tid = _int(_get(b, "id", w), f"{w}.id", lo=0, hi=_UINT64_MAX)
        p = _array(_get(b, "p", w), (JOINT_COUNT, 3), f"{w}.p")
        s = _states(_get(b, "s", w), f"{w}.s")
        q = _array(_get(b, "q", w), (JOINT_COUNT, 4), f"{w}.q")
        bodies.append(Body(tid, p, s, q))
    return BodyRecord(BodyFrame(sensor, seq, t_capture, tuple(bodies)), t_arrival)


def _decode_truth(d: Mapping) -> TruthFrame:
    t_ns = _int(_get(d, "t_ns", ""), "t_ns")
    ids = _get(d, "ids", "")
    if not isinstance(ids, list):
        raise _FieldError("ids", f"expected an array of person ids, got {ids!r:.40}")
    for i, pid in enumerate(ids):
        _int(pid, f"ids[{i}]", lo=-(2**63), hi=2**63 - 1)
    p = _array(_get(d, "p", ""), (len(ids), JOINT_COUNT, 3), "p")
    return TruthFrame(t_ns, np.asarray(ids, dtype=np.int64), p)


def _decode_truth_extrinsics(d: Mapping, sensor_ids: frozenset[str]) -> TruthExtrinsics:
    t_ns = _opt_int(d, "t_ns")
    raw = _get(d, "sensors", "")
    if not isinstance(raw, dict):
        raise _FieldError("sensors", f"expected an object, got {raw!r:.40}")
    out: dict[str, SensorTruth] = {}
    for sid, st in raw.items():
        w = f"sensors.{sid}"
        if sid not in sensor_ids:
            raise _FieldError(w, f"{sid!r} is not a sensor of the header's rig")
        c2w = _get(st, "cam2world", w)
        try:
            transform = RigidTransform.from_dict(c2w)
        except (ValueError, TypeError) as e:
            raise _FieldError(f"{w}.cam2world", str(e)) from None
        offset, drift, epoch = (st.get(k) for k in ("offset_ns", "drift_ppm", "epoch_ns"))
        out[sid] = SensorTruth(
            transform,
            None if offset is None else _int(offset, f"{w}.offset_ns"),
            None if drift is None else _float(drift, f"{w}.drift_ppm"),
            None if epoch is None else _int(epoch, f"{w}.epoch_ns"),
        )
    return TruthExtrinsics(out, t_ns)


def _open_lines(path: Path) -> Iterator[tuple[int, bytes, bool]]:
    """(line number, line without newline, had a newline) for each line; gzip sniffed by magic.

    A compressed stream that ends early stops the iteration quietly (the caller sees no end
    record and reports the file as truncated); corrupt compressed data raises RecordingError.
    """
    with open(path, "rb") as raw:
        compressed = raw.read(2) == _GZIP_MAGIC
        raw.seek(0)
        if not compressed:
            for n, line in enumerate(raw, start=1):
                yield n, line.rstrip(b"\r\n"), line.endswith(b"\n")
            return
        n = 0
        try:
            with gzip.GzipFile(fileobj=raw, mode="rb") as stream:
                for n, line in enumerate(stream, start=1):
                    yield n, line.rstrip(b"\r\n"), line.endswith(b"\n")
        except EOFError as e:
            log.warning("%s: compressed stream ends early after line %d (%s)", path, n, e)
        except (gzip.BadGzipFile, zlib.error) as e:
            raise RecordingError(path, n + 1, None, f"corrupt gzip data ({e})") from None


def iter_records(
    path: str | os.PathLike, include_truth: bool = True, strict: bool = False
) -> Iterator[Record]:
    """Stream a recording: a :class:`RecordingHeader`, then records in file order, then a
    :class:`RecordingEnd`.

    Yields :class:`BodyRecord`, :class:`~fusionkit.frames.TruthFrame` and
    :class:`TruthExtrinsics`; with ``include_truth=False`` truth records are skipped unparsed
    (only counted). The last item is always a :class:`RecordingEnd`; ``truncated`` is True when
    the file has no end record (a crashed or unfinished writer). With ``strict=True`` a truncated
    file raises :class:`RecordingError` instead, after everything before it was yielded.

    Raises :class:`RecordingError` (file, line, field) for anything malformed.
    Compression is detected from the file's first bytes, so ``<name>.gz.tmp`` reads too.
    """
    path = Path(path)
    header: RecordingHeader | None = None
    sensor_ids: frozenset[str] = frozenset()
    counts = dict.fromkeys(_COUNTED_TYPES, 0)
    end_seen = False
    last_line = 0
    for n, line, ended in _open_lines(path):
        last_line = n
        if end_seen:
            if line.strip():
                raise RecordingError(path, n, None, "content after the end record")
            continue
        try:
            d = orjson.loads(line)
        except orjson.JSONDecodeError as e:
            if not ended:  # a half-written last line: the file is truncated, not corrupt
                log.warning("%s:%d: incomplete last line ignored", path, n)
                break
            raise RecordingError(path, n, None, f"not valid JSON ({e})") from None
        try:
            if not isinstance(d, dict):
                raise _FieldError("record", f"expected a JSON object, got {type(d).__name__}")
            rtype = d.get("type")
            if header is None:
                if rtype != "header":
                    raise _FieldError("type", f"missing header: line 1 has type {rtype!r}")
                header = _decode_header(d)
                sensor_ids = frozenset(s.sensor_id for s in header.sensors)
                yield header
                continue
            if rtype not in _RECORD_TYPES:
                raise _FieldError("type", f"unknown record type {rtype!r}")
            if rtype == "header":
                raise _FieldError("type", "a second header")
            if rtype == "end":
                _check_end_counts(d, counts)
                end_seen = True
                continue
            counts[rtype] += 1
            if rtype == "bodies":
                record: Record = _decode_bodies(d, sensor_ids)
            elif not include_truth:
                continue
            elif rtype == "truth":
                record = _decode_truth(d)
            else:
                record = _decode_truth_extrinsics(d, sensor_ids)
        except _FieldError as e:
            raise RecordingError(path, n, e.field, e.msg) from None
        except ValueError as e:  # a frames.py constructor; should be unreachable after checks
            raise RecordingError(path, n, None, str(e)) from None
        yield record
    if header is None:
        raise RecordingError(path, 1, "type", "missing header: the file is empty")
    if end_seen:
        yield RecordingEnd(counts, truncated=False)
        return
    msg = f"truncated: no end record after line {last_line}"
    if strict:
        raise RecordingError(path, last_line, None, msg)
    log.warning("%s: %s; returning the %d records read", path, msg, sum(counts.values()))
    yield RecordingEnd(None, truncated=True)


def _check_end_counts(d: Mapping, counts: Mapping[str, int]) -> None:
    raw = _get(d, "counts", "")
    if not isinstance(raw, dict):
        raise _FieldError("counts", f"expected an object, got {raw!r:.40}")
    for k in _COUNTED_TYPES:
        want = _int(raw.get(k, 0), f"counts.{k}", lo=0)
        if want != counts[k]:
            raise _FieldError(f"counts.{k}", f"end record says {want}, the file holds {counts[k]}")


@dataclass(frozen=True)
class Recording:
    """A whole recording in memory (see :func:`read_recording`).

    body_records: every ``bodies`` record in file order (all sensors interleaved, as written).
    truth, truth_extrinsics: the truth records in file order; empty when read with
    ``include_truth=False`` (then ``include_truth`` is False too).
    truncated: the file had no end record.
    """

    path: Path
    header: RecordingHeader
    body_records: tuple[BodyRecord, ...]
    truth: tuple[TruthFrame, ...]
    truth_extrinsics: tuple[TruthExtrinsics, ...]
    include_truth: bool
    truncated: bool

    @property
    def sensors(self) -> tuple[SensorInfo, ...]:
        return self.header.sensors

    @property
    def meta(self) -> dict:
        return self.header.meta

    def frames(self, sensor_id: str) -> list[BodyFrame]:
        """The body frames of one sensor, in file order. KeyError for a sensor not in the rig."""
        if sensor_id not in {s.sensor_id for s in self.header.sensors}:
            raise KeyError(f"{sensor_id!r} is not a sensor of {self.path}")
        return [r.frame for r in self.body_records if r.frame.sensor_id == sensor_id]

    def iter_frames(self, sensor_id: str | None = None) -> Iterator[BodyFrame]:
        """Body frames in file order, of one sensor or (None) of all."""
        for r in self.body_records:
            if sensor_id is None or r.frame.sensor_id == sensor_id:
                yield r.frame

    def frames_by_sensor(self) -> dict[str, list[BodyFrame]]:
        """sensor id -> its body frames in file order (every rig sensor present, maybe empty)."""
        out: dict[str, list[BodyFrame]] = {s.sensor_id: [] for s in self.header.sensors}
        for r in self.body_records:
            out[r.frame.sensor_id].append(r.frame)
        return out


def read_recording(
    path: str | os.PathLike, include_truth: bool = True, strict: bool = False
) -> Recording:
    """Read a whole recording into memory; see :func:`iter_records` for the rules.

    A truncated file gives ``Recording.truncated == True`` (or raises with ``strict=True``).
    """
    header: RecordingHeader | None = None
    bodies: list[BodyRecord] = []
    truth: list[TruthFrame] = []
    extrinsics: list[TruthExtrinsics] = []
    truncated = False
    for rec in iter_records(path, include_truth=include_truth, strict=strict):
        if isinstance(rec, BodyRecord):
            bodies.append(rec)
        elif isinstance(rec, TruthFrame):
            truth.append(rec)
        elif isinstance(rec, TruthExtrinsics):
            extrinsics.append(rec)
        elif isinstance(rec, RecordingHeader):
            header = rec
        else:
            truncated = rec.truncated
    assert header is not None  # iter_records raises without one
    return Recording(
        Path(path), header, tuple(bodies), tuple(truth), tuple(extrinsics), include_truth, truncated
    )
