"""The JSON capture file: the fused frames of a capture, one JSON object per line.

A capture's ``frames.jsonl`` (JSON Lines, UTF-8, ``\\n`` after every line)::

    {"format": "fusionkit-capture", "v": 1, "name": str, "started_unix_s": float,
     "rate_hz": float, "frame_model": "v1", "units": "m", "world": str}        <- line 1
    {"v": 1, "t_ns": ..., "seq": ..., "users": [...], "markers": [...],
     "rigid_bodies": [...]}                                                     <- one per frame

Line 1 is the header; every other line is one fused frame in the exporter's v1 frame model
(:func:`fusionkit.export.frame_v1.frame_v1`: the toolkit's data model of users with their 25
named joints, each with position, orientation, predicted error and contributing sensors, and
the markers and rigid bodies of that frame), in the order the fuser published them (``seq``
ascending, gaps where the exporter missed a frame).

Written incrementally: whole lines are appended, so a capture cut off (a killed exporter) is
still read to its last complete line; :func:`parse_capture` ignores a last line without its
newline (reported as ``truncated``) and refuses any other malformed line, naming it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from fusionkit.export.frame_v1 import Marker, RigidBody, frame_v1
from fusionkit.mesh.messages import FusedFrameMsg

__all__ = [
    "CAPTURE_FORMAT",
    "CAPTURE_VERSION",
    "CaptureFile",
    "capture_header",
    "frame_line",
    "parse_capture",
    "read_capture",
]

CAPTURE_FORMAT = "fusionkit-capture"
CAPTURE_VERSION = 1
_WORLD = "the main sensor's Kinect camera space: x to the camera's left, y up, z away from it"


def capture_header(name: str, started_unix_s: float, rate_hz: float) -> bytes:
    """Line 1 of ``frames.jsonl`` (with its newline). rate_hz: the fuser's output rate."""
    header = {
        "format": CAPTURE_FORMAT,
        "v": CAPTURE_VERSION,
        "name": name,
        "started_unix_s": round(float(started_unix_s), 6),
        "rate_hz": float(rate_hz),
        "frame_model": "v1",
        "units": "m",
        "world": _WORLD,
    }
    return orjson.dumps(header) + b"\n"


def frame_line(
    frame: FusedFrameMsg,
    markers: Iterable[Marker] = (),
    rigid_bodies: Iterable[RigidBody] = (),
) -> bytes:
    """One fused frame as a v1 JSON line (with its newline); NaN never appears (null)."""
    return orjson.dumps(frame_v1(frame, None, markers, rigid_bodies)) + b"\n"


@dataclass(frozen=True)
class CaptureFile:
    """A parsed ``frames.jsonl``: its header, its frames (v1 objects) and whether a last,
    incomplete line was left out."""

    header: dict[str, Any]
    frames: list[dict[str, Any]] = field(default_factory=list)
    truncated: bool = False

    @property
    def duration_s(self) -> float:
        """Seconds from the first frame to one period past the last (0 without frames)."""
        if not self.frames:
            return 0.0
        span = (self.frames[-1]["t_ns"] - self.frames[0]["t_ns"]) / 1e9
        return span + 1.0 / float(self.header["rate_hz"])


def parse_capture(data: bytes, source: str = "<bytes>") -> CaptureFile:
    """Parse a capture's bytes; ValueError naming the source and line when it is not one."""
    lines = data.split(b"\n")
    truncated = lines[-1] != b""  # the last write did not finish its line
    lines = lines[:-1]
    if not lines:
        raise ValueError(f"{source}: empty, expected a {CAPTURE_FORMAT} header line")
    rows: list[dict[str, Any]] = []
    for n, line in enumerate(lines, 1):
        try:
            row = orjson.loads(line)
        except orjson.JSONDecodeError as exc:
            raise ValueError(f"{source}, line {n}: not JSON ({exc})") from None
        if type(row) is not dict:
            raise ValueError(f"{source}, line {n}: expected a JSON object")
        rows.append(row)
    header = rows[0]
    if header.get("format") != CAPTURE_FORMAT or header.get("v") != CAPTURE_VERSION:
        raise ValueError(
            f"{source}, line 1: not a {CAPTURE_FORMAT} v{CAPTURE_VERSION} header "
            f"(format {header.get('format')!r}, v {header.get('v')!r})"
        )
    for n, row in enumerate(rows[1:], 2):
        if not isinstance(row.get("t_ns"), int) or not isinstance(row.get("users"), list):
            raise ValueError(f"{source}, line {n}: a frame needs integer t_ns and a users list")
    return CaptureFile(header, rows[1:], truncated)


def read_capture(path: str | Path) -> CaptureFile:
    """Read a capture's ``frames.jsonl`` (see :func:`parse_capture`), or ``fusionkit fuse``'s
    output, gzip-compressed when its name ends in ``.gz``."""
    path = Path(path)
    data = path.read_bytes()
    if path.name.endswith(".gz"):
        import gzip

        data = gzip.decompress(data)
    return parse_capture(data, str(path))
