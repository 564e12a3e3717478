"""`RecordingWriter`: a recording written atomically, synced every few seconds (`.recording`)."""

from __future__ import annotations

import gzip
import io
import logging
import os
import time
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson

from fusionkit.frames import BodyFrame, SensorInfo, TruthFrame

from .recording_codec import _check_finite, _encode_body, _encode_sensor_truth, _round
from .recording_fields import sensor_info_to_dict
from .recording_types import (
    _COUNTED_TYPES,
    FORMAT_NAME,
    FORMAT_VERSION,
    POSITION_DECIMALS,
    SensorTruth,
)

log = logging.getLogger(__name__)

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
            self._raw: io.BufferedWriter = open(self.tmp_path, "xb")  # noqa: SIM115 - closed by close()
        except FileExistsError:
            raise FileExistsError(
                f"{self.tmp_path} exists: an unfinished recording (a crashed writer?) — read it "
                "with read_recording(), then move or delete it"
            ) from None
        self._out: io.BufferedIOBase = (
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
