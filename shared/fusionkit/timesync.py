"""Clock offset estimation by half round trip (the mesh clock protocol, docs/clock.md).

A capture node asks the mesh clock for its time. With local send time ``t0``, the mesh
clock's reply ``t_mesh`` and local receive time ``t1``::

    rtt    = t1 - t0
    offset = t_mesh - (t0 + t1) / 2        # mesh - local, exact when both legs take rtt / 2

The error of one sample is half the difference between the two legs' delays, at most rtt / 2.
Network delay is a floor plus queueing jitter, so the sample with the lowest round trip has
both legs near the floor and the smallest error: each poll takes several samples and keeps the
best (as NTP's clock filter does). Between polls the offset moves with the crystals' drift
(up to ~50 ppm, 0.5 ms per 10 s), so the estimator also fits the drift rate over recent polls
and extrapolates.

Pure code: the network round trip is done by the caller (``fusionkit.mesh.clock``).
All times are integer nanoseconds.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["ClockSample", "OffsetEstimate", "OffsetEstimator", "best_sample"]


@dataclass(frozen=True)
class ClockSample:
    """One exchange: local send ``t0_ns``, the mesh clock's ``t_mesh_ns``, receive ``t1_ns``."""

    t0_ns: int
    t_mesh_ns: int
    t1_ns: int

    def __post_init__(self) -> None:
        if self.t1_ns < self.t0_ns:
            raise ValueError(
                f"clock sample: receive time {self.t1_ns} is before send time {self.t0_ns}"
            )

    @property
    def rtt_ns(self) -> int:
        return self.t1_ns - self.t0_ns

    @property
    def t_local_ns(self) -> int:
        """Local time of the exchange's midpoint."""
        return (self.t0_ns + self.t1_ns) // 2

    @property
    def offset_ns(self) -> int:
        """mesh - local, assuming symmetric legs."""
        return self.t_mesh_ns - self.t_local_ns


def best_sample(samples: Iterable[ClockSample]) -> ClockSample:
    """The sample with the lowest round trip (ties: the latest)."""
    best: ClockSample | None = None
    for s in samples:
        if best is None or s.rtt_ns <= best.rtt_ns:
            best = s
    if best is None:
        raise ValueError("best_sample: no clock samples (did every query time out?)")
    return best


@dataclass(frozen=True)
class OffsetEstimate:
    """The current estimate: offset (mesh - local) at local time ``t_local_ns``."""

    offset_ns: int
    rtt_ns: int
    t_local_ns: int
    drift_ppm: float
    polls: int
    samples: int

    def offset_at(self, t_local_ns: int) -> int:
        """Offset (mesh - local) at local time ``t_local_ns``, along the drift."""
        return self.offset_ns + round(self.drift_ppm * 1e-6 * (t_local_ns - self.t_local_ns))


class OffsetEstimator:
    """Offset of one local clock to the mesh clock, from polls of several samples each.

    ``add_poll`` keeps the poll's best sample; ``to_mesh`` maps a local timestamp to mesh time
    with the latest best offset, corrected by the drift fitted over the last ``window`` polls
    once they span at least ``min_drift_span_s``. A poll whose best round trip exceeds
    ``max_rtt_ns`` is refused (its error bound, rtt / 2, would be worse than the drift it
    corrects).

    ``assume`` gives it a provisional estimate (one kept from an earlier run of the node,
    :mod:`fusionkit.mesh.clock_cache`) to map times with until the first poll, which replaces
    it.
    """

    def __init__(
        self, window: int = 6, min_drift_span_s: float = 20.0, max_rtt_ns: int = 200_000_000
    ):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._best: deque[ClockSample] = deque(maxlen=window)
        self._min_span_ns = int(min_drift_span_s * 1e9)
        self._max_rtt_ns = int(max_rtt_ns)
        self._samples = 0
        self._polls = 0
        self._assumed: OffsetEstimate | None = None

    def assume(self, estimate: OffsetEstimate) -> None:
        """Map times with ``estimate`` until the first poll (see the class doc)."""
        if self._best:
            raise ValueError("assume: the estimator already has a measured offset")
        self._assumed = estimate

    @property
    def provisional(self) -> bool:
        """True while the estimate is an assumed one, not yet measured."""
        return not self._best and self._assumed is not None

    def add_poll(self, samples: Iterable[ClockSample]) -> OffsetEstimate:
        samples = list(samples)
        best = best_sample(samples)
        if best.rtt_ns > self._max_rtt_ns:
            raise ValueError(
                f"clock poll refused: best round trip {best.rtt_ns / 1e6:.1f} ms exceeds "
                f"{self._max_rtt_ns / 1e6:.0f} ms"
            )
        self._best.append(best)
        self._assumed = None
        self._samples += len(samples)
        self._polls += 1
        return self.estimate

    @property
    def synced(self) -> bool:
        """Whether times can be mapped: a measured offset, or an assumed one."""
        return bool(self._best) or self._assumed is not None

    def drift_ppm(self) -> float:
        """Local clock rate error against the mesh clock, from a line through the best samples."""
        if len(self._best) < 2:
            return 0.0
        t = [s.t_local_ns for s in self._best]
        if t[-1] - t[0] < self._min_span_ns:
            return 0.0
        t0 = t[0]
        x = [(ti - t0) / 1e9 for ti in t]  # s
        y = [float(s.offset_ns) for s in self._best]  # ns
        mx, my = sum(x) / len(x), sum(y) / len(y)
        sxx = sum((xi - mx) ** 2 for xi in x)
        sxy = sum((xi - mx) * (yi - my) for xi, yi in zip(x, y, strict=True))
        return (sxy / sxx) / 1e3  # ns/s -> ppm

    @property
    def estimate(self) -> OffsetEstimate:
        if not self._best:
            if self._assumed is not None:
                return self._assumed
            raise RuntimeError("no clock poll yet: the offset to the mesh clock is unknown")
        last = self._best[-1]
        return OffsetEstimate(
            offset_ns=last.offset_ns,
            rtt_ns=last.rtt_ns,
            t_local_ns=last.t_local_ns,
            drift_ppm=self.drift_ppm(),
            polls=self._polls,
            samples=self._samples,
        )

    def offset_at(self, t_local_ns: int) -> int:
        """Offset (mesh - local) at local time ``t_local_ns``, drift-corrected."""
        return self.estimate.offset_at(t_local_ns)

    def to_mesh(self, t_local_ns: int) -> int:
        return int(t_local_ns) + self.offset_at(t_local_ns)
