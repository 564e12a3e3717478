"""The registrar's messages: one sensor's registration, the registrar's state, its commands.

Wire format (times are int nanoseconds of MESH time, translations metres)::

    registration {"type":"registration","v":1,"sensor_id":id,"main_sensor":id,"status":str,
                  "transform":{"rotation":[w,x,y,z],"translation":[x,y,z]}|null,"source":str,
                  "path":[id]*<=64,"rms_cm":float>=0|null,"samples":int>=0,
                  "diversity":{"extent_m":[float>=0]*3,"floor_cells":int>=0,"poor":bool},
                  "frozen":bool,"revision":int>=0,"t_updated_ns":int|null,"notes":[text]*<=8}
    registration_state   {"type":"registration_state","v":1,"main_sensor":id|null,
                  "user_mode":"auto"|"single"|"pose","frozen":bool,"sensors":[registration]*<=64,
                  "t_ns":int,"service":id,"instance":id}  (sensors without their type and v)
    registration_command {"type":"registration_command","v":1,"command":str,"sensor":id|null,
                  "transform":transform|null}

A registration's transform is rounded on encode to 9 decimals (rotation quaternion) and 6
(translation, 1 µm); its rotation is a unit quaternion (never all zeros). Its ``transform`` is
null exactly when its ``status`` is ``unregistered``; a command's ``transform`` is given exactly
for ``set``, and ``set`` and ``main`` name a sensor. The statuses and user modes are the
registrar core's (:mod:`fusionkit.registration.registrar`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Self

from fusionkit.geometry import RigidTransform
from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.wire import MAX_SENSORS, SCHEMA_VERSION, MessageError
from fusionkit.registration.vocabulary import STATUSES, USER_MODES

#: A registration's transform on the wire: quaternion to 1e-9, translation to 1 µm.
TRANSFORM_QUAT_DECIMALS = 9
TRANSLATION_DECIMALS = 6
#: At most this many notes (warnings) in a registration.
MAX_NOTES = 8
#: A registration's status and the registrar's user modes: the registrar core's.
REGISTRATION_STATUSES = STATUSES
REGISTRATION_SOURCES = ("main", "skeleton", "marker", "manual", "restored", "none")
REGISTRATION_COMMANDS = ("reset", "set", "main", "freeze", "unfreeze")


def _transform_to_wire(t: Any, field: str) -> dict | None:
    """A RigidTransform (or None) as the wire's transform object:
    ``{"rotation": [w, x, y, z], "translation": [x, y, z]}`` (rounded), or None.
    """
    if t is None:
        return None
    if not isinstance(t, RigidTransform):
        raise TypeError(f"{field}: expected a RigidTransform or None, got {wire.brief(t)}")
    return {
        "rotation": wire.rounded(t.quat, TRANSFORM_QUAT_DECIMALS),
        "translation": wire.rounded(t.translation, TRANSLATION_DECIMALS),
    }


def _transform_from_wire(v: Any, field: str, source: str, target: str) -> RigidTransform:
    """The wire transform object at ``field`` as ``source2target``."""
    d = wire.obj(v, field)
    q = wire.quaternion(wire.req(d, "rotation", field), f"{field}.rotation")
    t = wire.float_array(wire.req(d, "translation", field), (3,), f"{field}.translation")
    return RigidTransform.from_quat(q, t, source, target)


@dataclass(frozen=True)
class Diversity:
    """How varied the poses behind a registration were (a part of :class:`RegistrationMsg`).

    extent_m: principal standard deviations of the point cloud, metres, descending (each >= 0).
    floor_cells: 0.5 m floor cells the user visited (>= 0). poor: too little variety to trust.
    """

    extent_m: tuple[float, float, float]
    floor_cells: int
    poor: bool

    def _to_wire(self) -> dict:
        return {
            "extent_m": list(self.extent_m),
            "floor_cells": self.floor_cells,
            "poor": self.poor,
        }

    @classmethod
    def _from_wire(cls, v: Any, field: str) -> Self:
        d = wire.obj(v, field)
        w = f"{field}.extent_m"
        raw = wire.array(wire.req(d, "extent_m", field), w, 3, "numbers")
        if len(raw) != 3:
            raise MessageError(w, f"expected 3 numbers, got {len(raw)}")
        extent = tuple(wire.number(x, f"{w}[{k}]", lo=0.0) for k, x in enumerate(raw))
        return cls(
            extent_m=extent,  # type: ignore[arg-type]
            floor_cells=wire.integer(
                wire.req(d, "floor_cells", field), f"{field}.floor_cells", lo=0
            ),
            poor=wire.boolean(wire.req(d, "poor", field), f"{field}.poor"),
        )


@dataclass(frozen=True)
class RegistrationMsg(wire.Wire):
    """One sensor's registration on ``{p}/registration/{sensor}`` (latched and queryable).

    transform: ``sensor2main`` (``p_main = R p_sensor + t``, metres) with ``source`` =
    sensor_id and ``target`` = main_sensor (the encoder refuses other frames), or None exactly
    when status is ``unregistered``. status: one of :data:`REGISTRATION_STATUSES`; source: one
    of :data:`REGISTRATION_SOURCES` (how the transform was obtained). path: the sensor ids from
    this sensor to the main sensor inclusive (``(main,)`` for the main sensor itself, ``()``
    when unregistered; at most :data:`MAX_SENSORS`). rms_cm: residual of the last solve (cm,
    >= 0) or None. samples: point pairs used in the last solve. frozen: this sensor's
    registration is not being updated. revision: increments each time the published
    registration changes. t_updated_ns: mesh time of the last change, or None. notes: at most
    :data:`MAX_NOTES` human-readable warnings.
    """

    TYPE: ClassVar[str] = "registration"

    sensor_id: str
    main_sensor: str
    status: str
    transform: RigidTransform | None
    source: str
    path: tuple[str, ...]
    rms_cm: float | None
    samples: int
    diversity: Diversity
    frozen: bool
    revision: int
    t_updated_ns: int | None
    notes: tuple[str, ...] = ()

    def _to_wire(self, at: str = "") -> dict:
        """``at``: the field path when embedded in another message (e.g. ``sensors[2]``)."""
        f = f"{at}." if at else ""
        t = self.transform
        if isinstance(t, RigidTransform) and (t.source, t.target) != (
            self.sensor_id,
            self.main_sensor,
        ):
            raise MessageError(
                f"{f}transform",
                f"expected source {self.sensor_id!r} and target {self.main_sensor!r} "
                f"(sensor2main), got source {t.source!r} and target {t.target!r}",
            )
        if not isinstance(self.diversity, Diversity):
            raise TypeError(f"{f}diversity: expected a Diversity, got {wire.brief(self.diversity)}")
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "sensor_id": self.sensor_id,
            "main_sensor": self.main_sensor,
            "status": self.status,
            "transform": _transform_to_wire(t, f"{f}transform"),
            "source": self.source,
            "path": list(self.path),
            "rms_cm": self.rms_cm,
            "samples": self.samples,
            "diversity": self.diversity._to_wire(),
            "frozen": self.frozen,
            "revision": self.revision,
            "t_updated_ns": self.t_updated_ns,
            "notes": list(self.notes),
        }

    @classmethod
    def _from_wire(cls, d: dict, at: str = "") -> Self:
        """``at``: the field path when embedded in another message (e.g. ``sensors[2]``)."""
        f = f"{at}." if at else ""
        sensor = wire.ident(wire.req(d, "sensor_id", at), f"{f}sensor_id")
        main = wire.ident(wire.req(d, "main_sensor", at), f"{f}main_sensor")
        status = wire.choice(wire.req(d, "status", at), f"{f}status", REGISTRATION_STATUSES)
        raw_t = wire.req(d, "transform", at)
        if status == "unregistered" and raw_t is not None:
            raise MessageError(f"{f}transform", "must be null when status is 'unregistered'")
        if status != "unregistered" and raw_t is None:
            raise MessageError(f"{f}transform", f"required when status is {status!r}")
        transform = (
            None if raw_t is None else _transform_from_wire(raw_t, f"{f}transform", sensor, main)
        )
        source = wire.choice(wire.req(d, "source", at), f"{f}source", REGISTRATION_SOURCES)
        raw_path = wire.array(wire.req(d, "path", at), f"{f}path", MAX_SENSORS, "sensor ids")
        path = tuple(wire.ident(s, f"{f}path[{i}]") for i, s in enumerate(raw_path))
        rms = wire.req(d, "rms_cm", at)
        rms = None if rms is None else wire.number(rms, f"{f}rms_cm", lo=0.0)
        samples = wire.integer(wire.req(d, "samples", at), f"{f}samples", lo=0)
        diversity = Diversity._from_wire(wire.req(d, "diversity", at), f"{f}diversity")
        frozen = wire.boolean(wire.req(d, "frozen", at), f"{f}frozen")
        revision = wire.integer(wire.req(d, "revision", at), f"{f}revision", lo=0)
        t_updated = wire.opt_integer(wire.req(d, "t_updated_ns", at), f"{f}t_updated_ns")
        raw_notes = wire.array(wire.req(d, "notes", at), f"{f}notes", MAX_NOTES, "notes")
        notes = tuple(wire.text(n, f"{f}notes[{i}]") for i, n in enumerate(raw_notes))
        return cls(
            sensor_id=sensor,
            main_sensor=main,
            status=status,
            transform=transform,
            source=source,
            path=path,
            rms_cm=rms,
            samples=samples,
            diversity=diversity,
            frozen=frozen,
            revision=revision,
            t_updated_ns=t_updated,
            notes=notes,
        )


@dataclass(frozen=True)
class RegistrationStateMsg(wire.Wire):
    """The registrar's whole state on ``{p}/registrar/state`` (latched and queryable), also the
    reply to a :class:`RegistrationCommandMsg` on ``{p}/registrar/command``.

    main_sensor: the sensor every transform maps into, or None before there is one.
    user_mode: one of :data:`USER_MODES`. frozen: the whole registrar is frozen.
    sensors: every sensor's registration (at most :data:`MAX_SENSORS`, distinct sensor ids).
    t_ns: mesh time of the snapshot. service / instance: who publishes it.
    """

    TYPE: ClassVar[str] = "registration_state"

    main_sensor: str | None
    user_mode: str
    frozen: bool
    sensors: tuple[RegistrationMsg, ...]
    t_ns: int
    service: str
    instance: str

    def _to_wire(self) -> dict:
        sensors = []
        for i, s in enumerate(self.sensors):
            if not isinstance(s, RegistrationMsg):
                raise TypeError(f"sensors[{i}]: expected a RegistrationMsg, got {wire.brief(s)}")
            sensors.append(wire.nested(s._to_wire(f"sensors[{i}]")))
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "main_sensor": self.main_sensor,
            "user_mode": self.user_mode,
            "frozen": self.frozen,
            "sensors": sensors,
            "t_ns": self.t_ns,
            "service": self.service,
            "instance": self.instance,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        main = wire.req(d, "main_sensor")
        main = None if main is None else wire.ident(main, "main_sensor")
        user_mode = wire.choice(wire.req(d, "user_mode"), "user_mode", USER_MODES)
        frozen = wire.boolean(wire.req(d, "frozen"), "frozen")
        raw = wire.array(wire.req(d, "sensors"), "sensors", MAX_SENSORS, "sensors")
        sensors = []
        seen: dict[str, int] = {}
        for i, s in enumerate(raw):
            w = f"sensors[{i}]"
            reg = RegistrationMsg._from_wire(wire.obj(s, w), w)
            wire.distinct(seen, reg.sensor_id, i, f"{w}.sensor_id", "sensor id", "sensors")
            sensors.append(reg)
        return cls(
            main_sensor=main,
            user_mode=user_mode,
            frozen=frozen,
            sensors=tuple(sensors),
            t_ns=wire.integer(wire.req(d, "t_ns"), "t_ns"),
            service=wire.ident(wire.req(d, "service"), "service"),
            instance=wire.ident(wire.req(d, "instance"), "instance"),
        )


@dataclass(frozen=True)
class RegistrationCommandMsg(wire.Wire):
    """A request to the registrar, the query payload on ``{p}/registrar/command``; the reply is
    the :class:`RegistrationStateMsg` after the command, or a reply error naming what is wrong.

    command: one of :data:`REGISTRATION_COMMANDS`. reset: forget ``sensor``'s registration (None:
    every sensor's). set: use ``transform`` as ``sensor``'s sensor2main (both required).
    main: make ``sensor`` the main sensor (required). freeze / unfreeze: stop / resume updating
    ``sensor`` (None: the whole registrar). transform: only for ``set``; decoded with
    ``source`` = sensor and ``target`` = ``"main"`` (the wire does not name the main sensor).
    """

    TYPE: ClassVar[str] = "registration_command"

    command: str
    sensor: str | None = None
    transform: RigidTransform | None = None

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "command": self.command,
            "sensor": self.sensor,
            "transform": _transform_to_wire(self.transform, "transform"),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        command = wire.choice(wire.req(d, "command"), "command", REGISTRATION_COMMANDS)
        sensor = wire.req(d, "sensor")
        if sensor is None:
            if command in ("set", "main"):
                raise MessageError("sensor", f"required for the command {command!r}")
        else:
            sensor = wire.ident(sensor, "sensor")
        raw_t = wire.req(d, "transform")
        if command == "set" and raw_t is None:
            raise MessageError("transform", "required for the command 'set'")
        if command != "set" and raw_t is not None:
            raise MessageError("transform", f"must be null for the command {command!r}")
        transform = (
            None if raw_t is None else _transform_from_wire(raw_t, "transform", sensor, "main")
        )
        return cls(command, sensor, transform)
