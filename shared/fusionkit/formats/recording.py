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

The code is split along the format's seams and re-exported here: import from
``fusionkit.formats.recording``, whose ``__all__`` is the one list of the public names.
`.recording_types` holds the constants, the error and the record types; `.recording_fields` the
field validation and the SensorInfo / Intrinsics codecs; `.recording_codec` each record to and
from JSON; then `.recording_writer` and `.recording_reader`.
"""

from __future__ import annotations

from .recording_fields import (
    intrinsics_from_dict,
    intrinsics_to_dict,
    sensor_info_from_dict,
    sensor_info_to_dict,
)
from .recording_reader import Recording, iter_records, read_recording
from .recording_types import (
    FORMAT_NAME,
    FORMAT_VERSION,
    POSITION_DECIMALS,
    QUAT_DECIMALS,
    TRUTH_RECORD_TYPES,
    BodyRecord,
    Record,
    RecordingEnd,
    RecordingError,
    RecordingHeader,
    SensorTruth,
    TruthExtrinsics,
)
from .recording_writer import RecordingWriter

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
