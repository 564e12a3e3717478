"""export.take: fused frames onto a regular time line (skipped ticks filled, jitter absorbed,
a long break not filled) and into each user's rows."""

from __future__ import annotations

import numpy as np

from fusionkit.export.take import MAX_FILL_FRAMES, TimeLine, UserTimelines
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.skeleton import JOINT_COUNT

P = round(1e9 / 30)  # one period, ns


def test_time_line_fills_skipped_ticks_and_absorbs_jitter():
    line = TimeLine(30.0)
    t = [0, P, 3 * P, 4 * P + P // 3, 5 * P - P // 3, 6 * P]  # a skipped tick, then jitter
    assert [line.place(x) for x in t] == [0, 0, 1, 0, 0, 0]
    assert line.length == 7 and line.filled == 1
    # a break longer than the fill limit is not filled: the time line goes on from there
    far = 6 * P + (MAX_FILL_FRAMES + 10) * P
    assert line.place(far) == 0 and line.place(far + 2 * P) == 1
    assert line.length == 10


def _frame(seq: int, t_ns: int, users: dict[int, float], registered: bool = True):
    def user(uid: int, x: float) -> FusedUserMsg:
        return FusedUserMsg(
            uid, t_ns, seq, np.full((JOINT_COUNT, 3), x), np.tile([1.0, 0, 0, 0], (JOINT_COUNT, 1)),
            np.full(JOINT_COUNT, 1.0), np.ones(JOINT_COUNT, dtype=np.int64), ("k",),
        )  # fmt: skip

    return FusedFrameMsg(
        t_ns, seq, t_ns, 0, 30.0, "joint", "weighted", registered, ("k",),
        tuple(user(u, x) for u, x in users.items()),
    )  # fmt: skip


def test_user_rows_on_the_time_line():
    tl = UserTimelines()
    tl.add(_frame(0, 0, {1: 0.0}, registered=False))
    tl.add(_frame(1, P, {1: 0.1, 2: 5.0}))
    tl.add(_frame(2, 3 * P, {2: 5.3}))  # a skipped tick; user 1 absent
    assert tl.user_ids == [1, 2] and tl.filled == 1 and tl.frames == 3
    assert tl.first_frame == {1: 0, 2: 1} and tl.first_seq == {1: 0, 2: 1}
    X1, X2 = tl.positions(1), tl.positions(2)
    assert X1.shape == (4, JOINT_COUNT, 3) and X2.shape == (3, JOINT_COUNT, 3)
    assert np.isnan(X1[2:]).all() and X1[1, 0, 0] == 0.1
    assert np.isnan(X2[1]).all() and X2[2, 0, 0] == 5.3
    assert tl.registered(1).tolist() == [False, True, False, False]
    only = UserTimelines(frozenset({2}))
    only.add(_frame(0, 0, {1: 0.0, 2: 1.0}))
    assert only.user_ids == [2]
