"""A take's fused frames on a regular time line, and sorted into each user's time line, for a
BVH per user.

A BVH has one frame every ``1 / rate`` s, but fused frames can go missing: a tick the fuser
skipped on a busy machine (no ``seq`` gap: fused time jumps two periods) or frames the exporter
did not get (a ``seq`` gap). :class:`TimeLine` places each frame by its fused time ``t_ns``:
frame ``k`` of the time line is at ``t0 + k / rate``; the whole periods missing before a frame
(at most :data:`MAX_FILL_FRAMES`; after a longer break the time line goes on from there) are
filled. The same time line a live capture keeps (services/exporter/capture_files.py): a user's
frame ``j`` is the time line's frame ``first_frame + j``, from the frame the user first appears
in to the take's last; a filled frame and a frame without the user are NaN rows, which the BVH
encoder turns into the last pose held. Pure: no I/O.
"""

from __future__ import annotations

import numpy as np

from fusionkit.mesh.messages import FusedFrameMsg
from fusionkit.skeleton import JOINT_COUNT

__all__ = ["MAX_FILL_FRAMES", "TimeLine", "UserTimelines"]

#: The longest break filled (10 s at 30 Hz); after a longer one the time line just goes on.
MAX_FILL_FRAMES = 300
_ABSENT = np.full((JOINT_COUNT, 3), np.nan)


class TimeLine:
    """Frames of fused time ``t_ns`` onto a time line of ``1 / rate_hz`` steps (see the module
    doc). length: frames on it so far (filled ones included); filled: frames filled."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self._t0: int | None = None
        self.length = 0
        self.filled = 0

    def place(self, t_ns: int) -> int:
        """Put the frame at ``t_ns`` on the time line; returns how many frames are missing
        before it (to be filled), 0 for none."""
        if self._t0 is None:
            self._t0, self.length = t_ns, 1
            return 0
        # k = (t - t0) * rate, the frame's place, to the nearest whole period
        k = round((t_ns - self._t0) * self.rate_hz / 1e9)
        missing = k - self.length
        if missing > MAX_FILL_FRAMES:  # a long break (a fuser restarted): go on from here
            self._t0 = t_ns - round(self.length * 1e9 / self.rate_hz)
            missing = 0
        missing = max(missing, 0)  # early (jitter): next in line
        self.length += missing + 1
        self.filled += missing
        return missing


class UserTimelines:
    """Add fused frames in order; read each user's (F, 25, 3) positions (metres, NaN where
    absent or filled). users: keep only these ids (None: all)."""

    def __init__(self, users: frozenset[int] | None = None) -> None:
        self.users = users
        self.first_seq: dict[int, int] = {}
        self.first_frame: dict[int, int] = {}
        self._rows: dict[int, list[np.ndarray]] = {}
        self._registered: dict[int, list[bool]] = {}
        self._line: TimeLine | None = None
        self.frames = 0

    @property
    def filled(self) -> int:
        return 0 if self._line is None else self._line.filled

    def add(self, frame: FusedFrameMsg) -> None:
        if self._line is None:
            self._line = TimeLine(frame.rate_hz)
        missing = self._line.place(frame.t_ns)
        for uid, rows in self._rows.items():
            rows.extend([_ABSENT] * missing)
            self._registered[uid].extend([False] * missing)
        present = {u.user_id: u for u in frame.users}
        for uid in present:
            if uid not in self._rows and (self.users is None or uid in self.users):
                self._rows[uid] = []
                self._registered[uid] = []
                self.first_seq[uid] = frame.seq
                self.first_frame[uid] = self._line.length - 1
        for uid, rows in self._rows.items():
            user = present.get(uid)
            rows.append(_ABSENT if user is None else np.asarray(user.positions))
            self._registered[uid].append(user is not None and frame.registered)
        self.frames += 1

    @property
    def user_ids(self) -> list[int]:
        return sorted(self._rows)

    def positions(self, user_id: int) -> np.ndarray:
        """(F, 25, 3) metres of ``user_id`` on its time line (KeyError if never seen)."""
        return np.stack(self._rows[user_id])

    def registered(self, user_id: int) -> np.ndarray:
        """(F,) bool: the user is in the frame and the frame is registered (the mesh places
        its sensors; before that it fuses one sensor's skeleton at a time)."""
        return np.array(self._registered[user_id], dtype=bool)
