"""BVH (Biovision Hierarchy) motion files: a strict reader and vectorised forward kinematics.

A BVH file has a ``HIERARCHY`` section (a tree of joints, each with an ``OFFSET`` from its parent
and a list of ``CHANNELS``) and a ``MOTION`` section (``Frames:``, ``Frame Time:``, then one line
of channel values per frame, in the order the channels were declared, depth first).

Conventions used here:

* Lengths stay in the file's unit; :meth:`BvhMotion.global_positions` takes a ``scale`` (e.g.
  metres per file unit). Rotations are in degrees in the file.
* A joint's local transform is ``T(offset + position channels) @ R``, where ``R`` is the product of
  its rotation channels *in the order listed*: ``Zrotation Xrotation Yrotation`` gives
  ``R = Rz @ Rx @ Ry`` (intrinsic Euler angles, scipy sequence ``"ZXY"``). A point ``p`` in the
  joint's frame is at ``offset + R @ p`` in its parent's frame.
* ``End Site`` blocks carry no channels. They are **not** joints here (so ``len(names)`` counts
  only the channel-bearing joints, 31 for a CMU file); they are kept in ``end_site_parents`` /
  ``end_site_offsets`` and named ``"<parent>_End"``, and ``global_positions(end_sites=True)``
  appends them after the joints.

Malformed input raises :class:`BvhError` (a ``ValueError``) naming the source and line number.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["BvhError", "BvhMotion", "parse_bvh", "read_bvh", "CHANNEL_NAMES"]

#: The six channel names BVH defines.
CHANNEL_NAMES: tuple[str, ...] = (
    "Xposition",
    "Yposition",
    "Zposition",
    "Xrotation",
    "Yrotation",
    "Zrotation",
)
_AXIS = {"X": 0, "Y": 1, "Z": 2}


class BvhError(ValueError):
    """A malformed BVH file; the message names the source, the line and what is wrong."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)  # a private copy, so freezing it cannot affect the caller's array
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class BvhMotion:
    """A parsed BVH file.

    names: (J,) joint names in file (depth-first) order; ``names[0]`` is the root.
    parents: (J,) int64 parent index, -1 for the root; every parent precedes its children.
    offsets: (J, 3) float64 offset of each joint from its parent, in file units.
    channels: per joint, its channel names in file order (e.g. ``("Zrotation", "Xrotation",
        "Yrotation")``); the motion columns are these tuples concatenated.
    frame_time: seconds per frame.
    motion: (F, C) float64 channel values, C = total channel count; positions in file units,
        rotations in degrees.
    end_site_parents: (E,) int64 index of the joint each End Site hangs from.
    end_site_offsets: (E, 3) float64 End Site offsets from that joint, in file units.
    source: where the text came from (a path or ``"<string>"``).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    frame_time: float
    motion: np.ndarray
    end_site_parents: np.ndarray
    end_site_offsets: np.ndarray
    source: str = "<string>"

    def __post_init__(self) -> None:
        J = len(self.names)
        parents = np.asarray(self.parents, dtype=np.int64)
        offsets = np.asarray(self.offsets, dtype=np.float64)
        motion = np.asarray(self.motion, dtype=np.float64)
        es_parents = np.asarray(self.end_site_parents, dtype=np.int64).reshape(-1)
        es_offsets = np.asarray(self.end_site_offsets, dtype=np.float64).reshape(-1, 3)
        n_channels = sum(len(c) for c in self.channels)
        if J == 0 or parents.shape != (J,) or offsets.shape != (J, 3) or len(self.channels) != J:
            raise ValueError("BvhMotion: names, parents, offsets and channels must all have J rows")
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, J)):
            raise ValueError("BvhMotion: parents must be -1 for joint 0 and precede each child")
        if motion.ndim != 2 or motion.shape[1] != n_channels:
            raise ValueError(f"BvhMotion: motion must be (F, {n_channels}), got {motion.shape}")
        if es_parents.shape[0] != es_offsets.shape[0] or np.any(
            (es_parents < 0) | (es_parents >= J)
        ):
            raise ValueError("BvhMotion: end_site_parents must index joints, one per offset row")
        if not self.frame_time > 0:
            raise ValueError(f"BvhMotion: frame_time must be > 0, got {self.frame_time}")
        for name, value in [
            ("parents", parents),
            ("offsets", offsets),
            ("motion", motion),
            ("end_site_parents", es_parents),
            ("end_site_offsets", es_offsets),
        ]:
            object.__setattr__(self, name, _readonly(value))
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "channels", tuple(tuple(c) for c in self.channels))
        object.__setattr__(self, "frame_time", float(self.frame_time))

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def end_site_names(self) -> tuple[str, ...]:
        """``"<parent>_End"`` for each End Site, in file order."""
        return tuple(f"{self.names[p]}_End" for p in self.end_site_parents)

    @property
    def frame_rate(self) -> float:
        """Frames per second (1 / frame_time)."""
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        """Index of a joint (or ``"<parent>_End"`` End Site, counted after the joints)."""
        names = self.names + self.end_site_names
        try:
            return names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no joint or End Site named {name!r}") from None

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame local rotations (F, J, 3, 3) and translations (F, J, 3) in file units.

        Translation = offset + any position channels; rotation = product of the rotation
        channels in file order.
        """
        F, J = self.n_frames, self.n_joints
        rot = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        trans = np.broadcast_to(self.offsets, (F, J, 3)).copy()
        col = 0
        for j, chans in enumerate(self.channels):
            values = self.motion[:, col : col + len(chans)]
            col += len(chans)
            seq, angles = "", []
            for k, ch in enumerate(chans):
                if ch.endswith("position"):
                    trans[:, j, _AXIS[ch[0]]] += values[:, k]
                else:
                    seq += ch[0]
                    angles.append(values[:, k])
            if seq:  # upper case = intrinsic: "ZXY" is Rz @ Rx @ Ry
                # imported here: a capture process that plays no motion capture file starts
                # 0.5 s sooner without scipy.spatial
                from scipy.spatial.transform import Rotation

                rot[:, j] = Rotation.from_euler(seq, np.stack(angles, -1), degrees=True).as_matrix()
        return rot, trans

    def global_positions(self, scale: float = 1.0, end_sites: bool = False) -> np.ndarray:
        """Forward kinematics: world positions of every joint over all frames.

        scale: multiplies every length (file units -> your unit, e.g. ``CMU_UNIT_TO_METRES``).
        end_sites: also return the End Sites, appended after the joints (see ``end_site_names``).
        Returns (F, J, 3), or (F, J + E, 3) with ``end_sites=True``, in file units * ``scale``,
        in the file's own world axes.
        """
        rot, trans = self.local_transforms()
        g_rot = np.empty_like(rot)
        g_pos = np.empty_like(trans)
        for j, p in enumerate(self.parents):
            if p < 0:
                g_rot[:, j], g_pos[:, j] = rot[:, j], trans[:, j]
            else:
                g_rot[:, j] = g_rot[:, p] @ rot[:, j]
                g_pos[:, j] = g_pos[:, p] + np.einsum("fab,fb->fa", g_rot[:, p], trans[:, j])
        if end_sites and len(self.end_site_parents):
            ep = self.end_site_parents
            tips = g_pos[:, ep] + np.einsum("feab,eb->fea", g_rot[:, ep], self.end_site_offsets)
            g_pos = np.concatenate([g_pos, tips], axis=1)
        return g_pos * scale


class _Tokens:
    """Whitespace-separated tokens of the HIERARCHY section, each with its 1-based line number."""

    def __init__(self, lines: list[str], source: str) -> None:
        self.source = source
        self.items = [(tok, n) for n, line in enumerate(lines, 1) for tok in line.split()]
        self.pos = 0
        self.last_line = len(lines)

    def error(self, message: str, line: int | None = None) -> BvhError:
        if line is None:
            line = self.items[self.pos][1] if self.pos < len(self.items) else self.last_line
        return BvhError(f"{self.source}, line {line}: {message}")

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(f"unexpected end of file, expected {what}")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok != word:
            raise self.error(f"expected {word!r}, got {tok!r}", line)
        return line

    def number(self, what: str, integer: bool = False) -> float:
        tok, line = self.next(what)
        try:
            return int(tok) if integer else float(tok)
        except ValueError:
            raise self.error(f"{what}: non-numeric value {tok!r}", line) from None


def _parse_hierarchy(tokens: _Tokens):
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    es_parents: list[int] = []
    es_offsets: list[list[float]] = []

    def offset() -> list[float]:
        tokens.expect("OFFSET")
        return [tokens.number(f"OFFSET {axis}") for axis in "xyz"]

    def joint(parent: int) -> None:
        tok, line = tokens.next("a joint name")
        if tok == "{":
            raise tokens.error("joint has no name", line)
        index = len(names)
        names.append(tok)
        parents.append(parent)
        tokens.expect("{")
        offsets.append(offset())
        tokens.expect("CHANNELS")
        n = tokens.number("CHANNELS count", integer=True)
        chans = []
        for _ in range(int(n)):
            ch, ch_line = tokens.next(f"{n} channel names")
            if ch not in CHANNEL_NAMES:
                raise tokens.error(
                    f"unknown channel name {ch!r} for joint {names[index]!r}", ch_line
                )
            chans.append(ch)
        if len(set(chans)) != len(chans):
            raise tokens.error(f"repeated channel for joint {names[index]!r}: {chans}")
        channels.append(tuple(chans))
        while True:
            tok, line = tokens.next("JOINT, End Site or '}'")
            if tok == "}":
                return
            if tok == "JOINT":
                joint(index)
            elif tok == "End":
                tokens.expect("Site")
                tokens.expect("{")
                es_parents.append(index)
                es_offsets.append(offset())
                tokens.expect("}")
            else:
                raise tokens.error(f"expected JOINT, End Site or '}}', got {tok!r}", line)

    tokens.expect("HIERARCHY")
    tokens.expect("ROOT")
    joint(-1)
    if tokens.peek() is not None:
        tok, line = tokens.next("end of HIERARCHY")
        raise tokens.error(f"expected MOTION after the root joint's '}}', got {tok!r}", line)
    return names, parents, offsets, channels, es_parents, es_offsets


def _header_value(line: str, label: str, n: int, source: str) -> str:
    if not line.strip().startswith(label):
        raise BvhError(f"{source}, line {n}: expected {label!r}, got {line.strip()!r}")
    return line.strip()[len(label) :].strip()


def parse_bvh(text: str, source: str = "<string>") -> BvhMotion:
    """Parse BVH text into a :class:`BvhMotion`; raise :class:`BvhError` naming the bad line."""
    lines = text.splitlines()
    motion_at = next((i for i, line in enumerate(lines) if line.strip() == "MOTION"), None)
    if motion_at is None:
        raise BvhError(f"{source}, line {len(lines)}: missing MOTION section")
    names, parents, offsets, channels, es_parents, es_offsets = _parse_hierarchy(
        _Tokens(lines[:motion_at], source)
    )
    n_channels = sum(len(c) for c in channels)

    # Header lines after MOTION (1-based line numbers for messages).
    if motion_at + 2 >= len(lines):
        raise BvhError(f"{source}, line {len(lines)}: MOTION needs 'Frames:' and 'Frame Time:'")
    frames_line, time_line = motion_at + 2, motion_at + 3
    value = _header_value(lines[motion_at + 1], "Frames:", frames_line, source)
    try:
        n_frames = int(value)
    except ValueError:
        raise BvhError(f"{source}, line {frames_line}: non-numeric frame count {value!r}") from None
    value = _header_value(lines[motion_at + 2], "Frame Time:", time_line, source)
    try:
        frame_time = float(value)
    except ValueError:
        raise BvhError(f"{source}, line {time_line}: non-numeric frame time {value!r}") from None
    if n_frames < 0 or not frame_time > 0:
        raise BvhError(
            f"{source}, line {frames_line}: need Frames >= 0 and Frame Time > 0, "
            f"got {n_frames} and {frame_time}"
        )

    rows: list[list[str]] = []  # each frame's values as written
    row_lines: list[int] = []  # and its line number
    for n, line in enumerate(lines[motion_at + 3 :], motion_at + 4):
        values = line.split()
        if not values:
            continue
        if len(values) != n_channels:
            raise BvhError(
                f"{source}, line {n}: frame {len(rows)} has {len(values)} values, "
                f"the hierarchy declares {n_channels} channels"
            )
        rows.append(values)
        row_lines.append(n)
    if len(rows) != n_frames:
        raise BvhError(
            f"{source}, line {frames_line}: 'Frames: {n_frames}' but {len(rows)} frame lines follow"
        )
    try:
        motion = np.array(rows, dtype=np.float64).reshape(n_frames, n_channels)
    except ValueError:
        for r, values in enumerate(rows):
            for c, v in enumerate(values):
                try:
                    float(v)
                except ValueError:
                    raise BvhError(
                        f"{source}, line {row_lines[r]}: frame {r}, column {c}: "
                        f"non-numeric value {v!r}"
                    ) from None
        raise  # pragma: no cover - np.array failed although every value parses
    if not np.all(np.isfinite(motion)):
        r, c = np.argwhere(~np.isfinite(motion))[0]
        raise BvhError(f"{source}, line {row_lines[r]}: frame {r}, column {c}: non-finite value")

    return BvhMotion(
        names=tuple(names),
        parents=np.array(parents, dtype=np.int64),
        offsets=np.array(offsets, dtype=np.float64).reshape(-1, 3),
        channels=tuple(channels),
        frame_time=frame_time,
        motion=motion,
        end_site_parents=np.array(es_parents, dtype=np.int64),
        end_site_offsets=np.array(es_offsets, dtype=np.float64).reshape(-1, 3),
        source=source,
    )


def read_bvh(path: str | Path) -> BvhMotion:
    """Read a BVH file (see :func:`parse_bvh`); the path becomes the ``source``."""
    path = Path(path)
    return parse_bvh(path.read_text(encoding="utf-8", errors="strict"), source=str(path))
