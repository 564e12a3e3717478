"""Per-service counters and processing latency, published as ``ServiceStatsMsg``.

Counters are plain integers touched only from the service's event loop (no locks). The
standard names are ``messages_in``, ``messages_out``, ``dropped`` (bridge buffers overflowed),
``decode_errors`` (malformed messages counted and dropped) and ``errors`` (a handler failed);
services add their own. Latency is the time from receiving (or capturing) a message to having
published its result, kept over a sliding window of the last ``window`` measurements.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from collections.abc import Callable

import numpy as np

__all__ = ["STANDARD_COUNTERS", "LatencyWindow", "ServiceStats"]

log = logging.getLogger(__name__)

STANDARD_COUNTERS = ("messages_in", "messages_out", "dropped", "decode_errors", "errors")


class LatencyWindow:
    """The last ``window`` latencies in milliseconds, summarised as p50 / p99 / max."""

    def __init__(self, window: int = 2048):
        self._ms: deque[float] = deque(maxlen=window)

    def add_ns(self, latency_ns: int) -> None:
        self._ms.append(latency_ns / 1e6)

    def __len__(self) -> int:
        return len(self._ms)

    def summary(self) -> dict[str, float]:
        if not self._ms:
            return {}
        a = np.fromiter(self._ms, dtype=np.float64)
        p50, p99 = np.percentile(a, [50, 99])
        return {"p50": float(p50), "p99": float(p99), "max": float(a.max()), "n": float(a.size)}


class ServiceStats:
    """Counters and latency of one service instance.

    ``gauges`` are read at snapshot time (e.g. a subscriber's drop count, which lives in the
    bridge): ``stats.gauge("dropped", lambda: sub.dropped)`` adds to the ``dropped`` counter.
    """

    def __init__(self, service: str, instance: str, clock: Callable[[], int] = time.time_ns):
        self.service, self.instance = service, instance
        self._clock = clock
        self._t_start_ns = clock()
        self._counts: Counter[str] = Counter({name: 0 for name in STANDARD_COUNTERS})
        self._gauges: list[tuple[str, Callable[[], int]]] = []
        self._bad_gauges: set[str] = set()
        self.latency = LatencyWindow()

    def count(self, name: str, n: int = 1) -> None:
        self._counts[name] += n

    def gauge(self, name: str, read: Callable[[], int]) -> None:
        self._gauges.append((name, read))

    def counters(self) -> dict[str, int]:
        """Every counter, the gauges read now. A gauge that raises or reads negative (a bug
        in what it reads) is left out and counted in ``gauge_errors``, with its first failure
        logged: a bad figure must not stop the stats, let alone the service."""
        out = dict(self._counts)
        for name, read in self._gauges:
            try:
                value = int(read())
                if value < 0:
                    raise ValueError(f"negative value {value}")
            except Exception as exc:
                out["gauge_errors"] = out.get("gauge_errors", 0) + 1
                if name not in self._bad_gauges:
                    self._bad_gauges.add(name)
                    log.error("stats gauge %s of %s/%s: %r", name, self.service, self.instance, exc)
                continue
            out[name] = out.get(name, 0) + value
        return out

    def snapshot(self):
        """The current figures as a :class:`~fusionkit.mesh.messages.ServiceStatsMsg`."""
        from fusionkit.mesh.messages import ServiceStatsMsg

        now = self._clock()
        return ServiceStatsMsg(
            service=self.service,
            instance=self.instance,
            t_ns=now,
            uptime_s=(now - self._t_start_ns) / 1e9,
            counters=self.counters(),
            latency_ms=self.latency.summary(),
        )
