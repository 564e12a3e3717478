"""The fuser's markers and rigid bodies: sensors' marker candidates -> fused markers -> bodies.

Each tick, at the same fused time as the skeletons, the marker fusion core
(:class:`fusionkit.markers.fusion.MarkerFuser`) fuses the newest candidates of every placed
sensor and the rigid-body core (:class:`fusionkit.markers.rigid.RigidBodyTracker`) finds the
defined bodies among the fused markers. The definitions live in a TOML file the fuser owns
(:mod:`fusionkit.markers.definitions`, written atomically); ``fusionkit rigid define | remove``
change them through ``{p}/rigid/command`` while the fuser runs.

Subscribes ``{p}/sensors/{sensors}/markers`` (MarkerFrameMsg). Publishes ``{p}/fused/markers``
(FusedMarkersMsg, every tick), ``{p}/fused/rigid/{name}`` (RigidBodyMsg, latched, every tick
the body is found; withdrawn after ``marker_timeout_s`` unseen, at least 0.5 s) and
``{p}/rigid/definitions`` (RigidDefinitionsMsg, latched, at start and after every change).
Answers those three and ``{p}/rigid/command``. Counters: ``marker_frames_in``,
``marker_frames_refused``, ``marker_frames_dropped``, ``markers_out``, ``rigid_out``,
``rigid_commands``, ``rigid_command_errors``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import zenoh

from fusionkit.fusion.settings import FuserSettings
from fusionkit.geometry import RigidTransform
from fusionkit.markers import definitions as rigid_file
from fusionkit.markers.definitions import RIGID_FILE_NAME
from fusionkit.markers.fusion import MarkerFuser, MarkerFusionSettings
from fusionkit.markers.rigid import RigidBodyDefinition, RigidBodyTracker
from fusionkit.mesh.bridge import AsyncSubscriber, LatchedPublisher, QueryRequest
from fusionkit.mesh.config import state_dir
from fusionkit.mesh.messages import (
    FusedMarkersMsg,
    MarkerFrameMsg,
    RigidBodyMsg,
    RigidCommandMsg,
    RigidDefinition,
    RigidDefinitionsMsg,
)
from fusionkit.mesh.service import ServiceContext

__all__ = [
    "MARKER_BUFFER",
    "RIGID_FILE_NAME",
    "MarkerStage",
    "default_rigid_file",
    "marker_settings",
]

#: Candidate frames buffered while a tick runs: 2 s of 4 sensors at 30 fps.
MARKER_BUFFER = 256


def default_rigid_file(env: Mapping[str, str] | None = None) -> Path:
    """Where the rigid-body definitions are kept without ``--rigid-file``: beside the
    registration, in the state folder (:func:`fusionkit.mesh.config.state_dir`:
    ``$FUSIONKIT_STATE_DIR``, else ``$XDG_STATE_HOME/fusionkit``, else
    ``~/.local/state/fusionkit``)."""
    return state_dir(os.environ if env is None else env) / RIGID_FILE_NAME


def marker_settings(s: FuserSettings) -> MarkerFusionSettings:
    """The marker fusion's settings from the fuser's: the skeletons' approach, weights and
    outlier rule, the marker match threshold and id timeout, the sensors' timeout, frames at
    most ``max_extrapolation_s`` from the fused time, the ``kalman_markers`` filter."""
    return MarkerFusionSettings(
        approach=s.approach,
        weight_power=s.weight_power,
        outlier_error_factor=s.outlier_error_factor,
        outlier_min_distance_m=s.outlier_min_distance_m,
        match_threshold_m=s.marker_match_threshold_m,
        timeout_s=s.marker_timeout_s,
        max_age_s=s.max_extrapolation_s,
        sensor_timeout_s=s.sensor_timeout_s,
        kalman=s.filters.kalman_markers,
    )


class MarkerStage:
    """The fuser's marker part on the event loop (see the module docstring)."""

    def __init__(self, ctx: ServiceContext, settings: FuserSettings, path: Path):
        self.ctx, self.path = ctx, path
        self.log = ctx.log
        self.markers = MarkerFuser(marker_settings(settings))
        thr = settings.rigid_threshold_m
        try:
            defs = rigid_file.load_definitions(path, thr)
        except ValueError as exc:  # a bad file costs its bodies, not the fuser
            ctx.stats.count("rigid_file_errors")
            self.log.error("rigid bodies: %s; starting with none (the file is left as it is)", exc)
            defs = []
        self.rigid = RigidBodyTracker(defs, thr)
        self.markers_pub = ctx.publisher(ctx.keys.fused_markers())
        self._defs_pub: LatchedPublisher | None = None  # declared by start()
        self._body_pubs: dict[str, LatchedPublisher] = {}
        self._body_payloads: dict[str, bytes] = {}
        self._body_seen: dict[str, float] = {}
        self._markers_payload: bytes | None = None
        self._timeout_s = max(settings.marker_timeout_s, 0.5)
        #: False while the fuser is a standby: fused, nothing published or answered
        self.publishing = True
        ctx.on_close(self.close)
        ctx.stats.gauge("markers_tracked", lambda: self.markers.tracked)
        ctx.stats.gauge("marker_candidates_dropped", lambda: self.markers.dropped)
        ctx.stats.gauge("rigid_bodies_defined", lambda: len(self.rigid.definitions))
        if defs:
            self.log.info("rigid bodies from %s: %s", path, ", ".join(b.name for b in defs))

    def close(self) -> None:
        self.withdraw()
        if self._defs_pub is not None:
            self._defs_pub.close()

    def withdraw(self) -> None:
        """Withdraw every body's latched key (the fuser closes, or steps down to standby)."""
        for pub in self._body_pubs.values():
            pub.close()
        self._body_pubs.clear()
        self._body_payloads.clear()
        self._body_seen.clear()
        self._markers_payload = None

    def start(self, sensor_filter: str) -> None:
        """Declare on the mesh: the candidates' subscriber (its task spawned), the latched
        definitions, the queryables."""
        ctx = self.ctx
        sub = AsyncSubscriber(
            ctx.session, ctx.keys.sensor_markers(sensor_filter), maxlen=MARKER_BUFFER
        )
        ctx.on_close(sub.close)
        self._defs_pub = LatchedPublisher(ctx.session, ctx.keys.rigid_definitions())
        self._defs_pub.put(self.definitions_message().encode())
        ctx.queryable(ctx.keys.fused_markers(), self.answer_markers)
        ctx.queryable(ctx.keys.fused_rigid("*"), self.answer_bodies)
        ctx.queryable(ctx.keys.rigid_definitions(), self.answer_definitions)
        ctx.queryable(ctx.keys.rigid_command(), self.answer_command)
        ctx.spawn(self.consume(sub), "markers")

    # -- input ------------------------------------------------------------------------------

    def add(self, msg: MarkerFrameMsg) -> bool:
        """One sensor's candidates into the core; refused ones counted and dropped."""
        try:
            self.markers.add_frame(msg.sensor_id, msg.t_capture_ns, msg.positions, msg.errors_cm)
        except ValueError as exc:
            self.ctx.stats.count("marker_frames_refused")
            self.log.warning("refused markers of %s seq %d: %s", msg.sensor_id, msg.seq, exc)
            return False
        self.ctx.stats.count("marker_frames_in")
        return True

    async def consume(self, sub: AsyncSubscriber) -> None:
        self.ctx.stats.gauge("marker_frames_dropped", lambda: sub.dropped)
        async for _r, msg in self.ctx.decoded(sub, MarkerFrameMsg.decode):
            self.add(msg)

    def set_registration(self, sensor_id: str, transform: RigidTransform | None) -> None:
        self.markers.set_registration(sensor_id, transform)

    def configure(self, settings: FuserSettings) -> None:
        """New settings; ValueError (nothing changed) when the rigid threshold would make a
        definition ambiguous, naming it."""
        ms = marker_settings(settings)
        if settings.rigid_threshold_m != self.rigid.threshold_m:
            self.rigid.set_definitions(self.rigid.definitions, settings.rigid_threshold_m)
        self.markers.configure(ms)
        self._timeout_s = max(settings.marker_timeout_s, 0.5)

    # -- output -----------------------------------------------------------------------------

    def tick(self, t_fuse: int, seq: int, t_published_ns: int, loop_now: float) -> None:
        """Fuse the markers at t_fuse, find the bodies, publish (not while a standby: the
        tracks are kept warm only)."""
        fused = self.markers.fuse(t_fuse)
        poses = self.rigid.solve(fused.ids, fused.positions, fused.errors_cm)
        if not self.publishing:
            return
        msg = FusedMarkersMsg(
            t_ns=int(t_fuse),
            seq=int(seq),
            t_published_ns=int(t_published_ns),
            sensors=fused.sensors,
            ids=fused.ids,
            positions=fused.positions,
            errors_cm=fused.errors_cm,
            contributors=fused.contributors,
        )
        payload = msg.encode()
        self.markers_pub.put(payload)
        self._markers_payload = payload
        for p in poses:
            body = RigidBodyMsg(
                p.name,
                int(t_fuse),
                int(seq),
                p.position,
                p.orientation,
                p.error_cm,
                p.marker_ids,
                p.confidence,
            ).encode()
            pub = self._body_pubs.get(p.name)
            if pub is None:
                pub = self._body_pubs[p.name] = LatchedPublisher(
                    self.ctx.session,
                    self.ctx.keys.fused_rigid(p.name),
                    congestion_control=zenoh.CongestionControl.DROP,
                )
                self.log.info("rigid body %s: found (%d markers)", p.name, p.markers_used)
            pub.put(body)
            self._body_payloads[p.name] = body
            self._body_seen[p.name] = loop_now
        self._forget(loop_now)
        self.ctx.stats.count("markers_out", len(fused))
        self.ctx.stats.count("rigid_out", len(poses))

    def _forget(self, loop_now: float) -> None:
        """Withdraw the keys of bodies unseen longer than the timeout."""
        for name, seen in list(self._body_seen.items()):
            if loop_now - seen > self._timeout_s:
                del self._body_seen[name]
                self._body_payloads.pop(name, None)
                pub = self._body_pubs.pop(name, None)
                if pub is not None:
                    pub.close()
                self.log.info("rigid body %s: lost", name)

    # -- definitions ------------------------------------------------------------------------

    def definitions_message(self) -> RigidDefinitionsMsg:
        return RigidDefinitionsMsg(
            self.rigid.threshold_m,
            tuple(RigidDefinition(b.name, b.points) for b in self.rigid.definitions),
        )

    def command(self, msg: RigidCommandMsg) -> RigidDefinitionsMsg:
        """Apply a define / remove (saved to the file, then used) or a list; ValueError or
        KeyError naming what is wrong, the definitions unchanged."""
        defs: list[RigidBodyDefinition] = list(self.rigid.definitions)
        thr = self.rigid.threshold_m
        if msg.command == "define":
            assert msg.name is not None  # the message's rule
            defs = rigid_file.define(defs, msg.name, msg.markers, thr)
        elif msg.command == "remove":
            assert msg.name is not None
            defs = rigid_file.remove(defs, msg.name)
        if msg.command != "list":
            rigid_file.save_definitions(self.path, defs)
            self.rigid.set_definitions(defs, thr)
            self.log.info(
                "rigid body %s: %sd; defined: %s",
                msg.name,
                msg.command,
                ", ".join(b.name for b in defs) or "none",
            )
        out = self.definitions_message()
        if msg.command != "list" and self._defs_pub is not None:
            self._defs_pub.put(out.encode())
        return out

    # -- queries ----------------------------------------------------------------------------

    async def answer_command(self, q: QueryRequest) -> list[tuple[str, bytes]]:
        """A RigidCommandMsg payload applied (none: list); an error is raised, so the querier
        gets a reply error naming it."""
        self.ctx.stats.count("rigid_commands")
        try:
            msg = RigidCommandMsg.decode(q.payload) if q.payload else RigidCommandMsg("list")
            out = self.command(msg)
        except (ValueError, KeyError) as exc:
            self.ctx.stats.count("rigid_command_errors")
            text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            self.log.error("rigid command refused: %s", text)
            raise ValueError(text) from None
        return [(self.ctx.keys.rigid_command(), out.encode())]

    async def answer_definitions(self, _q: QueryRequest) -> list[tuple[str, bytes]]:
        return [(self.ctx.keys.rigid_definitions(), self.definitions_message().encode())]

    async def answer_markers(self, _q: QueryRequest) -> list[tuple[str, bytes]]:
        if self._markers_payload is None or not self.publishing:
            return []
        return [(self.ctx.keys.fused_markers(), self._markers_payload)]

    async def answer_bodies(self, q: QueryRequest) -> list[tuple[str, bytes]]:
        asked = zenoh.KeyExpr(q.key_expr)
        out = []
        for name, payload in sorted(self._body_payloads.items()):
            key = self.ctx.keys.fused_rigid(name)
            if zenoh.KeyExpr(key).intersects(asked):
                out.append((key, payload))
        return out
