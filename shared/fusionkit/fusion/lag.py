"""Each sensor's lag relative to the others, estimated from the motion itself.

A skeleton trails its capture stamp by the SDK's smoothing lag ``L_s``; the fuser reads every
sensor ``sensor_lag_s`` (a prior) later, plus a per-sensor offset ``delta_s`` from here. A
sensor read at the wrong time is off along the user's velocity: its residual against the
fused skeleton is, to first order,

    r_s = x_s - X ~ (prior + delta_s - L_s - c) v        (c: the fused skeleton's own lag)

so the least-squares slope ``b_s = sum(r . v) / sum(v . v)`` over the moving joints measures
how late (b > 0: too early) each sensor is read. ``c`` is common to every sensor, so only
differences are observable: an absolute lag needs a reference outside the skeletons. Each
update moves ``delta_s`` by ``gain`` times ``-(b_s - median b)``: the sensors are brought to
the median one's timing, and an odd sensor (a different SDK build, a loaded USB bus) is
corrected without moving the rest. Feedback on the live residual, not one estimate: the
sensor's own weight in X shrinks its slope, which changes the speed of convergence, not the
point where every slope agrees.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LagEstimator"]


class LagEstimator:
    """Per-sensor read-time offsets (s), from residuals against the fused skeleton.

    ``add`` takes one frame's observations; every ``update_every_s`` of data the offsets move
    by ``gain`` toward agreement, for sensors with at least ``min_motion`` (m/s)^2 summed over
    their moving joints in the window (``window_s``, exponential); offsets are bounded by
    ``max_offset_s``. Joints slower than ``min_speed_m_s`` are left out (their residual is
    noise, not lag)."""

    def __init__(
        self,
        window_s: float = 4.0,
        update_every_s: float = 1.0,
        gain: float = 0.6,
        min_motion: float = 150.0,
        min_speed_m_s: float = 0.3,
        max_offset_s: float = 0.03,
    ):
        self.window_s = window_s
        self.update_every_s = update_every_s
        self.gain = gain
        self.min_motion = min_motion
        self.min_speed_m_s = min_speed_m_s
        self.max_offset_s = max_offset_s
        self._rv: dict[str, float] = {}  # sum r . v (m^2/s), decayed
        self._vv: dict[str, float] = {}  # sum v . v ((m/s)^2), decayed
        self._offsets: dict[str, float] = {}
        self._last_ns: int | None = None
        self._last_update_ns: int | None = None

    def offset_s(self, sensor_id: str) -> float:
        """The read-time offset of ``sensor_id`` (s; 0 until estimated)."""
        return self._offsets.get(sensor_id, 0.0)

    def offsets(self) -> dict[str, float]:
        """Every estimated sensor's offset (s)."""
        return dict(self._offsets)

    def add(self, t_ns: int, sensors, residuals: np.ndarray, velocity: np.ndarray, valid) -> None:
        """One frame: ``sensors`` (N,) ids of N observations, ``residuals`` (N, 25, 3) m
        (observation - fused), ``velocity`` (N, 25, 3) m/s (the user's), ``valid`` (N, 25)."""
        if self._last_ns is not None:
            decay = np.exp(-max(t_ns - self._last_ns, 0) / 1e9 / self.window_s)
            for d in (self._rv, self._vv):
                for k in d:
                    d[k] *= decay
        self._last_ns = t_ns
        if self._last_update_ns is None:
            self._last_update_ns = t_ns
        speed2 = (velocity * velocity).sum(-1)  # (N, 25)
        use = valid & (speed2 > self.min_speed_m_s**2) & np.all(np.isfinite(residuals), axis=-1)
        rv = np.where(use, (np.nan_to_num(residuals) * velocity).sum(-1), 0.0).sum(-1)  # (N,)
        vv = np.where(use, speed2, 0.0).sum(-1)
        for s, a, b in zip(sensors, rv, vv, strict=True):
            self._rv[s] = self._rv.get(s, 0.0) + float(a)
            self._vv[s] = self._vv.get(s, 0.0) + float(b)
        if t_ns - self._last_update_ns >= self.update_every_s * 1e9:
            self._last_update_ns = t_ns
            self._update()

    def _update(self) -> None:
        known = [s for s, vv in self._vv.items() if vv >= self.min_motion]
        if len(known) < 2:
            return
        # b_s = sum(r . v) / sum(v . v): how far ahead of its true time sensor s is read (s)
        slope = {s: self._rv[s] / self._vv[s] for s in known}
        ref = float(np.median(list(slope.values())))
        for s in known:
            step = -self.gain * (slope[s] - ref)
            self._offsets[s] = float(
                np.clip(self.offset_s(s) + step, -self.max_offset_s, self.max_offset_s)
            )
            # the window's residuals were made with the old offset: start it again
            self._rv[s] = self._vv[s] = 0.0
