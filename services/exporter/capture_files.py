"""The files of one capture, written incrementally so that a killed exporter loses at most the
last flush, and the repair of a capture a killed exporter left behind.

A capture is a folder ``<capture dir>/<name>/``:

* ``capture.json``: the manifest (written atomically at the start and at the stop): name,
  state (``recording``, ``finished``, ``interrupted`` once repaired after a kill, ``failed``),
  start and stop times, frames, duration, and per user its BVH file, first ``seq``, first frame
  on the time line and frames.
* ``frames.jsonl``: every fused frame received, as v1 JSON lines (fusionkit.export.capture_json).
* ``user-<id>.bvh``: one per user (fusionkit.export.bvh_writer), from the frame the user first
  appears in, created by the first write after ``length_window_s`` of the user's frames. Its
  bone lengths are the median over the user's frames so far (the registered ones once there
  are ``length_window_s`` of them; at most :data:`MAX_LENGTH_FRAMES`), the header rewritten
  with them at every write (the rotations do not depend on them). The files share the
  capture's time line (:class:`fusionkit.export.take.TimeLine`, by fused time): a tick the
  fuser skipped or a frame the exporter missed (whole periods, at most
  :data:`MAX_FILL_FRAMES`) and a frame without the user repeat the user's last pose (counted),
  so frame ``k`` of a user's file is the time line's frame ``first_frame + k``.

Every :meth:`CaptureFiles.write` appends whole lines (one ``pwrite`` per file), then rewrites
each BVH's header in place (one ``pwrite``: its size never changes, the ``Frames:`` field is
fixed-width and the offsets print in a fixed width), then fsyncs. A kill between the two leaves
a BVH with more lines than its ``Frames:`` says (Blender reads all lines; the reader here
refuses it until :func:`repair_capture` fixes the count, which the exporter runs on every
capture still marked ``recording`` when it starts). Worker thread only: the exporter calls it
from one thread at a time.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from fusionkit.atomic import write_atomic
from fusionkit.export.bvh_writer import (
    FRAMES_FIELD_WIDTH,
    BvhEncoder,
    KinectBvhSkeleton,
    bvh_header,
    frame_bone_lengths,
    frames_field,
    median_bone_lengths,
    motion_lines,
)
from fusionkit.export.capture_json import capture_header, frame_line
from fusionkit.export.frame_v1 import Marker, RigidBody
from fusionkit.export.take import MAX_FILL_FRAMES, TimeLine
from fusionkit.mesh.messages import FusedFrameMsg
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "FRAMES_FILE",
    "MANIFEST",
    "MAX_FILL_FRAMES",
    "CaptureFiles",
    "read_manifest",
    "repair_capture",
]

MANIFEST = "capture.json"
FRAMES_FILE = "frames.jsonl"
_NAN_POSE = np.full((JOINT_COUNT, 3), np.nan)
#: The markers and rigid bodies that go with a frame (fusionkit.export.frame_v1).
Extras = tuple[Sequence[Marker], Sequence[RigidBody]]
#: A user's bone lengths are the median over at most this many of its frames (5 min at 30 Hz).
MAX_LENGTH_FRAMES = 9000


def _bvh_file(user_id: int) -> str:
    return f"user-{user_id}.bvh"


class _AppendFile:
    """A new file written by whole appends at its tracked end, with in-place patches."""

    def __init__(self, path: Path) -> None:
        self.path = path
        # not O_APPEND: Linux's pwrite appends on such a file whatever the offset
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        self.end = 0

    def append(self, data: bytes) -> None:
        self.patch(self.end, data)
        self.end += len(data)

    def patch(self, offset: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.pwrite(self.fd, view, offset)
            view, offset = view[n:], offset + n

    def sync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


@dataclass
class _UserTrack:
    """One user's BVH: poses gather for a batch (encoded in one go: the encoder is vectorised
    over frames), wait for the bone-length window, then go to the open file; the bone lengths
    are re-estimated as frames come and the header rewritten with them in place."""

    user_id: int
    first_seq: int
    first_frame: int  # its frame 0 on the capture's time line
    batch: list[np.ndarray] = field(default_factory=list)  # this write's poses
    pending: list[np.ndarray] = field(default_factory=list)  # poses before the window filled
    lengths: list[np.ndarray] = field(default_factory=list)  # (25,) per frame with the user
    registered: list[bool] = field(default_factory=list)  # ... and whether it was registered
    encoder: BvhEncoder | None = None
    file: _AppendFile | None = None
    header_size: int = 0
    frame_time_s: float = 0.0
    frames: int = 0  # motion lines made (the Frames: count once flushed)
    written: int = 0  # motion lines on disk
    held: int = 0  # frames that repeat the last pose (user absent, or filled)
    text: list[str] = field(default_factory=list)  # motion lines of the batch being written

    def add(self, positions: np.ndarray, registered: bool) -> None:
        """One frame's (25, 3) positions (all NaN: the user is absent, the pose holds)."""
        self.batch.append(positions)
        if len(self.lengths) < MAX_LENGTH_FRAMES and not np.isnan(positions).all():
            self.lengths.append(frame_bone_lengths(positions)[0])
            self.registered.append(registered)

    def repeat(self, n: int) -> None:
        """``n`` frames holding the last pose (frames missing from the time line)."""
        self.batch.extend([_NAN_POSE] * n)
        self.held += n

    def bone_lengths(self, window: int) -> np.ndarray:
        """The median over the frames so far: the registered ones once there are ``window``
        of them (an unregistered mesh fuses one sensor's skeleton at a time)."""
        L, reg = np.array(self.lengths), np.array(self.registered, dtype=bool)
        return median_bone_lengths(L[reg] if reg.sum() >= window else L)

    def encode(self, window: int, frame_time_s: float, folder: Path) -> None:
        """Encode the batch; the first time ``window`` poses are there, open the file."""
        if not self.batch:
            return
        if self.encoder is None:
            self.pending += self.batch
            self.batch = []
            if len(self.pending) >= window:
                self.begin(frame_time_s, folder, window)
            return
        self._rows(self.encoder.encode(np.stack(self.batch)))
        self.batch = []

    def begin(self, frame_time_s: float, folder: Path, window: int) -> None:
        """The file, its header and the lines of every pose so far."""
        pending = np.stack(self.pending + self.batch)
        skeleton = KinectBvhSkeleton(self.bone_lengths(window))
        self.encoder = BvhEncoder(skeleton)  # the rotations need no bone lengths
        self.frame_time_s = frame_time_s
        header = bvh_header(skeleton, frame_time_s).encode("ascii")
        self.header_size = len(header)
        self.file = _AppendFile(folder / _bvh_file(self.user_id))
        self.file.append(header)
        self.pending, self.batch = [], []
        self._rows(self.encoder.encode(pending))

    def _rows(self, rows: np.ndarray) -> None:
        self.text.append(motion_lines(rows))
        self.frames += len(rows)

    def flush(self, window: int) -> None:
        """Append the batch's lines, then rewrite the header (the Frames: count, the bone
        lengths so far; the same size) in place, then fsync."""
        if self.file is None or not self.text:
            return
        self.file.append("".join(self.text).encode("ascii"))
        self.text = []
        skeleton = KinectBvhSkeleton(self.bone_lengths(window))
        header = bvh_header(skeleton, self.frame_time_s, self.frames).encode("ascii")
        if len(header) != self.header_size:  # cannot happen (fixed-width fields): say so
            raise ValueError(f"{self.file.path}: the BVH header changed size")
        self.file.patch(0, header)
        self.file.sync()
        self.written = self.frames

    def summary(self) -> dict[str, Any]:
        return {
            "user_id": self.user_id,
            "bvh": _bvh_file(self.user_id) if self.file is not None else None,
            "first_seq": self.first_seq,
            "first_frame": self.first_frame,
            "frames": self.written,
            "held_frames": self.held,
        }


class CaptureFiles:
    """One capture's folder (see the module doc), created at once (FileExistsError if a
    capture of that name exists).

    root: the capture folder's parent. users: keep only these user ids (None: all).
    length_window_s: seconds of a user's frames its bone lengths are estimated from.
    """

    def __init__(
        self,
        root: Path,
        name: str,
        users: frozenset[int] | None = None,
        length_window_s: float = 0.5,
    ) -> None:
        self.name = name
        self.folder = Path(root) / name
        self.folder.mkdir(parents=True, exist_ok=False)
        self.users = users
        self.length_window_s = length_window_s
        self.started_unix_s = time.time()
        self.stopped_unix_s: float | None = None
        self.state = "recording"
        self.error: str | None = None
        self.rate_hz: float | None = None
        self.frames = 0
        self.frames_filled = 0
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None
        self._line: TimeLine | None = None  # the BVH files' time line
        self._tracks: dict[int, _UserTrack] = {}
        self._json: _AppendFile | None = None
        self._write_manifest()

    # -- writing (worker thread) ----------------------------------------------------------

    def write(
        self, frames: Sequence[FusedFrameMsg], extras: Sequence[Extras] | None = None
    ) -> None:
        """Append a batch of fused frames (in seq order) to every file, then fsync. extras:
        per frame the markers and rigid bodies that go with it (None: none)."""
        if not frames:
            return
        if self._json is None:
            self.rate_hz = frames[0].rate_hz
            self._json = _AppendFile(self.folder / FRAMES_FILE)
            self._json.append(capture_header(self.name, self.started_unix_s, self.rate_hz))
        rate = self.rate_hz or frames[0].rate_hz
        window = max(1, round(self.length_window_s * rate))
        lines = []
        for i, frame in enumerate(frames):
            if self._line is None:
                self._line = TimeLine(rate)
            missing = self._line.place(frame.t_ns)  # ticks skipped or frames missed: held
            self.frames_filled += missing
            for track in self._tracks.values():
                track.repeat(missing)
            present = {u.user_id: u for u in frame.users}
            for uid in present:
                if uid not in self._tracks and (self.users is None or uid in self.users):
                    self._tracks[uid] = _UserTrack(uid, frame.seq, self._line.length - 1)
            for uid, track in self._tracks.items():
                user = present.get(uid)
                if user is None:
                    track.held += 1
                pose = _NAN_POSE if user is None else np.asarray(user.positions)
                track.add(pose, frame.registered)
            lines.append(frame_line(frame, *(extras[i] if extras is not None else ((), ()))))
        self._json.append(b"".join(lines))
        self._json.sync()
        # what the summary tells is on disk
        self.frames += len(frames)
        self.first_t_ns = frames[0].t_ns if self.first_t_ns is None else self.first_t_ns
        self.last_t_ns = frames[-1].t_ns
        for track in self._tracks.values():
            track.encode(window, 1.0 / rate, self.folder)
            track.flush(window)

    def close(self, state: str = "finished", error: str | None = None) -> dict[str, Any]:
        """Write what is pending (a user seen for less than the window gets its file from the
        frames there are), close the files, write the final manifest and return it."""
        try:
            if self._json is not None:
                rate = self.rate_hz or 30.0
                for track in self._tracks.values():
                    window = max(1, round(self.length_window_s * rate))
                    if track.encoder is None and track.pending:
                        track.begin(1.0 / rate, self.folder, window)
                    track.flush(window)
        finally:
            for f in [self._json, *(t.file for t in self._tracks.values())]:
                if f is not None:
                    f.close()
            self.state, self.error = state, error
            self.stopped_unix_s = time.time()
            self._write_manifest()
        return self.summary()

    # -- what it holds --------------------------------------------------------------------

    @property
    def duration_s(self) -> float:
        """Seconds of fused time captured (first to last frame, plus one period)."""
        if self.first_t_ns is None or self.last_t_ns is None or not self.rate_hz:
            return 0.0
        return (self.last_t_ns - self.first_t_ns) / 1e9 + 1.0 / self.rate_hz

    def summary(self) -> dict[str, Any]:
        """The manifest's content (JSON-ready)."""
        return {
            "name": self.name,
            "state": self.state,
            "error": self.error,
            "started_unix_s": round(self.started_unix_s, 3),
            "stopped_unix_s": _rounded(self.stopped_unix_s),
            "rate_hz": self.rate_hz,
            "frames": self.frames,
            "frames_filled": self.frames_filled,
            "duration_s": round(self.duration_s, 3),
            "users_filter": None if self.users is None else sorted(self.users),
            "json": FRAMES_FILE if self._json is not None else None,
            "users": [t.summary() for t in self._tracks.values()],
        }

    def _write_manifest(self) -> None:
        data = orjson.dumps(self.summary(), option=orjson.OPT_INDENT_2)
        write_atomic(self.folder / MANIFEST, data + b"\n")


def _rounded(t: float | None) -> float | None:
    return None if t is None else round(t, 3)


def read_manifest(folder: Path) -> dict[str, Any]:
    """A capture's manifest; ValueError naming the file when it is not one."""
    path = Path(folder) / MANIFEST
    try:
        manifest = orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if type(manifest) is not dict or type(manifest.get("name")) is not str:
        raise ValueError(f"{path}: not a capture manifest (no name)")
    return manifest


def _cut_to_last_line(path: Path) -> bytes:
    """The file's bytes up to its last newline; a partial last line is cut off the file."""
    data = path.read_bytes()
    keep = data.rfind(b"\n") + 1
    if keep < len(data):
        os.truncate(path, keep)
    return data[:keep]


def _repair_bvh(path: Path) -> int:
    """Frames: set to the number of whole motion lines (a partial one cut off); returns it."""
    data = _cut_to_last_line(path)
    head = data.find(b"\nFrame Time:")
    at = data.find(b"\nFrames: ")
    if head < 0 or at < 0:
        raise ValueError(f"{path}: no MOTION header")
    body = data[data.index(b"\n", head + 1) + 1 :]
    n = sum(1 for line in body.split(b"\n") if line.strip())
    with open(path, "r+b") as f:
        f.seek(at + len(b"\nFrames: "))
        f.write(frames_field(n).encode("ascii")[:FRAMES_FIELD_WIDTH])
        f.flush()
        os.fsync(f.fileno())
    return n


def repair_capture(folder: Path) -> dict[str, Any]:
    """Make a capture a killed exporter left (manifest state ``recording``) whole: cut partial
    last lines, set each BVH's Frames: count, count the frames, and mark it ``interrupted``.
    Returns the new manifest. Parses only the lines it needs (header, first, last, and each
    user's first frame), so a long capture is repaired in about the time it takes to read."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    frames_path = folder / FRAMES_FILE
    lines: list[bytes] = []
    rate = None
    if frames_path.exists():
        header, *lines = _cut_to_last_line(frames_path).split(b"\n")[:-1]
        rate = orjson.loads(header).get("rate_hz") if header.strip() else None
    lines = [line for line in lines if line.strip()]
    users = []
    for path in sorted(folder.glob("user-*.bvh")):
        uid = int(path.stem.removeprefix("user-"))
        # the first frame with this user: orjson writes '"user_id":<id>,' with no spaces
        tag = b'"user_id":%d,' % uid
        first = next((orjson.loads(x)["seq"] for x in lines if tag in x), 0)
        users.append({"user_id": uid, "bvh": path.name, "first_seq": first, "frames": 0})
        users[-1]["frames"] = _repair_bvh(path)
    duration = 0.0
    if lines and rate:
        t0, t1 = (orjson.loads(lines[k])["t_ns"] for k in (0, -1))
        duration = (t1 - t0) / 1e9 + 1.0 / rate
    manifest.update(
        state="interrupted",
        rate_hz=rate,
        frames=len(lines),
        duration_s=round(duration, 3),
        json=FRAMES_FILE if frames_path.exists() else None,
        users=users,
    )
    write_atomic(folder / MANIFEST, orjson.dumps(manifest, option=orjson.OPT_INDENT_2) + b"\n")
    return manifest
