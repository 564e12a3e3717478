"""Reading a recording: `iter_records` streams it, `read_recording` holds it in memory.

Every line is validated; the first problem raises `RecordingError` naming the file, the line
and the field. A file without its end record is truncated (see `.recording`).
"""

from __future__ import annotations

import gzip
import logging
import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import orjson

from fusionkit.frames import BodyFrame, SensorInfo, TruthFrame

from .recording_codec import (
    _check_end_counts,
    _decode_bodies,
    _decode_header,
    _decode_truth,
    _decode_truth_extrinsics,
)
from .recording_fields import _FieldError
from .recording_types import (
    _COUNTED_TYPES,
    _GZIP_MAGIC,
    _RECORD_TYPES,
    BodyRecord,
    Record,
    RecordingEnd,
    RecordingError,
    RecordingHeader,
    TruthExtrinsics,
)

log = logging.getLogger(__name__)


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
