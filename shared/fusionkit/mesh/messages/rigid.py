"""The fuser's marker and rigid-body messages (paper, "User and Marker Handling", "Rigid Body
Tracking"), and the rigid-body definitions' command.

Wire format (times int nanoseconds of MESH time, positions metres in the world, i.e. the main
sensor's camera frame)::

    fused_markers     {"type":"fused_markers","v":1,"t_ns":int,"seq":int>=0,
                       "t_published_ns":int,"sensors":[id]*<=64,
                       "markers":[{"id":int>=0,"position":[x,y,z],"error_cm":number>=0,
                                   "contributors":1..64}]*<=MAX_FUSED_MARKERS}
    rigid_body        {"type":"rigid_body","v":1,"name":id,"t_ns":int,"seq":int>=0,
                       "position":[x,y,z],"orientation":[w,x,y,z],"error_cm":number>=0,
                       "marker_ids":[int>=-1]*3..16,"markers_used":3..16,
                       "confidence":0..1}
    rigid_command     {"type":"rigid_command","v":1,"command":"list"|"define"|"remove",
                       "name":id|null,"markers":[[x,y,z]]*0..16}
    rigid_definitions {"type":"rigid_definitions","v":1,"threshold_m":number>0,
                       "bodies":[{"name":id,"markers":[[x,y,z]]*3..16}]*<=64}

A fused marker's ``id`` is stable while it is tracked (kept through short occlusions); ids are
distinct in a frame. A rigid body's ``marker_ids`` are the fused marker ids of its definition's
markers in order, -1 for one not seen; ``markers_used`` counts the others (at least 3).
``orientation``: body -> world, a unit quaternion. ``confidence``: 1 - the rms deviation of the
matched connections over the matching threshold. Positions are rounded to 0.1 mm, quaternions
to 1e-5, errors to 0.01 cm, the confidence to 1e-4.

``rigid_command`` is a query's payload on ``{p}/rigid/command`` (answered by the fuser):
``define`` needs ``name`` and the body's markers (seen now, in the world: 3..16 of them),
``remove`` needs ``name``, ``list`` neither; the reply is the ``rigid_definitions`` after it
(markers in each body's frame), or a reply error naming what is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

import numpy as np

from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.sensors import POSITION_DECIMALS, QUAT_DECIMALS
from fusionkit.mesh.messages.wire import (
    ERROR_DECIMALS,
    MAX_SENSORS,
    MessageError,
)

__all__ = [
    "MAX_BODY_MARKERS",
    "MAX_FUSED_MARKERS",
    "MAX_RIGID_BODIES",
    "RIGID_COMMANDS",
    "FusedMarkersMsg",
    "RigidBodyMsg",
    "RigidCommandMsg",
    "RigidDefinition",
    "RigidDefinitionsMsg",
]

#: At most this many fused markers in a frame.
MAX_FUSED_MARKERS = 256
#: A rigid body has 3..this many markers (the core's limit).
MAX_BODY_MARKERS = 16
#: At most this many rigid-body definitions.
MAX_RIGID_BODIES = 64
RIGID_COMMANDS = ("list", "define", "remove")
CONFIDENCE_DECIMALS = 4


def _points(v: Any, field: str, lo: int, hi: int) -> np.ndarray:
    """(n, 3) finite metres, lo <= n <= hi."""
    raw = wire.array(v, field, hi, "[x, y, z] points")
    if len(raw) < lo:
        raise MessageError(field, f"at least {lo} points, got {len(raw)}")
    return wire.float_array(raw, (len(raw), 3), field)


def _as_list(a: Any) -> Any:
    return a.tolist() if isinstance(a, np.ndarray) else a


@dataclass(frozen=True)
class FusedMarkersMsg(wire.Wire):
    """The fused markers of one tick on ``{p}/fused/markers`` (every tick, also with none).

    t_ns: the fused time (mesh ns); seq: the fused frame's sequence number; t_published_ns:
    the mesh time of publication; sensors: those that contributed; ids (K,) int >= 0
    distinct; positions (K, 3) m world; errors_cm (K,) >= 0; contributors (K,) 1..64.
    """

    TYPE: ClassVar[str] = "fused_markers"

    t_ns: int
    seq: int
    t_published_ns: int
    sensors: tuple[str, ...] = ()
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    errors_cm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    contributors: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.ids)

    def _to_wire(self) -> dict:
        k = len(self.ids)
        for name, a, shape in (
            ("positions", self.positions, (k, 3)),
            ("errors_cm", self.errors_cm, (k,)),
            ("contributors", self.contributors, (k,)),
        ):
            if np.shape(a) != shape:
                raise MessageError(name, f"expected shape {shape}, got {np.shape(a)}")
        pos = wire.rounded(self.positions, POSITION_DECIMALS).tolist()
        err = wire.rounded(self.errors_cm, ERROR_DECIMALS).tolist()
        ids, n = _as_list(self.ids), _as_list(self.contributors)
        return {
            **wire.envelope(self.TYPE),
            "t_ns": self.t_ns,
            "seq": self.seq,
            "t_published_ns": self.t_published_ns,
            "sensors": list(self.sensors),
            "markers": [
                {"id": ids[i], "position": pos[i], "error_cm": err[i], "contributors": n[i]}
                for i in range(k)
            ],
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        raw = wire.array(wire.req(d, "markers"), "markers", MAX_FUSED_MARKERS, "markers")
        k = len(raw)
        ids, pos = np.zeros(k, np.int64), np.zeros((k, 3))
        err, n = np.zeros(k), np.zeros(k, np.int64)
        seen: dict[int, int] = {}
        for i, item in enumerate(raw):
            w = f"markers[{i}]"
            item = wire.obj(item, w)
            ids[i] = wire.integer(wire.req(item, "id", w), f"{w}.id", lo=0)
            wire.distinct(seen, int(ids[i]), i, f"{w}.id", "marker id", "markers")
            pos[i] = wire.float_array(wire.req(item, "position", w), (3,), f"{w}.position")
            err[i] = wire.number(wire.req(item, "error_cm", w), f"{w}.error_cm", lo=0.0)
            n[i] = wire.integer(
                wire.req(item, "contributors", w), f"{w}.contributors", lo=1, hi=MAX_SENSORS
            )
        return cls(
            t_ns=wire.integer(wire.req(d, "t_ns"), "t_ns"),
            seq=wire.integer(wire.req(d, "seq"), "seq", lo=0),
            t_published_ns=wire.integer(wire.req(d, "t_published_ns"), "t_published_ns"),
            sensors=wire.sensor_ids(wire.req(d, "sensors"), "sensors"),
            ids=ids,
            positions=pos,
            errors_cm=err,
            contributors=n,
        )


@dataclass(frozen=True)
class RigidBodyMsg(wire.Wire):
    """One rigid body's pose on ``{p}/fused/rigid/{name}`` (latched), every tick it is found.

    name: the body's (an id); t_ns, seq: the fused frame's; position (3,) m world: the body's
    origin (its markers' centroid in the definition); orientation (4,) unit quaternion (w, x,
    y, z) body -> world; error_cm: fused predicted error; marker_ids (n,) the fused marker id
    of each definition marker, -1 for one not seen; confidence in [0, 1].
    """

    TYPE: ClassVar[str] = "rigid_body"

    name: str
    t_ns: int
    seq: int
    position: np.ndarray
    orientation: np.ndarray
    error_cm: float
    marker_ids: np.ndarray
    confidence: float

    @property
    def markers_used(self) -> int:
        return int((np.asarray(self.marker_ids) >= 0).sum())

    def _to_wire(self) -> dict:
        ids = _as_list(self.marker_ids)
        return {
            **wire.envelope(self.TYPE),
            "name": self.name,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "position": wire.rounded(self.position, POSITION_DECIMALS),
            "orientation": wire.rounded(self.orientation, QUAT_DECIMALS),
            "error_cm": round(float(self.error_cm), ERROR_DECIMALS),
            "marker_ids": ids,
            "markers_used": self.markers_used,
            "confidence": round(float(self.confidence), CONFIDENCE_DECIMALS),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        raw = wire.array(wire.req(d, "marker_ids"), "marker_ids", MAX_BODY_MARKERS, "marker ids")
        if len(raw) < 3:
            raise MessageError("marker_ids", f"a rigid body has at least 3 markers, got {len(raw)}")
        ids = np.array(
            [wire.integer(x, f"marker_ids[{i}]", lo=-1) for i, x in enumerate(raw)], np.int64
        )
        seen: dict[int, int] = {}
        for i, x in enumerate(ids.tolist()):
            if x >= 0:
                wire.distinct(seen, x, i, f"marker_ids[{i}]", "marker id", "marker_ids")
        used = wire.integer(wire.req(d, "markers_used"), "markers_used", lo=3, hi=MAX_BODY_MARKERS)
        if used != len(seen):
            raise MessageError(
                "markers_used",
                f"must count the marker_ids that are not -1 ({len(seen)}), got {used}",
            )
        confidence = wire.number(wire.req(d, "confidence"), "confidence", lo=0.0)
        if confidence > 1.0:
            raise MessageError("confidence", f"must be <= 1, got {confidence}")
        return cls(
            name=wire.ident(wire.req(d, "name"), "name"),
            t_ns=wire.integer(wire.req(d, "t_ns"), "t_ns"),
            seq=wire.integer(wire.req(d, "seq"), "seq", lo=0),
            position=wire.float_array(wire.req(d, "position"), (3,), "position"),
            orientation=wire.quaternion(wire.req(d, "orientation"), "orientation"),
            error_cm=wire.number(wire.req(d, "error_cm"), "error_cm", lo=0.0),
            marker_ids=ids,
            confidence=confidence,
        )


@dataclass(frozen=True)
class RigidCommandMsg(wire.Wire):
    """A change to (or a look at) the fuser's rigid-body definitions: the payload of a query on
    ``{p}/rigid/command``. command: one of :data:`RIGID_COMMANDS`; name: the body (define,
    remove); markers (n, 3) m: the body's markers seen now, in the world (define: 3..16)."""

    TYPE: ClassVar[str] = "rigid_command"

    command: str
    name: str | None = None
    markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def _to_wire(self) -> dict:
        return {
            **wire.envelope(self.TYPE),
            "command": self.command,
            "name": self.name,
            "markers": wire.rounded(np.reshape(self.markers, (-1, 3)), POSITION_DECIMALS).tolist(),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        command = wire.choice(wire.req(d, "command"), "command", RIGID_COMMANDS)
        name = wire.req(d, "name")
        if name is not None or command != "list":
            name = wire.ident(name, "name")
        lo = 3 if command == "define" else 0
        markers = _points(wire.req(d, "markers"), "markers", lo, MAX_BODY_MARKERS)
        if command != "define" and len(markers):
            raise MessageError("markers", f"only a define carries markers, got {len(markers)}")
        return cls(command, name, markers)


@dataclass(frozen=True)
class RigidDefinition:
    """One body of a :class:`RigidDefinitionsMsg`: name, markers (n, 3) m in the body frame."""

    name: str
    markers: np.ndarray


@dataclass(frozen=True)
class RigidDefinitionsMsg(wire.Wire):
    """The fuser's rigid-body definitions (the reply to a :class:`RigidCommandMsg`):
    threshold_m, the connections' matching threshold (m, > 0); bodies, distinct names."""

    TYPE: ClassVar[str] = "rigid_definitions"

    threshold_m: float
    bodies: tuple[RigidDefinition, ...] = ()

    def _to_wire(self) -> dict:
        return {
            **wire.envelope(self.TYPE),
            "threshold_m": self.threshold_m,
            "bodies": [
                {"name": b.name, "markers": wire.rounded(b.markers, POSITION_DECIMALS).tolist()}
                for b in self.bodies
            ],
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        thr = wire.number(wire.req(d, "threshold_m"), "threshold_m", lo=0.0)
        if thr <= 0:
            raise MessageError("threshold_m", f"must be > 0, got {thr}")
        raw = wire.array(wire.req(d, "bodies"), "bodies", MAX_RIGID_BODIES, "bodies")
        bodies = []
        seen: dict[str, int] = {}
        for i, b in enumerate(raw):
            w = f"bodies[{i}]"
            b = wire.obj(b, w)
            name = wire.ident(wire.req(b, "name", w), f"{w}.name")
            wire.distinct(seen, name, i, f"{w}.name", "body name", "bodies")
            markers = _points(wire.req(b, "markers", w), f"{w}.markers", 3, MAX_BODY_MARKERS)
            bodies.append(RigidDefinition(name, markers))
        return cls(thr, tuple(bodies))
