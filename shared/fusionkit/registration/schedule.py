"""When the registrar solves: one schedule for the service, the evaluations and the benchmarks.

It lives beside the registrar (a core may not import the pipeline above it) and the pipeline
re-exports it (:mod:`fusionkit.pipeline.schedule`) with the output ticks. The clock is the
caller's (mesh or simulated ns): a solve is due once the interval has passed since the last
solve (or since the first frame, so a first solve has an interval's worth of samples), and only
when frames came in since then.

The interval backs off while nothing changes: with ``max_interval_s`` above ``interval_s``,
each solve reported ``settle(True)`` (every sensor registered, no registration changed)
doubles it, up to ``max_interval_s``; ``settle(False)`` or ``restart()`` (a command, a new
sensor) brings it back to ``interval_s``. A registered rig then solves every few seconds
instead of every second (bench/bench_registrar_cpu.py: 33 solves a minute instead of 59), and
any change is still seen at the base rate.
"""

from __future__ import annotations

__all__ = ["SolveSchedule"]


class SolveSchedule:
    """When the registrar solves (see the module doc).

    ``frame(t_ns)`` tells it a frame arrived; ``due(now_ns)`` whether to solve now;
    ``solved(now_ns)`` that a solve ran (its snapshot was taken at ``now_ns``); ``skip(now_ns)``
    that a due solve was not started (one was still running): the next is an interval later,
    and the frames stay counted as new.
    """

    def __init__(self, interval_s: float, max_interval_s: float | None = None) -> None:
        if not interval_s > 0:
            raise ValueError(f"solve_interval_s: expected a positive interval, got {interval_s!r}")
        top = interval_s if max_interval_s is None else max_interval_s
        if not top >= interval_s:
            raise ValueError(
                f"solve_interval_max_s: expected at least the interval ({interval_s!r} s), "
                f"got {max_interval_s!r}"
            )
        self._base = round(interval_s * 1e9)
        self._max = round(top * 1e9)
        self._interval = self._base
        self._since: int | None = None  # the first frame, then the last solve
        self._fresh = False

    @property
    def interval_ns(self) -> int:
        """The interval now (ns): the base one, or longer while the solves settle."""
        return self._interval

    def settle(self, settled: bool) -> None:
        """A solve's outcome: settled (nothing changed, all registered) doubles the interval
        up to the maximum; anything else brings it back to the base."""
        self._interval = min(2 * self._interval, self._max) if settled else self._base

    def restart(self) -> None:
        """Back to the base interval (a command or a new sensor: solve at the base rate)."""
        self._interval = self._base

    @property
    def next_due_ns(self) -> int | None:
        """When the next solve is due if frames keep coming (None: no frame yet)."""
        return None if self._since is None else self._since + self._interval

    def frame(self, t_ns: int) -> None:
        if self._since is None:
            self._since = int(t_ns)
        self._fresh = True

    def due(self, now_ns: int) -> bool:
        return self._fresh and self._since is not None and now_ns - self._since >= self._interval

    def solved(self, now_ns: int) -> None:
        self._since, self._fresh = int(now_ns), False

    def skip(self, now_ns: int) -> None:
        self._since = int(now_ns)
