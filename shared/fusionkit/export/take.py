"""A take's fused frames sorted into each user's time line, for a BVH per user.

The same time line a live capture keeps (services/exporter/capture_files.py): a user's frame
``k`` is the take's frame ``first_seq + k``, from the frame the user first appears in to the
take's last frame; a frame without the user, and a ``seq`` gap of at most
:data:`MAX_FILL_FRAMES` (frames missed), are NaN rows, which the BVH encoder turns into the
last pose held. Pure: no I/O.
"""

from __future__ import annotations

import numpy as np

from fusionkit.mesh.messages import FusedFrameMsg
from fusionkit.skeleton import JOINT_COUNT

__all__ = ["MAX_FILL_FRAMES", "UserTimelines"]

#: The longest seq gap filled (10 s at 30 Hz); after a longer one the time line just goes on.
MAX_FILL_FRAMES = 300
_ABSENT = np.full((JOINT_COUNT, 3), np.nan)


class UserTimelines:
    """Add fused frames in seq order; read each user's (F, 25, 3) positions (metres, NaN
    where absent). users: keep only these ids (None: all)."""

    def __init__(self, users: frozenset[int] | None = None) -> None:
        self.users = users
        self.first_seq: dict[int, int] = {}
        self._rows: dict[int, list[np.ndarray]] = {}
        self._registered: dict[int, list[bool]] = {}
        self._last_seq: int | None = None
        self.frames = 0
        self.filled = 0

    def add(self, frame: FusedFrameMsg) -> None:
        gap = 0 if self._last_seq is None else frame.seq - self._last_seq - 1
        if 0 < gap <= MAX_FILL_FRAMES:
            self.filled += gap
            for uid, rows in self._rows.items():
                rows.extend([_ABSENT] * gap)
                self._registered[uid].extend([False] * gap)
        self._last_seq = frame.seq
        present = {u.user_id: u for u in frame.users}
        for uid in present:
            if uid not in self._rows and (self.users is None or uid in self.users):
                self._rows[uid] = []
                self._registered[uid] = []
                self.first_seq[uid] = frame.seq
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
