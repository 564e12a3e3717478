"""What the exporter knows of the mesh, kept current by its subscriptions, read by its servers.

One :class:`ExporterState` per service: the latest fused frame (handed to every output) with
the fuser's markers and rigid bodies, the latest raw frames and marker candidates of each
sensor (kept as received bytes, decoded only when a client asks), the registrar's state, every
service's last stats, the error model's status and who is alive. Every table is bounded.
Replies that every client gets alike are encoded once per fused frame (:meth:`encoded`).
Loop thread only.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fusionkit.export.frame_v1 import (
    FrameFilter,
    Marker,
    RigidBody,
    frame_v1,
    fused_markers,
    rigid_body,
)
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.liveliness import AliveWatcher
from fusionkit.mesh.messages import (
    FusedFrameMsg,
    FusedMarkersMsg,
    MessageError,
    ModelStatusMsg,
    RegistrationMsg,
    RegistrationStateMsg,
    RigidBodyMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.messages.rigid import MAX_RIGID_BODIES
from fusionkit.mesh.messages.wire import MAX_SENSORS
from fusionkit.mesh.stats import ServiceStats

from .output import Output

__all__ = ["STALE_TICKS", "ExporterState", "RawFrame"]

#: Markers and rigid bodies at most this many ticks from a frame still go with it.
STALE_TICKS = 1
#: The newest this many ticks of fused markers, and of each rigid body's poses, are kept: a
#: capture joins a frame with its tick's a few ticks later (services/exporter/capture.py).
HISTORY_TICKS = 8
#: At most this many service instances' stats are kept (the sensors: MAX_SENSORS per table).
MAX_INSTANCES = 256


@dataclass
class RawFrame:
    """The newest message of one per-sensor key: its payload (undecoded) and when it arrived
    (``time.monotonic_ns``); ``decoded`` caches the decode of that payload."""

    payload: bytes
    t_received_ns: int
    decoded: Any = None


@dataclass
class ExporterState:
    """The exporter's view of the mesh (see the module doc).

    keys: the mesh's key space. session: the Zenoh session (queries on demand). stats: the
    exporter's counters. log: its logger. outputs: every started :class:`Output`; each gets
    every fused frame through ``offer``.
    """

    keys: KeySpace
    session: Any
    stats: ServiceStats
    log: Any
    outputs: list[Output] = field(default_factory=list)
    frame: FusedFrameMsg | None = None
    frame_t_received_ns: int | None = None
    bodies: dict[str, RawFrame] = field(default_factory=dict)
    rated: dict[str, RawFrame] = field(default_factory=dict)
    sensor_markers: dict[str, RawFrame] = field(default_factory=dict)
    fused_markers: tuple[FusedMarkersMsg, ...] = ()  # the HISTORY_TICKS newest, newest first
    rigid_bodies: dict[str, tuple[RigidBodyMsg, ...]] = field(default_factory=dict)
    registration_state: RegistrationStateMsg | None = None
    registrations: dict[str, RegistrationMsg] = field(default_factory=dict)
    service_stats: dict[tuple[str, str], ServiceStatsMsg] = field(default_factory=dict)
    model_status: ModelStatusMsg | None = None
    alive: AliveWatcher | None = None
    _cache: dict[Any, str] = field(default_factory=dict)
    _cache_frame: FusedFrameMsg | None = None
    _offer_errors_logged: int = 0

    # -- fused frames -----------------------------------------------------------------------

    def on_frame(self, frame: FusedFrameMsg, t_received_ns: int | None = None) -> None:
        """A new fused frame: keep it and offer it to every output (a failing output is
        counted in ``errors``, the others still get the frame)."""
        self.frame = frame
        self.frame_t_received_ns = t_received_ns or time.monotonic_ns()
        self.stats.count("frames_in")
        for out in self.outputs:
            try:
                out.offer(frame)
            except Exception:  # an output's bug costs its frame, not the exporter
                self.stats.count("errors")
                if self._offer_errors_logged < 5:
                    self._offer_errors_logged += 1
                    self.log.exception("output %s failed on frame %d", out.name, frame.seq)

    def encoded(self, frame: FusedFrameMsg | None, kind: Any, build: Callable[[], str]) -> str:
        """``build()`` of ``frame`` for reply ``kind``, built once per frame for every client
        (only the current frame is cached; an older one is built again)."""
        if frame is not self._cache_frame:
            if frame is not self.frame:
                return build()
            self._cache.clear()
            self._cache_frame = frame
        data = self._cache.get(kind)
        if data is None:
            data = self._cache[kind] = build()
        return data

    def frame_v1(self, frame: FusedFrameMsg, select: FrameFilter | None = None) -> dict[str, Any]:
        """``frame`` as the v1 JSON object with the markers and rigid bodies that go with it."""
        return frame_v1(frame, select, self.markers_for(frame), self.rigid_bodies_for(frame))

    def markers_for(self, frame: FusedFrameMsg | None) -> list[Marker]:
        """The fused markers to show with ``frame``: those of its tick, else of the nearest
        tick at most STALE_TICKS away (markers and frame travel on separate keys: either may
        arrive first); none when there are only older ones (no marker tracked lately)."""
        m = _nearest(frame, *self.fused_markers)
        return [] if m is None else fused_markers(m)

    def rigid_bodies_for(self, frame: FusedFrameMsg | None) -> list[RigidBody]:
        """The rigid bodies found at ``frame``'s tick (or the nearest at most STALE_TICKS away),
        by name; a body not found lately is left out, not shown at its last pose."""
        out = []
        for _name, poses in sorted(self.rigid_bodies.items()):
            b = _nearest(frame, *poses)
            if b is not None:
                out.append(rigid_body(b))
        return out

    def on_fused_markers(self, msg: FusedMarkersMsg) -> None:
        self.fused_markers = (msg, *self.fused_markers[: HISTORY_TICKS - 1])

    def on_rigid_body(self, msg: RigidBodyMsg) -> None:
        """A rigid body's newest pose (the HISTORY_TICKS newest kept; at most MAX_RIGID_BODIES
        names)."""
        old = self.rigid_bodies.get(msg.name)
        if old is not None or len(self.rigid_bodies) < MAX_RIGID_BODIES:
            self.rigid_bodies[msg.name] = (msg, *(old or ())[: HISTORY_TICKS - 1])

    # -- the rest of the mesh ---------------------------------------------------------------

    def on_raw(self, table: dict[str, RawFrame], key: str, payload: bytes) -> None:
        """The newest payload of a per-sensor key (``{p}/sensors/{id}/bodies|rated``)."""
        try:
            sensor = self.keys.sensor_of(key)
        except ValueError:
            self.stats.count("decode_errors")
            return
        if sensor not in table and len(table) >= MAX_SENSORS:
            self.stats.count("sensors_ignored")  # a bounded table, whatever is published
            return
        table[sensor] = RawFrame(payload, time.monotonic_ns())

    def on_registration_state(self, msg: RegistrationStateMsg) -> None:
        self.registration_state = msg
        for reg in msg.sensors:
            self.registrations[reg.sensor_id] = reg

    def on_stats(self, msg: ServiceStatsMsg) -> None:
        key = (msg.service, msg.instance)
        if key not in self.service_stats and len(self.service_stats) >= MAX_INSTANCES:
            self.stats.count("stats_ignored")
            return
        self.service_stats[key] = msg

    def decode_raw(self, raw: RawFrame, decode: Callable[[bytes], Any]) -> Any:
        """The decoded message of ``raw`` (decoded once); raises MessageError when malformed."""
        if raw.decoded is None:
            try:
                raw.decoded = decode(raw.payload)
            except MessageError:
                self.stats.count("decode_errors")
                raise
        return raw.decoded

    def alive_services(self) -> dict[str, list[str]]:
        """service name -> its live instances (from the liveliness tokens)."""
        out: dict[str, list[str]] = {}
        if self.alive is None:
            return out
        for key in sorted(self.alive.alive):
            try:
                service, instance = self.keys.service_instance_of(key)
            except ValueError:
                continue
            out.setdefault(service, []).append(instance)
        return out

    def counters(self) -> dict[str, int | float]:
        """The exporter's counters and every output's (``{output}_{counter}``)."""
        out: dict[str, int | float] = dict(self.stats.counters())
        for o in self.outputs:
            for k, v in o.stats().items():
                out[f"{o.name}_{k}"] = v
        return out


def _nearest(frame: FusedFrameMsg | None, *msgs: Any) -> Any:
    """Of messages with a ``seq``, the one of ``frame``'s tick, else the nearest at most
    STALE_TICKS ticks away (None: none is)."""
    if frame is None:
        return None
    near = [m for m in msgs if abs(frame.seq - m.seq) <= STALE_TICKS]
    return min(near, key=lambda m: abs(frame.seq - m.seq), default=None)
