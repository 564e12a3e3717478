"""When the pipeline runs: the fuser's output ticks and the registrar's solves.

Both schedules are driven by a clock their owner reads (``now_ns``: the event loop's monotonic
time in a service, simulated or mesh time offline), so the live services and the evaluations
tick and solve by the same rules:

- output tick k is due at ``anchor + k * period`` (period = 1 / rate, in whole nanoseconds), so
  the schedule never drifts however late one tick runs; a tick found one period or more late
  skips the ticks it missed and says how many; a new rate re-anchors the schedule one new
  period after the tick that saw the change;
- the fused time of a tick is the tick's mesh time minus the output delay (paper: 35 ms), so
  frames from every sensor have arrived;
- the registrar solves once ``solve_interval_s`` has passed since its last solve (or since the
  first frame), and only when frames came in since then
  (:class:`fusionkit.registration.schedule.SolveSchedule`, which the registrar owns).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import islice
from typing import TypeVar

# The solve schedule is the registrar's own (a core may not import the pipeline); it is
# re-exported here so that every schedule of the pipeline is found in one place.
from fusionkit.registration.schedule import SolveSchedule

__all__ = [
    "Tick",
    "TickSchedule",
    "SolveSchedule",
    "delay_ns",
    "fuse_time_ns",
    "in_arrival_order",
    "period_ns",
    "ticks_with_arrivals",
]

Event = TypeVar("Event")


def period_ns(rate_hz: float) -> int:
    """The tick period (ns) of ``rate_hz`` (> 0), truncated to whole nanoseconds."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz: expected a positive rate, got {rate_hz!r}")
    return int(1e9 / rate_hz)


def delay_ns(delay_s: float) -> int:
    """The output delay ``delay_s`` (s) in whole nanoseconds (rounded)."""
    return round(delay_s * 1e9)


def fuse_time_ns(tick_ns: int, delay_s: float) -> int:
    """The time a tick fuses at (ns): its mesh time ``tick_ns`` minus the output delay.

    t_fuse = t_tick - delay
    """
    return int(tick_ns) - delay_ns(delay_s)


@dataclass(frozen=True)
class Tick:
    """One output tick: ``index`` counts the ticks taken (0, 1, ...), ``due_ns`` is when it
    was due on the schedule's clock, ``missed`` how many due ticks before it were skipped."""

    index: int
    due_ns: int
    missed: int = 0


class TickSchedule:
    """Output ticks at a steady rate on a clock the caller reads.

    ``poll(now_ns)`` returns the tick due by ``now_ns`` (or None: wait ``next_due_ns - now``);
    ``ticks(until_ns)`` yields every tick up to (not including) ``until_ns``, for offline runs
    whose clock never falls behind.
    """

    def __init__(self, rate_hz: float, anchor_ns: int) -> None:
        self._period = period_ns(rate_hz)
        self._anchor = int(anchor_ns)
        self._k = 0  # ticks since the anchor
        self._taken = 0
        self._pending_rate: float | None = None
        self.missed_total = 0

    @property
    def period_ns(self) -> int:
        return self._period

    @property
    def next_due_ns(self) -> int:
        """When the next tick is due (ns, the caller's clock)."""
        return self._anchor + self._k * self._period

    def set_rate(self, rate_hz: float) -> None:
        """A new rate, from the tick after the next one taken (re-anchored there)."""
        if period_ns(rate_hz) != self._period:
            self._pending_rate = rate_hz

    def poll(self, now_ns: int) -> Tick | None:
        """The tick due by ``now_ns``, or None when the next is still ahead. Ticks found one
        period or more late are skipped (counted in ``missed`` and ``missed_total``)."""
        due = self.next_due_ns
        if now_ns < due:
            return None
        missed = (int(now_ns) - due) // self._period
        if missed:
            self._k += missed
            self.missed_total += missed
            due = self.next_due_ns
        return self._take(due, missed)

    def ticks(self, until_ns: int) -> Iterator[Tick]:
        """Every tick due before ``until_ns``, none skipped (an offline clock is never late)."""
        while self.next_due_ns < until_ns:
            yield self._take(self.next_due_ns, 0)

    def _take(self, due: int, missed: int) -> Tick:
        tick = Tick(self._taken, due, missed)
        self._taken += 1
        self._k += 1
        if self._pending_rate is not None:
            self._period = period_ns(self._pending_rate)
            self._anchor, self._k = due + self._period, 0
            self._pending_rate = None
        return tick


def in_arrival_order(
    schedule: TickSchedule,
    events: Iterable[Event],
    arrival_ns: Callable[[Event], int],
    until_ns: int,
) -> Iterator[Tick | Event]:
    """Drive ``schedule`` offline over an event stream sorted by arrival time: the events and
    every tick due before ``until_ns`` in one time order, an event that arrived by a tick's due
    time (``arrival_ns(event) <= tick.due_ns``) before that tick; it ends with the last tick.

    What a service sees on its clock: a tick fuses what had arrived by then. The stream is read
    lazily, at most one event ahead, so a caller feeds each event to the cores as it comes.
    """
    stream = iter(events)
    ahead = list(islice(stream, 1))  # the next event, read ahead: at most one
    for tick in schedule.ticks(until_ns):
        while ahead and arrival_ns(ahead[0]) <= tick.due_ns:
            yield ahead.pop()
            ahead.extend(islice(stream, 1))
        yield tick


def ticks_with_arrivals(
    schedule: TickSchedule,
    events: Iterable[Event],
    arrival_ns: Callable[[Event], int],
    until_ns: int,
) -> Iterator[tuple[Tick, list[Event]]]:
    """:func:`in_arrival_order` by tick: every tick due before ``until_ns`` with the events
    that arrived since the previous one (``previous.due_ns < arrival <= tick.due_ns``)."""
    arrived: list[Event] = []
    for item in in_arrival_order(schedule, events, arrival_ns, until_ns):
        if isinstance(item, Tick):
            yield item, arrived
            arrived = []
        else:
            arrived.append(item)
