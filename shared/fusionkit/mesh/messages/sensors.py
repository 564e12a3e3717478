"""What a sensor publishes: its body frames, what it says about itself, and (simulated) truth.

Wire format (all times are int nanoseconds of MESH time, positions metres)::

    bodies       {"type":"bodies","v":1,"sensor":id,"seq":int>=0,"t_capture_ns":int,
                  "t_sent_ns":int|null,"bodies":[{"tracking_id":int>=0,
                  "positions":[[x,y,z]]*25,"states":[0..2]*25,"orientations":[[w,x,y,z]]*25}]}
    sensor_info  {"type":"sensor_info","v":1,"info":{sensor_id, serial, intrinsics, fps, source,
                  extra} (fusionkit.formats.recording.sensor_info_to_dict),
                  "clock":{"offset_ns","rtt_ns","t_sync_ns","samples"}|null}
    truth        {"type":"truth","v":1,"t_ns":int,"person_ids":[int]*P,"positions":[[[x,y,z]]*25]*P}

Body and truth positions are rounded on encode to 4 decimals (0.1 mm), quaternion components to
5 (1e-5). At most :data:`MAX_BODIES` bodies with distinct tracking ids (0..2**64-1), tracking
states 0..2, at most :data:`MAX_PERSONS` truth persons with distinct ids.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Self

import numpy as np
import orjson

from fusionkit.formats.recording import (
    POSITION_DECIMALS,
    QUAT_DECIMALS,
    sensor_info_from_dict,
    sensor_info_to_dict,
)
from fusionkit.frames import Body, BodyFrame, SensorInfo, TruthFrame
from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.wire import SCHEMA_VERSION, MessageError
from fusionkit.skeleton import JOINT_COUNT

#: The Kinect v2 tracks at most 6 bodies.
MAX_BODIES = 6
MAX_PERSONS = 64
_POSITIONS_SHAPE = (JOINT_COUNT, 3)


def _states(v: Any, field: str) -> np.ndarray:
    """(25,) int8 tracking states 0..2."""
    if isinstance(v, np.ndarray):  # encoding: Body.states, already (25,) int8
        if v.shape == (JOINT_COUNT,) and v.dtype.kind in "iu" and ((v >= 0) & (v <= 2)).all():
            return v
        v = v.tolist()
    elif (
        type(v) is list
        and len(v) == JOINT_COUNT
        and set(map(type, v)) == {int}
        and min(v) >= 0
        and max(v) <= 2
    ):
        return np.array(v, dtype=np.int8)
    if type(v) is not list:
        raise MessageError(field, f"expected an array of {JOINT_COUNT} states, got {wire.brief(v)}")
    if len(v) != JOINT_COUNT:
        raise MessageError(field, f"expected {JOINT_COUNT} tracking states, got {len(v)}")
    for j, s in enumerate(v):
        if type(s) is not int or not 0 <= s <= 2:
            raise MessageError(
                f"{field}[{j}]", f"expected a tracking state 0..2, got {wire.brief(s)}"
            )
    raise MessageError(field, "malformed tracking states")  # unreachable


@dataclass(frozen=True)
class BodyFrameMsg(wire.Wire):
    """One sensor's body frame on ``{p}/sensors/{sensor}/bodies``.

    frame.t_capture_ns: MESH time (the capture node converts its local clock before sending).
    t_sent_ns: mesh time at which the frame was put, or None.
    """

    TYPE: ClassVar[str] = "bodies"

    frame: BodyFrame
    t_sent_ns: int | None = None

    def _to_wire(self) -> dict:
        f = self.frame
        if not isinstance(f, BodyFrame):
            raise TypeError(f"frame: expected a BodyFrame, got {wire.brief(f)}")
        bodies = []
        for i, b in enumerate(f.bodies):
            if not isinstance(b, Body):
                raise TypeError(f"bodies[{i}]: expected a Body, got {wire.brief(b)}")
            bodies.append(
                {
                    "tracking_id": b.tracking_id,
                    "positions": wire.rounded(b.positions, POSITION_DECIMALS),
                    "states": b.states,
                    "orientations": wire.rounded(b.orientations, QUAT_DECIMALS),
                }
            )
        return {
            **wire.sensor_frame_header(
                self.TYPE, f.sensor_id, f.seq, f.t_capture_ns, self.t_sent_ns
            ),
            "bodies": bodies,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        sensor, seq, t_capture, t_sent = wire.read_sensor_frame_header(d)
        raw = wire.array(wire.req(d, "bodies"), "bodies", MAX_BODIES, "bodies")
        bodies = []
        seen: dict[int, int] = {}
        for i, b in enumerate(raw):
            w = f"bodies[{i}]"
            b = wire.obj(b, w)
            tid = wire.integer(
                wire.req(b, "tracking_id", w), f"{w}.tracking_id", lo=0, hi=wire.U64_MAX
            )
            wire.distinct(seen, tid, i, f"{w}.tracking_id", "tracking id", "bodies")
            p = wire.float_array(wire.req(b, "positions", w), _POSITIONS_SHAPE, f"{w}.positions")
            s = _states(wire.req(b, "states", w), f"{w}.states")
            q = wire.orientations(wire.req(b, "orientations", w), f"{w}.orientations")
            bodies.append(Body(tid, p, s, q))
        return cls(BodyFrame(sensor, seq, t_capture, tuple(bodies)), t_sent)


@dataclass(frozen=True)
class ClockStatus:
    """A capture node's view of the mesh clock.

    offset_ns: mesh - local. rtt_ns: round-trip time of the best sample (>= 0).
    t_sync_ns: mesh time of the last sync. samples: clock queries behind the estimate (>= 0).
    """

    offset_ns: int
    rtt_ns: int
    t_sync_ns: int
    samples: int


@dataclass(frozen=True)
class SensorInfoMsg(wire.Wire):
    """What a sensor says about itself, the reply of ``{p}/sensors/{sensor}/info``.

    clock: its node's mesh-clock status, or None before the first sync.
    """

    TYPE: ClassVar[str] = "sensor_info"

    info: SensorInfo
    clock: ClockStatus | None = None

    def _to_wire(self) -> dict:
        if not isinstance(self.info, SensorInfo):
            raise TypeError(f"info: expected a SensorInfo, got {wire.brief(self.info)}")
        try:
            info = sensor_info_to_dict(self.info)
        except (TypeError, ValueError) as e:
            raise MessageError("info", str(e)) from None
        try:  # extra is free-form: make sure it can go on the wire
            orjson.dumps(info["extra"], option=wire.DUMPS_OPTIONS)
        except orjson.JSONEncodeError as e:
            raise MessageError("info.extra", f"not JSON-serialisable ({e})") from None
        c = self.clock
        if c is not None and not isinstance(c, ClockStatus):
            raise TypeError(f"clock: expected a ClockStatus or None, got {wire.brief(c)}")
        clock = (
            None
            if c is None
            else {
                "offset_ns": c.offset_ns,
                "rtt_ns": c.rtt_ns,
                "t_sync_ns": c.t_sync_ns,
                "samples": c.samples,
            }
        )
        return {"type": self.TYPE, "v": SCHEMA_VERSION, "info": info, "clock": clock}

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        raw = wire.obj(wire.req(d, "info"), "info")
        wire.ident(wire.req(raw, "sensor_id", "info"), "info.sensor_id")
        wire.text(wire.req(raw, "serial", "info"), "info.serial")
        if "source" in raw:
            wire.text(raw["source"], "info.source")
        try:
            info = sensor_info_from_dict(raw, "info")
        except ValueError as e:  # recording's field errors carry .field and .msg
            raise MessageError(getattr(e, "field", "info"), getattr(e, "msg", str(e))) from None
        c = wire.req(d, "clock")
        clock = None
        if c is not None:
            c = wire.obj(c, "clock")
            clock = ClockStatus(
                offset_ns=wire.integer(wire.req(c, "offset_ns", "clock"), "clock.offset_ns"),
                rtt_ns=wire.integer(wire.req(c, "rtt_ns", "clock"), "clock.rtt_ns", lo=0),
                t_sync_ns=wire.integer(wire.req(c, "t_sync_ns", "clock"), "clock.t_sync_ns"),
                samples=wire.integer(wire.req(c, "samples", "clock"), "clock.samples", lo=0),
            )
        return cls(info, clock)


@dataclass(frozen=True)
class TruthFrameMsg(wire.Wire):
    """Simulated ground truth on ``{p}/truth/world`` (evaluation and training only).

    frame.t_ns: mesh time. frame.positions: (P, 25, 3) world-frame metres.
    """

    TYPE: ClassVar[str] = "truth"

    frame: TruthFrame

    def _to_wire(self) -> dict:
        f = self.frame
        if not isinstance(f, TruthFrame):
            raise TypeError(f"frame: expected a TruthFrame, got {wire.brief(f)}")
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "t_ns": f.t_ns,
            "person_ids": f.person_ids.tolist(),
            "positions": wire.rounded(f.positions, POSITION_DECIMALS),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        t_ns = wire.integer(wire.req(d, "t_ns"), "t_ns")
        raw_ids = wire.array(wire.req(d, "person_ids"), "person_ids", MAX_PERSONS, "person ids")
        ids: dict[int, int] = {}
        for i, pid in enumerate(raw_ids):
            pid = wire.integer(pid, f"person_ids[{i}]")
            wire.distinct(ids, pid, i, f"person_ids[{i}]", "person id", "person_ids")
        shape = (len(ids), JOINT_COUNT, 3)
        p = wire.float_array(wire.req(d, "positions"), shape, "positions")
        return cls(TruthFrame(t_ns, np.array(list(ids), dtype=np.int64), p))
