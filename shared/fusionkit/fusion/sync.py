"""Synchronisation and interpolation (paper, "Synchronization", "Interpolation").

Each sensor's rated frames are buffered by mesh capture time. :meth:`SensorBuffer.sample` reads
every body at one time ``t``: linearly interpolated between the frames before and after ``t``
(constant velocity between them), or linearly extrapolated from the newest two frames when the
newest is older than ``t``, for at most ``max_extrapolation_ns``. Bodies are followed by the
SDK's tracking id, which is stable while a body stays tracked.

Extrapolated samples carry a larger predicted error: the speed of the joint times how far it was
extrapolated, so a lagging sensor counts less in the fusion rather than dragging it.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fusionkit.skeleton import JOINT_COUNT

__all__ = ["BodySample", "SensorBuffer", "check_frame"]


@dataclass(frozen=True)
class _Frame:
    t_ns: int
    ids: np.ndarray  # (B,) int64
    positions: np.ndarray  # (B, 25, 3) m, camera frame
    states: np.ndarray  # (B, 25) int8
    orientations: np.ndarray  # (B, 25, 4) wxyz
    errors_cm: np.ndarray  # (B, 25)


@dataclass(frozen=True)
class BodySample:
    """The bodies of one sensor at one time, in its camera frame.

    ids: (B,) tracking ids; positions (B, 25, 3) m; states (B, 25); orientations (B, 25, 4);
    errors_cm (B, 25) predicted errors (raised by extrapolation); extrapolated_s: how far past
    the newest frame this was extrapolated (0 when interpolated).
    """

    sensor_id: str
    ids: np.ndarray
    positions: np.ndarray
    states: np.ndarray
    orientations: np.ndarray
    errors_cm: np.ndarray
    extrapolated_s: float = 0.0


def check_frame(
    ids: npt.ArrayLike,
    positions: npt.ArrayLike,
    states: npt.ArrayLike,
    orientations: npt.ArrayLike,
    errors_cm: npt.ArrayLike,
) -> tuple[np.ndarray, ...]:
    """Arrays of one frame as float64/int arrays of consistent shapes; ValueError naming the
    field otherwise.

    Returns (ids (B,) int64, positions (B, 25, 3) float64 m, states (B, 25) int8,
    orientations (B, 25, 4) float64 wxyz, errors_cm (B, 25) float64 cm, finite and >= 0).
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    B = len(ids)
    out: list[np.ndarray] = [ids]
    for name, a, shape, dtype in (
        ("positions", positions, (B, JOINT_COUNT, 3), np.float64),
        ("states", states, (B, JOINT_COUNT), np.int8),
        ("orientations", orientations, (B, JOINT_COUNT, 4), np.float64),
        ("errors_cm", errors_cm, (B, JOINT_COUNT), np.float64),
    ):
        a = np.asarray(a, dtype=dtype)
        if a.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
        if dtype is np.float64 and not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: non-finite values")
        out.append(a)
    if np.any(out[4] < 0):
        raise ValueError("errors_cm: negative predicted errors")
    return tuple(out)


class SensorBuffer:
    """The recent frames of one sensor, ordered by capture time (out-of-order arrivals are
    put in place; a repeated capture time replaces the frame)."""

    def __init__(self, sensor_id: str, capacity: int = 16):
        self.sensor_id = sensor_id
        self.capacity = capacity
        self._t: list[int] = []
        self._frames: list[_Frame] = []

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def newest_ns(self) -> int | None:
        """The capture time (mesh ns) of the newest frame; None while empty."""
        return self._t[-1] if self._t else None

    def add(
        self,
        t_ns: int,
        ids: np.ndarray,
        positions: np.ndarray,
        states: np.ndarray,
        orientations: np.ndarray,
        errors_cm: np.ndarray,
    ) -> None:
        """One frame captured at ``t_ns`` (mesh ns), arrays as :func:`check_frame` returns."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        frame = _Frame(int(t_ns), ids, positions, states, orientations, errors_cm)
        k = bisect.bisect_left(self._t, frame.t_ns)
        if k < len(self._t) and self._t[k] == frame.t_ns:
            self._frames[k] = frame
            return
        self._t.insert(k, frame.t_ns)
        self._frames.insert(k, frame)
        if len(self._frames) > self.capacity:
            del self._t[0], self._frames[0]

    def sample(self, t_ns: int, max_extrapolation_ns: int) -> BodySample | None:
        """Every body at ``t_ns`` (mesh ns); None if the buffer is empty.

        With frames at t0 <= t < t1, interpolated: P(t) = P0 + alpha (P1 - P0),
        alpha = (t - t0) / (t1 - t0) in [0, 1). Past the newest frame t1 (the one before it
        t0), extrapolated at the same velocity: alpha = 1 + min(t - t1, max_extrapolation_ns)
        / (t1 - t0) > 1. Before the oldest frame, or with one frame only: that frame as it is.
        """
        if not self._frames:
            return None
        k = bisect.bisect_right(self._t, t_ns) - 1
        if k < 0:  # before the oldest frame: no backward extrapolation
            return self._as_sample(self._frames[0])
        f0 = self._frames[k]
        if k + 1 < len(self._frames):
            f1 = self._frames[k + 1]
            # interpolation: alpha = (t - t0) / (t1 - t0)
            alpha = (t_ns - f0.t_ns) / (f1.t_ns - f0.t_ns)
            return self._blend(f0, f1, alpha, 0.0)
        if k == 0:
            return self._as_sample(f0)
        fp = self._frames[k - 1]
        # extrapolation from the newest two (fp at t0, f0 at t1):
        #   alpha = 1 + (t - t1) / (t1 - t0), the time ahead t - t1 capped at max_extrapolation_ns
        ahead_ns = min(t_ns - f0.t_ns, max_extrapolation_ns)
        alpha = 1.0 + ahead_ns / (f0.t_ns - fp.t_ns)
        return self._blend(fp, f0, alpha, ahead_ns / 1e9)

    def _as_sample(self, f: _Frame) -> BodySample:
        return BodySample(self.sensor_id, f.ids, f.positions, f.states, f.orientations, f.errors_cm)

    def _blend(self, f0: _Frame, f1: _Frame, alpha: float, ahead_s: float) -> BodySample:
        """Bodies in both frames: P0 + alpha (P1 - P0); in one only: that one, if it is the
        nearer frame (a body lost or acquired between them)."""
        if len(f0.ids) == len(f1.ids) and np.array_equal(f0.ids, f1.ids):  # the usual case
            # P = P0 + alpha (P1 - P0); the errors interpolated only (alpha clipped to [0, 1])
            P = f0.positions + alpha * (f1.positions - f0.positions)
            E = f0.errors_cm + min(max(alpha, 0.0), 1.0) * (f1.errors_cm - f0.errors_cm)
            # extrapolated: E += 100 cm/m x |P1 - P0| / (t1 - t0) x time ahead (speed x time)
            if ahead_s > 0:
                dt = max((f1.t_ns - f0.t_ns) / 1e9, 1e-3)
                E = E + 100.0 * ahead_s / dt * np.linalg.norm(f1.positions - f0.positions, axis=-1)
            near = f1 if alpha >= 0.5 else f0
            return BodySample(self.sensor_id, f0.ids, P, near.states, near.orientations, E, ahead_s)
        both0, both1 = _common(f0.ids, f1.ids)
        nearer = f1 if alpha >= 0.5 else f0
        only = ~np.isin(nearer.ids, f0.ids if nearer is f1 else f1.ids)
        n_both = len(both0)
        ids = np.concatenate([f0.ids[both0], nearer.ids[only]])
        P0, P1 = f0.positions[both0], f1.positions[both1]
        P = np.concatenate([P0 + alpha * (P1 - P0), nearer.positions[only]])
        E0, E1 = f0.errors_cm[both0], f1.errors_cm[both1]
        E = E0 + np.clip(alpha, 0.0, 1.0) * (E1 - E0)
        if ahead_s > 0:  # extrapolation: its uncertainty grows with speed x time ahead (cm)
            dt = (f1.t_ns - f0.t_ns) / 1e9
            speed = np.linalg.norm(P1 - P0, axis=-1) / max(dt, 1e-3)
            E = E + 100.0 * speed * ahead_s
        E = np.concatenate([E, nearer.errors_cm[only]])
        near_both = both1 if alpha >= 0.5 else both0
        states = np.concatenate([nearer.states[near_both], nearer.states[only]])
        quats = np.concatenate([nearer.orientations[near_both], nearer.orientations[only]])
        if n_both == 0 and not only.any():
            return BodySample(
                self.sensor_id,
                ids,
                P.reshape(0, JOINT_COUNT, 3),
                states.reshape(0, JOINT_COUNT),
                quats.reshape(0, JOINT_COUNT, 4),
                E.reshape(0, JOINT_COUNT),
                ahead_s,
            )
        return BodySample(self.sensor_id, ids, P, states, quats, E, ahead_s)


def _common(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices into a and b of the ids they share, in a's order."""
    ia, ib = [], []
    for i, x in enumerate(a):
        j = np.flatnonzero(b == x)
        if len(j):
            ia.append(i)
            ib.append(int(j[0]))
    return np.array(ia, dtype=np.int64), np.array(ib, dtype=np.int64)
