"""When the pipeline runs: the fuser's output ticks and the registrar's solves.

Both schedules are driven by a clock their owner reads (``now_ns``: the event loop's monotonic
time in a service, simulated or mesh time offline), so the live services and the evaluations
tick and solve by the same rules:

- output tick k is due at ``anchor + k * period`` (period = 1 / rate, in whole nanoseconds), so
  the schedule never drifts however late one tick runs; a tick found one period or more late
  skips the ticks it missed and says how many; a new rate re-anchors the schedule one new
  period after the tick that saw the change;
- the fused time of a tick is the tick's mesh time minus the output delay (paper: 35 ms), so
  frames from every sensor have arrived; when they arrive later than that (a loaded machine,
  a slow link) the delay follows them up to a bound (:class:`AdaptiveDelay`), slewed so that
  the fused times keep increasing;
- the registrar solves once ``solve_interval_s`` has passed since its last solve (or since the
  first frame), and only when frames came in since then
  (:class:`fusionkit.registration.schedule.SolveSchedule`, which the registrar owns).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import islice
from typing import TypeVar

# The solve schedule is the registrar's own (a core may not import the pipeline); it is
# re-exported here so that every schedule of the pipeline is found in one place.
from fusionkit.registration.schedule import SolveSchedule

__all__ = [
    "AdaptiveDelay",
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


class AdaptiveDelay:
    """The output delay: ``base_s`` (the paper's fixed 35 ms) while the inputs arrive in time,
    more while they arrive late, up to ``most_s``.

    With a fixed delay, inputs later than it are extrapolated, by the whole lateness: a
    machine too loaded to keep real time (inputs 0.3-0.5 s late, issue 17) got extrapolated
    skeletons capped at ``max_extrapolation_s`` and frozen between frames, and a person split
    into new users again and again. A frame's lateness is its arrival at the fuser minus its
    capture (mesh time). At each tick the target is

        target = min(base_s + max(0, q90(late) - expected_s), most_s)

    q90 the 90th percentile (nearest rank), over the last ``window_ticks`` ticks, of each
    tick's latest arrival (the largest lateness of the frames that came since the previous
    tick), and ``expected_s`` the lateness an idle mesh shows (capture, rating and two hops:
    6-12 ms here): the delay grows by what the inputs are later than that, so the read point
    finds the frames it reads as it does on an idle machine, whatever delay was chosen for it
    (0 for the lowest latency stays 0 while the inputs are in time). The delay moves toward the
    target by at most ``rise`` of a tick period per tick up and ``fall`` down: a fused time
    advances at least ``(1 - rise)`` periods per tick (always increasing), and a passing stall
    does not make the output jump back and forth.
    Pure; the caller gives it arrivals and asks once per tick.
    """

    def __init__(
        self,
        base_s: float,
        most_s: float,
        *,
        expected_s: float = 0.015,
        window_ticks: int = 90,
        rise: float = 0.3,
        fall: float = 0.03,
    ) -> None:
        if not 0 < rise < 1 or not 0 < fall < 1:
            raise ValueError(f"AdaptiveDelay: rise and fall must be in (0, 1), got {rise}, {fall}")
        self._late: deque[int] = deque(maxlen=window_ticks)  # per tick: its latest arrival
        self._tick_late: int | None = None
        self._rise, self._fall, self._expected = rise, fall, delay_ns(expected_s)
        self.configure(base_s, most_s)
        self.current_ns = self._base

    def configure(self, base_s: float, most_s: float) -> None:
        """New bounds (a new config): ``most_s`` below ``base_s`` means a fixed ``base_s``."""
        self._base = delay_ns(base_s)
        self._most = max(self._base, delay_ns(most_s))

    def arrived(self, lateness_ns: int) -> None:
        """A frame arrived ``lateness_ns`` after its capture."""
        late = int(lateness_ns)
        if self._tick_late is None or late > self._tick_late:
            self._tick_late = late

    def at_tick(self, period_ns: int) -> int:
        """The delay (ns) of this tick: the current one moved toward the target."""
        if self._tick_late is not None:
            self._late.append(self._tick_late)
            self._tick_late = None
        target = self._base
        if self._late:
            ranked = sorted(self._late)
            q90 = ranked[(9 * (len(ranked) - 1)) // 10]  # nearest rank, rounded down
            # target = min(base + max(0, q90 - expected), most)
            target = min(self._base + max(0, q90 - self._expected), self._most)
        step = target - self.current_ns
        up, down = int(self._rise * period_ns), int(self._fall * period_ns)
        self.current_ns += min(step, up) if step > 0 else max(step, -down)
        return self.current_ns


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
