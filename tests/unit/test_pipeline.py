"""The pipeline's schedules and placement rule (fusionkit.pipeline), on clocks the test owns."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.geometry import RigidTransform
from fusionkit.pipeline.placement import usable_transform
from fusionkit.pipeline.schedule import (
    SolveSchedule,
    Tick,
    TickSchedule,
    delay_ns,
    fuse_time_ns,
    in_arrival_order,
    period_ns,
    ticks_with_arrivals,
)

MS = 1_000_000


def test_ticks_offline_are_the_evenly_spaced_grid_from_the_anchor():
    s = TickSchedule(30.0, anchor_ns=5 * MS)
    due = [t.due_ns for t in s.ticks(5 * MS + 1_000 * MS)]
    assert due == list(range(5 * MS, 5 * MS + 1_000 * MS, period_ns(30.0)))
    assert [t.index for t in TickSchedule(30.0, 0).ticks(90 * MS)] == [0, 1, 2]


def test_a_late_poll_skips_and_counts_the_missed_ticks_without_drifting():
    s = TickSchedule(100.0, anchor_ns=0)  # 10 ms period
    assert s.poll(-1) is None
    assert s.poll(0).due_ns == 0
    assert s.poll(5 * MS) is None and s.next_due_ns == 10 * MS
    late = s.poll(43 * MS)  # due 10, 20, 30, 40: three missed, the 40 ms tick runs
    assert (late.due_ns, late.missed, s.missed_total) == (40 * MS, 3, 3)
    # still on the grid of the anchor, not 43 + 10
    assert s.next_due_ns == 50 * MS
    assert s.poll(50 * MS + 9 * MS).missed == 0  # within one period: run, not skip


def test_a_new_rate_takes_effect_one_new_period_after_the_next_tick():
    s = TickSchedule(10.0, anchor_ns=0)  # 100 ms
    s.poll(0)
    s.set_rate(50.0)  # 20 ms
    assert s.next_due_ns == 100 * MS  # the tick already scheduled stays
    s.poll(100 * MS)
    assert s.next_due_ns == 120 * MS and s.period_ns == 20 * MS
    s.set_rate(50.0)  # the same rate is no change
    s.poll(120 * MS)
    assert s.next_due_ns == 140 * MS


def test_refusals_name_the_setting():
    with pytest.raises(ValueError, match="rate_hz"):
        TickSchedule(0.0, 0)
    with pytest.raises(ValueError, match="solve_interval_s"):
        SolveSchedule(-1.0)


def test_the_fused_time_is_the_delay_behind_the_tick():
    assert fuse_time_ns(1_000 * MS, 0.035) == 965 * MS
    assert fuse_time_ns(1_000 * MS, 0.0) == 1_000 * MS


def test_solves_wait_an_interval_from_the_first_frame_and_need_new_frames():
    s = SolveSchedule(1.0)
    assert not s.due(10**12)  # no frame yet
    s.frame(2_000 * MS)
    assert not s.due(2_999 * MS) and s.due(3_000 * MS)
    s.solved(3_000 * MS)
    assert not s.due(5_000 * MS)  # nothing new came in
    s.frame(3_500 * MS)
    assert not s.due(3_900 * MS) and s.due(4_000 * MS)


def test_only_registered_sensors_and_the_main_one_are_placed():
    T = RigidTransform(np.eye(3), np.array([1.0, 0.0, 0.0]), "k1", "k0")
    main = usable_transform("k0", "k0", "unregistered", None)
    assert np.allclose(main.matrix, np.eye(4))
    assert usable_transform("k1", "k0", "registered", T) is T
    for status in ("converging", "stale", "unregistered"):
        assert usable_transform("k1", "k0", status, T) is None
    assert usable_transform("k1", "k0", "registered", None) is None


def test_offline_ticks_come_after_what_had_arrived_by_them_and_the_stream_is_read_lazily():
    arrivals = [0, 5 * MS, 10 * MS, 11 * MS, 35 * MS, 36 * MS, 90 * MS]
    read = []

    def stream():
        for t in arrivals:
            read.append(t)
            yield t

    s = TickSchedule(100.0, anchor_ns=10 * MS)  # ticks at 10, 20, 30, 40 ms
    out = [
        ("tick", x.due_ns) if isinstance(x, Tick) else ("event", x)
        for x in in_arrival_order(s, stream(), lambda t: t, until_ns=45 * MS)
    ]
    assert out == [
        ("event", 0),
        ("event", 5 * MS),
        ("event", 10 * MS),  # arrived at the tick's due time: fused by it
        ("tick", 10 * MS),
        ("event", 11 * MS),
        ("tick", 20 * MS),
        ("tick", 30 * MS),  # nothing arrived: the tick still runs
        ("event", 35 * MS),
        ("event", 36 * MS),
        ("tick", 40 * MS),
    ]
    assert read == arrivals  # 90 ms read ahead once, never yielded
    by_tick = ticks_with_arrivals(TickSchedule(100.0, 10 * MS), arrivals, lambda t: t, 45 * MS)
    assert [(t.index, batch) for t, batch in by_tick] == [
        (0, [0, 5 * MS, 10 * MS]),
        (1, [11 * MS]),
        (2, []),
        (3, [35 * MS, 36 * MS]),
    ]


def test_the_delay_in_whole_nanoseconds():
    assert delay_ns(0.035) == 35 * MS and delay_ns(0.017) == 17 * MS and delay_ns(0.0) == 0
