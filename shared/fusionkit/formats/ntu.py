"""Reader of NTU RGB+D ``.skeleton`` files: real Kinect v2 body tracking, as the SDK reported it.

NTU RGB+D (Shahroudy et al., CVPR 2016) recorded every action with three Kinect v2 sensors at
once and stored each sensor's body stream as a text file named ``SsssCcccPpppRrrrAaaa.skeleton``
(setup, camera, performer, replication, action). The layout, one item per line::

    <frame count>
    per frame:
      <body count>
      per body:
        bodyID clipedEdges handLeftConfidence handLeftState handRightConfidence
            handRightState isResticted leanX leanY trackingState          (10 values)
        <joint count>                                                      (25)
        per joint, in Kinect v2 JointType order:
          x y z depthX depthY colorX colorY orientW orientX orientY orientZ trackingState

``x y z`` are Kinect camera space in metres (the same space as :class:`~fusionkit.frames.Body`),
``depthX depthY`` pixels in the 512 x 424 depth/IR image, ``colorX colorY`` pixels in the
1920 x 1080 colour image, the orientation a quaternion (w, x, y, z) and the tracking state 0..2.
``bodyID`` is the SDK's unsigned 64-bit tracking id.

:func:`write_ntu_skeleton` writes body frames in the same layout (the simulator's takes as the
data set's files, for the offline path's tests and for trying it without the data set).

:func:`read_ntu_skeleton` gives :class:`~fusionkit.frames.BodyFrame` objects at 30 fps;
:func:`read_ntu_skeleton_detailed` also keeps, per body, the 2-D joint pixels and the body-level
fields that have no place in a :class:`~fusionkit.frames.Body`. Any deviation from the layout
raises :class:`NtuFormatError` with the file, the 1-based line number and what was expected.
Blank lines are skipped (line numbers stay those of the file).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusionkit.frames import Body, BodyFrame
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "NTU_FPS",
    "NtuFormatError",
    "NtuBodyInfo",
    "NtuFrame",
    "NtuName",
    "frame_time_ns",
    "parse_ntu_name",
    "read_ntu_skeleton",
    "read_ntu_skeleton_detailed",
    "write_ntu_skeleton",
]

#: The Kinect v2 body stream rate at which NTU RGB+D was recorded.
NTU_FPS = 30
_UINT64_MAX = 2**64 - 1
_BODY_FIELDS = 10
_JOINT_FIELDS = 12


class NtuFormatError(ValueError):
    """A ``.skeleton`` file does not follow the NTU RGB+D layout.

    ``path`` and ``line`` (1-based; None when the problem is not on one line) say where; the
    message reads ``<path>: line <n>: <what was expected>``.
    """

    def __init__(self, path: str | os.PathLike, line: int | None, msg: str):
        self.path = Path(path)
        self.line = line
        super().__init__(f"{self.path}: line {line}: {msg}" if line else f"{self.path}: {msg}")


@dataclass(frozen=True)
class NtuBodyInfo:
    """What NTU stores about a body beyond :class:`~fusionkit.frames.Body`.

    depth_xy: (25, 2) float64 joint pixels in the depth/IR image (512 x 424).
    color_xy: (25, 2) float64 joint pixels in the colour image (1920 x 1080).
    The rest are the SDK's body fields as stored: clipped_edges (FrameEdges bit mask),
    hand confidences (0 low, 1 high) and hand states (0 unknown, 1 not tracked, 2 open,
    3 closed, 4 lasso), is_restricted, lean (2,) (leanX, leanY in -1..1) and the body's
    tracking state.
    """

    depth_xy: np.ndarray
    color_xy: np.ndarray
    clipped_edges: int
    hand_left_confidence: int
    hand_left_state: int
    hand_right_confidence: int
    hand_right_state: int
    is_restricted: int
    lean: np.ndarray
    tracking_state: int


@dataclass(frozen=True)
class NtuFrame:
    """One frame of a ``.skeleton`` file: the BodyFrame and, aligned with ``frame.bodies``, the
    extra per-body data."""

    frame: BodyFrame
    info: tuple[NtuBodyInfo, ...]


@dataclass(frozen=True)
class NtuName:
    """The fields of an NTU file name ``SsssCcccPpppRrrrAaaa`` (all 1-based, as in the name)."""

    setup: int
    camera: int
    performer: int
    replication: int
    action: int


_NAME = re.compile(r"S(\d{3})C(\d{3})P(\d{3})R(\d{3})A(\d{3})")


def parse_ntu_name(path: str | os.PathLike) -> NtuName:
    """Parse ``S001C002P003R001A004`` from a file name; ValueError when it does not match.

    Files that differ only in ``camera`` are the same performance seen by the three sensors.
    """
    m = _NAME.search(Path(path).name)
    if m is None:
        raise ValueError(f"{path}: not an NTU RGB+D file name (SsssCcccPpppRrrrAaaa)")
    return NtuName(*(int(g) for g in m.groups()))


def frame_time_ns(index: int, start_ns: int = 0) -> int:
    """Capture time of frame ``index`` at 30 fps: ``start_ns + round(index * 1e9 / 30)``, exact
    integer arithmetic (33_333_333 or 33_333_334 ns apart)."""
    return start_ns + (index * 1_000_000_000 * 2 + NTU_FPS) // (2 * NTU_FPS)


class _Lines:
    """The file's non-blank lines with their 1-based numbers, for error messages."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self._it: Iterator[tuple[int, str]] = (
            (n, s) for n, s in enumerate(text.splitlines(), start=1) if s.strip()
        )
        self.last = 0

    def next(self, expected: str) -> tuple[int, list[str]]:
        try:
            n, s = next(self._it)
        except StopIteration:
            raise self.error(
                self.last + 1, f"unexpected end of file: expected {expected}"
            ) from None
        self.last = n
        return n, s.split()

    def rest(self) -> tuple[int, str] | None:
        return next(self._it, None)

    def error(self, line: int | None, msg: str) -> NtuFormatError:
        return NtuFormatError(self.path, line, msg)


def _count(lines: _Lines, what: str) -> int:
    n, vals = lines.next(f"the {what} (one integer)")
    if len(vals) != 1:
        raise lines.error(n, f"expected the {what} (one integer), got {len(vals)} values")
    v = _as_int(lines, n, vals[0], what)
    if v < 0:
        raise lines.error(n, f"expected a non-negative {what}, got {v}")
    return v


def _as_int(lines: _Lines, n: int, s: str, what: str) -> int:
    try:
        return int(s)
    except ValueError:
        raise lines.error(n, f"expected an integer for {what}, got {s!r}") from None


def _as_float(lines: _Lines, n: int, s: str, what: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise lines.error(n, f"expected a number for {what}, got {s!r}") from None
    if not math.isfinite(v):
        raise lines.error(n, f"expected a finite number for {what}, got {s!r}")
    return v


_JOINT_NAMES = (
    "x",
    "y",
    "z",
    "depthX",
    "depthY",
    "colorX",
    "colorY",
    "orientW",
    "orientX",
    "orientY",
    "orientZ",
)


def read_ntu_skeleton_detailed(
    path: str | os.PathLike, sensor_id: str = "ntu", start_ns: int = 0
) -> list[NtuFrame]:
    """Read a ``.skeleton`` file: every frame with its bodies and their NTU-only fields.

    sensor_id: the ``BodyFrame.sensor_id`` to give every frame.
    start_ns: capture time of frame 0; frame ``i`` is at :func:`frame_time_ns` ``(i, start_ns)``
    and has ``seq == i``.
    Raises :class:`NtuFormatError` (file, line, what was expected) on any deviation.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise NtuFormatError(path, None, f"not a text file ({e})") from None
    lines = _Lines(path, text)
    n_frames = _count(lines, "frame count")
    frames: list[NtuFrame] = []
    for f in range(n_frames):
        n_bodies = _count(lines, f"body count of frame {f + 1} of {n_frames}")
        bodies: list[Body] = []
        infos: list[NtuBodyInfo] = []
        for b in range(n_bodies):
            where = f"frame {f + 1}, body {b + 1} of {n_bodies}"
            body, info = _read_body(lines, where)
            bodies.append(body)
            infos.append(info)
        frame = BodyFrame(sensor_id, f, frame_time_ns(f, start_ns), tuple(bodies))
        frames.append(NtuFrame(frame, tuple(infos)))
    extra = lines.rest()
    if extra is not None:
        raise lines.error(
            extra[0], f"expected the end of file after {n_frames} frames, got {extra[1][:40]!r}"
        )
    return frames


def read_ntu_skeleton(
    path: str | os.PathLike, sensor_id: str = "ntu", start_ns: int = 0
) -> list[BodyFrame]:
    """Read a ``.skeleton`` file as body frames at 30 fps.

    Each :class:`~fusionkit.frames.Body` has ``tracking_id`` = NTU ``bodyID`` (a Python int,
    up to 2**64 - 1), positions (25, 3) in camera-space metres, states (25,) 0..2, orientations
    (25, 4) (w, x, y, z) as stored (the SDK writes all zeros for the end joints, which have
    no orientation). For the 2-D pixels and body fields use :func:`read_ntu_skeleton_detailed`.
    """
    return [f.frame for f in read_ntu_skeleton_detailed(path, sensor_id, start_ns)]


def _read_body(lines: _Lines, where: str) -> tuple[Body, NtuBodyInfo]:
    n, vals = lines.next(f"the header of {where} ({_BODY_FIELDS} values)")
    if len(vals) != _BODY_FIELDS:
        raise lines.error(
            n, f"expected {_BODY_FIELDS} values for a body header ({where}), got {len(vals)}"
        )
    body_id = _as_int(lines, n, vals[0], f"bodyID ({where})")
    if not 0 <= body_id <= _UINT64_MAX:
        raise lines.error(n, f"bodyID {body_id} is not an unsigned 64-bit integer ({where})")
    names: tuple[str, ...] = ("clipedEdges", "handLeftConfidence", "handLeftState")
    names += ("handRightConfidence", "handRightState", "isResticted")
    ints = [_as_int(lines, n, s, f"{k} ({where})") for s, k in zip(vals[1:7], names, strict=True)]
    lean = np.array([_as_float(lines, n, vals[i], f"lean ({where})") for i in (7, 8)])
    body_state = _as_int(lines, n, vals[9], f"trackingState ({where})")

    n, vals = lines.next(f"the joint count of {where}")
    if len(vals) != 1:
        raise lines.error(n, f"expected the joint count (one integer) of {where}")
    joint_count = _as_int(lines, n, vals[0], f"the joint count of {where}")
    if joint_count != JOINT_COUNT:
        raise lines.error(n, f"expected joint count {JOINT_COUNT} ({where}), got {joint_count}")

    data = np.empty((JOINT_COUNT, 11), dtype=np.float64)
    states = np.empty(JOINT_COUNT, dtype=np.int8)
    for j in range(JOINT_COUNT):
        jw = f"joint {j + 1} of {where}"
        n, vals = lines.next(f"{jw} ({_JOINT_FIELDS} values)")
        if len(vals) != _JOINT_FIELDS:
            raise lines.error(
                n, f"expected {_JOINT_FIELDS} values for a joint ({jw}), got {len(vals)}"
            )
        for k in range(11):
            data[j, k] = _as_float(lines, n, vals[k], f"{_JOINT_NAMES[k]} ({jw})")
        s = _as_int(lines, n, vals[11], f"trackingState ({jw})")
        if not 0 <= s <= 2:
            raise lines.error(n, f"expected a tracking state 0..2 ({jw}), got {s}")
        states[j] = s

    body = Body(body_id, data[:, 0:3].copy(), states, data[:, 7:11].copy())
    info = NtuBodyInfo(
        depth_xy=_ro(data[:, 3:5].copy()),
        color_xy=_ro(data[:, 5:7].copy()),
        clipped_edges=ints[0],
        hand_left_confidence=ints[1],
        hand_left_state=ints[2],
        hand_right_confidence=ints[3],
        hand_right_state=ints[4],
        is_restricted=ints[5],
        lean=_ro(lean),
        tracking_state=body_state,
    )
    return body, info


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def write_ntu_skeleton(path: str | os.PathLike, frames: Iterable[BodyFrame]) -> int:
    """Write ``frames`` (one sensor's, in order; their times are not stored: the reader puts
    frame i at i / 30 s) as a ``.skeleton`` file; returns the frame count.

    Positions, orientations, tracking states and ``bodyID`` (the tracking id) are written as
    the reader reads them back (positions to 0.1 um: ``%.7f``). What a :class:`Body` does not
    hold is written as the SDK's neutral values: depth and colour pixels 0, the body header
    ``0 0 0 0 0 0 0 0 2`` after the id (no clipped edges, hands unknown, no lean, tracked).
    NaN positions (the simulator's untracked joints) are written as 0 with state 0, as the
    SDK does. The file appears whole or not at all (written beside it, then renamed).
    """
    out = Path(path)
    lines: list[str] = []
    n = 0
    for frame in frames:
        n += 1
        lines.append(str(len(frame.bodies)))
        for body in frame.bodies:
            lines.append(f"{int(body.tracking_id)} 0 0 0 0 0 0 0 0 2")
            lines.append(str(JOINT_COUNT))
            P = np.asarray(body.positions, dtype=np.float64)
            ok = np.all(np.isfinite(P), axis=1)  # np.all: an array result for numpy's stubs
            states = np.where(ok, np.asarray(body.states), 0)
            P = np.where(ok[:, None], P, 0.0)
            Q = np.nan_to_num(np.asarray(body.orientations, dtype=np.float64))
            for j in range(JOINT_COUNT):
                x, y, z = P[j]
                w, qx, qy, qz = Q[j]
                lines.append(
                    f"{x:.7f} {y:.7f} {z:.7f} 0 0 0 0 {w:.7f} {qx:.7f} {qy:.7f} {qz:.7f} "
                    f"{int(states[j])}"
                )
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("\n".join([str(n), *lines]) + "\n")
    os.replace(tmp, out)
    return n
