"""The half-round-trip offset estimator (fusionkit.timesync) on simulated network delays."""

import numpy as np
import pytest

from fusionkit.timesync import ClockSample, OffsetEstimator, best_sample


def _leg_ns(rng, n):
    """One network leg: 3 ms floor plus exponential queueing (mean 2 ms): 5 ms +- 2 ms."""
    return (3e6 + rng.exponential(2e6, n)).astype(np.int64)


def _poll(rng, t_local0, offset_ns, n, drift_ppm=0.0):
    """n exchanges starting at local time t_local0 against a mesh clock ``offset_ns`` ahead."""
    out = []
    t = t_local0
    for up, down in zip(_leg_ns(rng, n), _leg_ns(rng, n), strict=True):
        t_mesh = t + up + offset_ns + round(drift_ppm * 1e-6 * (t + up - t_local0))
        out.append(ClockSample(int(t), int(t_mesh), int(t + up + down)))
        t += up + down + 20_000_000
    return out


def test_sample_offset_is_exact_for_symmetric_legs():
    s = ClockSample(t0_ns=1_000, t_mesh_ns=50_000_000 + 1_500, t1_ns=2_000)
    assert s.rtt_ns == 1_000
    assert s.offset_ns == 50_000_000


def test_sample_refuses_receive_before_send():
    with pytest.raises(ValueError, match="before send"):
        ClockSample(t0_ns=10, t_mesh_ns=0, t1_ns=5)


def test_best_sample_is_the_lowest_round_trip():
    a = ClockSample(0, 100, 10)
    b = ClockSample(20, 100, 24)
    c = ClockSample(30, 100, 50)
    assert best_sample([a, b, c]) is b
    with pytest.raises(ValueError, match="no clock samples"):
        best_sample([])


@pytest.mark.parametrize("seed", range(5))
def test_offset_within_1ms_under_5ms_delay(seed):
    """The issue's bound: within 1 ms of the true offset under 5 +- 2 ms delay per leg."""
    rng = np.random.default_rng(seed)
    offset = int(rng.uniform(-50e6, 50e6))
    est = OffsetEstimator()
    for k in range(3):
        est.add_poll(_poll(rng, 10**15 + k * 10**10, offset, n=16))
        assert abs(est.estimate.offset_ns - offset) < 1_000_000


def test_single_sample_is_worse_than_best_of_sixteen():
    """Keeping the lowest round trip is what makes it accurate (fails if best-of is removed)."""
    rng = np.random.default_rng(7)
    errs_one, errs_best = [], []
    for k in range(200):
        samples = _poll(rng, 10**15 + k * 10**9, 0, n=16)
        errs_one.append(abs(samples[0].offset_ns))
        errs_best.append(abs(best_sample(samples).offset_ns))
    assert np.mean(errs_best) < 0.5 * np.mean(errs_one)


def test_drift_is_fitted_and_extrapolated():
    rng = np.random.default_rng(3)
    drift_ppm, offset = 40.0, 20_000_000
    est = OffsetEstimator(window=6, min_drift_span_s=20.0)
    t0 = 10**15
    for k in range(6):
        t = t0 + k * 10**10  # a poll every 10 s
        off_k = offset + round(drift_ppm * 1e-6 * (t - t0))
        est.add_poll(_poll(rng, t, off_k, n=16))
    assert est.drift_ppm() == pytest.approx(drift_ppm, abs=15.0)
    # 10 s after the last poll the offset moved 0.4 ms; the extrapolation follows it
    t_next = t0 + 6 * 10**10
    true_next = offset + round(drift_ppm * 1e-6 * (t_next - t0))
    assert abs(est.offset_at(t_next) - true_next) < 500_000


def test_estimator_refuses_use_before_first_poll_and_slow_polls():
    est = OffsetEstimator(max_rtt_ns=50_000_000)
    assert not est.synced
    with pytest.raises(RuntimeError, match="no clock poll"):
        est.to_mesh(0)
    with pytest.raises(ValueError, match="round trip"):
        est.add_poll([ClockSample(0, 0, 60_000_000)])
