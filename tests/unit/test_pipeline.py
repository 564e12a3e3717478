"""The pipeline's schedules and placement rule (fusionkit.pipeline), on clocks the test owns."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.geometry import RigidTransform
from fusionkit.pipeline.placement import usable_transform
from fusionkit.pipeline.schedule import (
    AdaptiveDelay,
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
    with pytest.raises(ValueError, match="solve_interval_max_s"):
        SolveSchedule(2.0, 1.0)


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


def test_settled_solves_back_off_to_the_maximum_and_any_change_restores_the_base_rate():
    s = SolveSchedule(1.0, 8.0)
    s.frame(0)
    t = 1_000 * MS
    gaps = []
    for _ in range(6):  # every solve settled: 1, 2, 4, 8, 8, 8 s apart
        assert s.due(t) and not s.due(t - 1)
        s.solved(t)
        s.settle(True)
        s.frame(t + 1)
        gaps.append(s.interval_ns // MS)
        t += s.interval_ns
    assert gaps == [2_000, 4_000, 8_000, 8_000, 8_000, 8_000]
    s.settle(False)  # a solve that changed something: the base rate at once
    assert s.interval_ns == 1_000 * MS
    s.settle(True)
    s.restart()  # a command or a new sensor
    assert s.interval_ns == 1_000 * MS
    assert SolveSchedule(1.0).interval_ns == 1_000 * MS  # no maximum: no back-off
    fixed = SolveSchedule(1.0)
    fixed.settle(True)
    assert fixed.interval_ns == 1_000 * MS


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


PERIOD = period_ns(30.0)


def _run_delay(delay: AdaptiveDelay, lateness_ms, ticks: int, seed: int = 0) -> np.ndarray:
    """Drive ``delay`` for ``ticks`` ticks of 8 sensors at 30 fps whose frames arrive
    ``lateness_ms(rng)`` after their capture; the delay (ns) of every tick."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(ticks):
        for _sensor in range(8):
            delay.arrived(round(lateness_ms(rng) * MS))
        out.append(delay.at_tick(PERIOD))
    return np.array(out)


def test_inputs_in_time_keep_the_configured_delay_exactly():
    # the simulated rig's arrivals: 6 ms after capture (gamma, sd 2 ms), the rating included
    d = _run_delay(AdaptiveDelay(0.035, 0.5), lambda r: r.gamma(9.0, 2 / 3), 600)
    assert (d == 35 * MS).all()
    # and a delay of 0 (the lowest latency, every sensor extrapolated) stays 0
    d = _run_delay(AdaptiveDelay(0.0, 0.5), lambda r: r.gamma(9.0, 2 / 3), 600)
    assert (d == 0).all()


def test_late_inputs_raise_the_delay_slewed_so_the_fused_time_keeps_increasing():
    late = AdaptiveDelay(0.035, 0.5)
    d = _run_delay(late, lambda r: 300 + r.normal(0, 10), 300)
    # target: 35 ms + q90 of the ticks' latest arrivals (300 ms + ~2.4 sd: the largest of 8
    # draws, and its 90th percentile) - the 15 ms an idle mesh's frames take
    assert 330 * MS <= d[-1] <= 350 * MS, d[-1] / MS
    steps = np.diff(np.concatenate([[35 * MS], d]))
    assert steps.max() <= 0.3 * PERIOD  # the rise is slewed
    # fused time = tick - delay: it advances every tick, at least 70 % of a period
    fused = np.arange(len(d)) * PERIOD - d
    assert (np.diff(fused) >= 0.7 * PERIOD - 1).all()
    reached = int(np.argmax(d >= 320 * MS))
    assert 0 < reached <= 40, reached  # (320 - 35) ms at 10 ms a tick: 29 ticks
    # back in time: the delay falls back to the configured one, slowly
    back = _run_delay(late, lambda r: r.gamma(9.0, 2 / 3), 600)
    assert back[-1] == 35 * MS
    assert -np.diff(back).max() <= 0.03 * PERIOD + 1
    assert back[60] > 250 * MS  # a passing recovery does not drop it at once


def test_the_delay_never_exceeds_its_bound_and_a_bound_at_the_base_fixes_it():
    d = _run_delay(AdaptiveDelay(0.035, 0.5), lambda r: 5_000.0, 400)
    assert d.max() == 500 * MS and d[-1] == 500 * MS
    fixed = _run_delay(AdaptiveDelay(0.035, 0.0), lambda r: 300.0, 100)
    assert (fixed == 35 * MS).all()


def test_a_few_late_frames_do_not_move_the_delay():
    # one frame in 30 ticks 400 ms late (a hiccup of one sensor): under the 90th percentile
    d = _run_delay(AdaptiveDelay(0.035, 0.5), lambda r: 400.0 if r.random() < 1 / 240 else 8.0, 900)
    assert (d == 35 * MS).all()


def test_a_new_configuration_is_followed_by_the_slew():
    delay = AdaptiveDelay(0.035, 0.5)
    delay.configure(0.100, 0.5)
    d = _run_delay(delay, lambda r: 8.0, 20)
    assert d[0] == 35 * MS + int(0.3 * PERIOD) and d[-1] == 100 * MS
    with pytest.raises(ValueError, match="rise and fall"):
        AdaptiveDelay(0.035, 0.5, rise=1.0)
