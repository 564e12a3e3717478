"""Simulated node clocks and network delivery.

A capture node's clock reads ``local = true + offset + drift * (true - epoch)``: an offset (up to
±50 ms by default) and a rate error (up to ±50 ppm, a typical crystal). Frames reach the mesh
after a delivery delay with jitter (a gamma distribution: positive, long-tailed).
All times are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NodeClock", "DeliveryDelay", "SIM_EPOCH_NS"]

#: True time at which simulations start by default (2026-01-01T00:00:00Z).
SIM_EPOCH_NS = 1_767_225_600 * 1_000_000_000


@dataclass(frozen=True)
class NodeClock:
    """offset_ns: local minus true at ``epoch_ns``; drift_ppm: rate error in parts per million."""

    offset_ns: int = 0
    drift_ppm: float = 0.0
    epoch_ns: int = SIM_EPOCH_NS

    def local_ns(self, true_ns):
        """Local clock reading(s) at true time(s) (int or int64 array)."""
        true_ns = np.asarray(true_ns, dtype=np.int64)
        elapsed = (true_ns - self.epoch_ns).astype(np.float64)
        out = (
            true_ns
            + np.int64(self.offset_ns)
            + np.round(elapsed * self.drift_ppm * 1e-6).astype(np.int64)
        )
        return int(out) if out.ndim == 0 else out

    def true_ns(self, local_ns):
        """Inverse of :meth:`local_ns` (to within a nanosecond)."""
        local_ns = np.asarray(local_ns, dtype=np.int64)
        elapsed = (local_ns - self.epoch_ns - self.offset_ns).astype(np.float64) / (
            1 + self.drift_ppm * 1e-6
        )
        out = self.epoch_ns + np.round(elapsed).astype(np.int64)
        return int(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class DeliveryDelay:
    """Capture-to-arrival delay: ``mean_ms`` with standard deviation ``jitter_ms`` (gamma)."""

    mean_ms: float = 3.0
    jitter_ms: float = 1.5

    def sample_ns(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.jitter_ms <= 0:
            return np.full(n, int(self.mean_ms * 1e6), dtype=np.int64)
        shape = (self.mean_ms / self.jitter_ms) ** 2
        scale = self.jitter_ms**2 / self.mean_ms
        return np.round(rng.gamma(shape, scale, n) * 1e6).astype(np.int64)
