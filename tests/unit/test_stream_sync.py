"""The stream offset check (fusionkit.registration.stream_sync): the lag that aligns two
sensors' views of one motion, found whatever the sensors' poses, and not claimed when the
motion does not tell."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.geometry import look_at
from fusionkit.registration.stream_sync import motion_offset

RATE = 30


def _walk(seconds: float, rng: np.random.Generator) -> np.ndarray:
    """A trunk point (N, 3) m wandering with changing speed over the floor, 30 Hz."""
    n = int(seconds * RATE)
    speed = 0.6 + 0.5 * np.sin(np.linspace(0, 3 * np.pi, n) + rng.uniform(0, 6))
    heading = np.cumsum(rng.normal(0, 0.08, n))
    step = speed[:, None] / RATE * np.stack([np.cos(heading), np.zeros(n), np.sin(heading)], 1)
    return np.cumsum(step, axis=0) + [0.0, 1.0, 3.0]


def _seen(X: np.ndarray, R: np.ndarray, t: np.ndarray, rng, noise_m: float = 0.005):
    """The track in the camera frame of cam2world R at t: (X - t) R, with the jitter."""
    return (X - t) @ R + rng.normal(0, noise_m, X.shape)


@pytest.mark.parametrize("lag_s", [0.0, 0.5, -1.0])
def test_the_lag_that_aligns_two_views_of_one_walk_is_found(lag_s):
    rng = np.random.default_rng(4)
    X = _walk(8.0, rng)
    t_ns = (np.arange(len(X)) * 1e9 / RATE).astype(np.int64)
    Ra = look_at([0.0, 1.5, 0.0], [0.0, 1.0, 3.0])  # cam2world: rows of its transpose
    Rb = look_at([3.0, 1.5, 3.0], [0.0, 1.0, 3.0])
    a = (t_ns, _seen(X, Ra, np.array([0.0, 1.5, 0.0]), rng))
    # b's clock runs lag_s ahead: it stamps the same instant lag_s later
    b = (t_ns + int(lag_s * 1e9), _seen(X, Rb, np.array([3.0, 1.5, 3.0]), rng))
    got = motion_offset(a, b)
    assert got is not None and got.clear, got
    assert got.offset_s == pytest.approx(lag_s, abs=1.5 / RATE)


def test_a_person_standing_still_tells_no_lag():
    rng = np.random.default_rng(5)
    n = 8 * RATE
    t_ns = (np.arange(n) * 1e9 / RATE).astype(np.int64)
    still = np.tile([0.0, 1.0, 3.0], (n, 1))
    a = (t_ns, still + rng.normal(0, 0.005, (n, 3)))
    b = (t_ns, still + rng.normal(0, 0.005, (n, 3)))
    got = motion_offset(a, b)
    assert got is not None and not got.clear, got


def test_streams_that_barely_overlap_are_not_compared():
    rng = np.random.default_rng(6)
    X = _walk(2.0, rng)
    t_ns = (np.arange(len(X)) * 1e9 / RATE).astype(np.int64)
    assert motion_offset((t_ns, X), (t_ns + 10_000_000_000, X)) is None  # 10 s apart
