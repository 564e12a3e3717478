"""The mesh's own traffic: the clock's reply and each service's health figures.

Wire format (times are int nanoseconds of MESH time)::

    clock        {"type":"clock","v":1,"t_ns":int,"held_ns"?:int 0..1e10}
    stats        {"type":"stats","v":1,"service":id,"instance":id,"t_ns":int,"uptime_s":float,
                  "counters":{name:int>=0},"latency_ms":{name:float>=0}}

A stats message holds at most :data:`MAX_STATS_ENTRIES` counters and as many latencies, named
by the id rule.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Self

from fusionkit.mesh.keys import ID_RE, ID_RULE
from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.wire import SCHEMA_VERSION, MessageError

MAX_STATS_ENTRIES = 256
#: The longest a clock query may have waited in the clock's host (ns): 10 s.
MAX_CLOCK_HOLD_NS = 10_000_000_000


def _name_map(v: Any, field: str, value: Callable[[Any, str], Any]) -> dict:
    """A stats mapping: at most MAX_STATS_ENTRIES id-like names -> validated values."""
    v = wire.obj(v, field)
    if len(v) > MAX_STATS_ENTRIES:
        raise MessageError(field, f"at most {MAX_STATS_ENTRIES} entries, got {len(v)}")
    out = {}
    for name, x in v.items():
        if type(name) is not str or ID_RE.fullmatch(name) is None:
            raise MessageError(field, f"invalid name {wire.brief(name)}; a name is {ID_RULE}")
        out[name] = value(x, f"{field}.{name}")
    return out


@dataclass(frozen=True)
class ClockReplyMsg(wire.Wire):
    """The mesh clock's reply on ``{p}/clock``: its time ``t_ns`` when it answered, and
    ``held_ns`` (>= 0, at most :data:`MAX_CLOCK_HOLD_NS`; 0 when unknown, and left off the wire
    then) how long the query waited in the clock's host before that: NTP's server hold
    (T3 - T2), taken out of the round trip so a busy clock host does not bias the offset."""

    TYPE: ClassVar[str] = "clock"

    t_ns: int
    held_ns: int = 0

    def _to_wire(self) -> dict:
        d = {"type": self.TYPE, "v": SCHEMA_VERSION, "t_ns": self.t_ns}
        if self.held_ns:
            d["held_ns"] = wire.integer(self.held_ns, "held_ns", lo=0, hi=MAX_CLOCK_HOLD_NS)
        return d

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        held = d.get("held_ns", 0)
        return cls(
            wire.integer(wire.req(d, "t_ns"), "t_ns"),
            wire.integer(held, "held_ns", lo=0, hi=MAX_CLOCK_HOLD_NS),
        )


@dataclass(frozen=True)
class ServiceStatsMsg(wire.Wire):
    """A service's health on ``{p}/stats/{service}/{instance}``.

    t_ns: mesh time of the snapshot. uptime_s: seconds since the service started (>= 0).
    counters: name -> count (>= 0). latency_ms: name -> milliseconds (>= 0). Names follow
    the id rule (e.g. ``frames_published``, ``decode.p99``).
    """

    TYPE: ClassVar[str] = "stats"

    service: str
    instance: str
    t_ns: int
    uptime_s: float
    counters: Mapping[str, int]
    latency_ms: Mapping[str, float]

    def _to_wire(self) -> dict:
        for name in ("counters", "latency_ms"):
            if not isinstance(getattr(self, name), Mapping):
                raise TypeError(
                    f"{name}: expected a mapping, got {wire.brief(getattr(self, name))}"
                )
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "service": self.service,
            "instance": self.instance,
            "t_ns": self.t_ns,
            "uptime_s": self.uptime_s,
            "counters": dict(self.counters),
            "latency_ms": dict(self.latency_ms),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        return cls(
            service=wire.ident(wire.req(d, "service"), "service"),
            instance=wire.ident(wire.req(d, "instance"), "instance"),
            t_ns=wire.integer(wire.req(d, "t_ns"), "t_ns"),
            uptime_s=wire.number(wire.req(d, "uptime_s"), "uptime_s", lo=0.0),
            counters=_name_map(
                wire.req(d, "counters"), "counters", lambda x, f: wire.integer(x, f, lo=0)
            ),
            latency_ms=_name_map(
                wire.req(d, "latency_ms"), "latency_ms", lambda x, f: wire.number(x, f, lo=0.0)
            ),
        )
