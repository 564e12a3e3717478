"""The mesh's message schemas: what travels on each key, as JSON objects encoded with orjson.

Every payload is one JSON object with ``"type"`` (which message) and ``"v"`` (the schema version,
:data:`SCHEMA_VERSION`). Each message is a frozen dataclass with ``encode() -> bytes`` and
``decode(payload) -> message``; :func:`decode_message` dispatches on ``"type"`` and
:func:`message_to_jsonable` returns the validated JSON object (what ``fusionkit sub`` prints).

Wire format (all times are int nanoseconds of MESH time, positions metres)::

    bodies       {"type":"bodies","v":1,"sensor":id,"seq":int>=0,"t_capture_ns":int,
                  "t_sent_ns":int|null,"bodies":[{"tracking_id":int>=0,
                  "positions":[[x,y,z]]*25,"states":[0..2]*25,"orientations":[[w,x,y,z]]*25}]}
    sensor_info  {"type":"sensor_info","v":1,"info":{sensor_id, serial, intrinsics, fps, source,
                  extra} (fusionkit.formats.recording.sensor_info_to_dict),
                  "clock":{"offset_ns","rtt_ns","t_sync_ns","samples"}|null}
    truth        {"type":"truth","v":1,"t_ns":int,"person_ids":[int]*P,"positions":[[[x,y,z]]*25]*P}
    clock        {"type":"clock","v":1,"t_ns":int}
    stats        {"type":"stats","v":1,"service":id,"instance":id,"t_ns":int,"uptime_s":float,
                  "counters":{name:int>=0},"latency_ms":{name:float>=0}}
    registration {"type":"registration","v":1,"sensor_id":id,"main_sensor":id,"status":str,
                  "transform":{"rotation":[w,x,y,z],"translation":[x,y,z]}|null,"source":str,
                  "path":[id]*<=64,"rms_cm":float>=0|null,"samples":int>=0,
                  "diversity":{"extent_m":[float>=0]*3,"floor_cells":int>=0,"poor":bool},
                  "frozen":bool,"revision":int>=0,"t_updated_ns":int|null,"notes":[text]*<=8}
    registration_state   {"type":"registration_state","v":1,"main_sensor":id|null,
                  "user_mode":"single"|"pose","frozen":bool,"sensors":[registration]*<=64,
                  "t_ns":int,"service":id,"instance":id}  (sensors without their type and v)
    registration_command {"type":"registration_command","v":1,"command":str,"sensor":id|null,
                  "transform":transform|null}

    fused_user   {"type":"fused_user","v":1,"user_id":int>=0,"t_ns":int,"seq":int>=0,
                  "positions":[[x,y,z]|null]*25,"orientations":[[w,x,y,z]]*25,
                  "errors_cm":[float>=0|null]*25,"contributors":[0..64]*25,"sensors":[id]*<=64}
                 (null: a joint that could not be fused, e.g. no sensor tracked it)
    fused_frame  {"type":"fused_frame","v":1,"t_ns":int,"seq":int>=0,"t_published_ns":int,
                  "delay_ns":int>=0,"rate_hz":float>0,"data_model":"joint"|"bone",
                  "approach":"best"|"weighted"|"outlier","registered":bool,"sensors":[id]*<=64,
                  "users":[fused_user]*<=64}  (users without their type, v, t_ns and seq)
    fuser_config {"type":"fuser_config","v":1,"settings":{name: value | {name: value}}}

(rated, model_info, model_status and model_swap: see their classes.)

Precision: to keep payloads small, positions (body, truth and fused) are rounded on encode to 4
decimals (0.1 mm), quaternion components to 5 decimals (1e-5) and predicted errors to 2 (0.01 cm);
a registration's transform to 9
decimals (rotation quaternion) and 6 decimals (translation, 1 µm); every other number is exact. A
decoded message therefore equals the encoded one within those roundings.

Validation: decoding checks everything before building a message, and encoding checks the same
rules before sending, so a publisher fails at its end rather than every consumer dropping its
frames. Every failure is a :class:`MessageError` whose ``field`` is the dotted path of the first
bad value (``bodies[1].positions[7][2]``), or ``payload`` for the payload as a whole. The rules:

* the payload is at most :data:`MAX_PAYLOAD_BYTES` (checked before parsing), one JSON object;
* ``v`` is an integer, not newer than :data:`SCHEMA_VERSION` (a newer sender needs a newer
  reader) and not older than 1; ``type`` names this message;
* integers are JSON integers (never booleans or floats), timestamps fit in a signed 64-bit int,
  ``seq`` >= 0, ``tracking_id`` in 0..2**64-1, tracking states in 0..2; numbers are finite;
* at most :data:`MAX_BODIES` bodies with distinct tracking ids; arrays have exactly the shapes
  above; at most :data:`MAX_PERSONS` truth persons with distinct ids;
* each orientation is a unit quaternion within :data:`UNIT_QUATERNION_TOLERANCE` (1e-2, loose
  enough for the SDK's float32 output and our 1e-5 rounding) **or all zeros**: the Kinect SDK
  (and NTU RGB+D files) report ``0 0 0 0`` for the end joints, which have no orientation;
  a transform's rotation is a unit quaternion within the same tolerance (never all zeros);
* a registration's ``transform`` is null exactly when its ``status`` is ``unregistered``; a
  command's ``transform`` is given exactly for ``set``, and ``set`` and ``main`` name a sensor;
* a fused frame holds at most :data:`MAX_USERS` users with distinct ``user_id``s and at most
  :data:`MAX_SENSORS` distinct sensors; a fuser config's settings are at most
  :data:`MAX_CONFIG_ENTRIES` names (``[a-z][a-z0-9_]*``) of numbers, strings, booleans, null,
  short arrays of numbers, or one level of nested objects of those (``filters``); what the
  values mean is the fusion core's to check (``FuserSettings.updated``);
* ids (sensor, service, instance, stats names) follow :data:`fusionkit.mesh.keys.ID_RE`;
  free text (serial, source) is at most :data:`MAX_TEXT_LENGTH` characters; a stats message
  holds at most :data:`MAX_STATS_ENTRIES` counters and as many latencies.

Object fields not listed above are ignored, so a reader tolerates additions that do not change
the meaning of a version.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from itertools import chain
from types import MappingProxyType
from typing import Any, ClassVar, NoReturn, Self

import numpy as np
import orjson

from fusionkit.formats.recording import (
    POSITION_DECIMALS,
    QUAT_DECIMALS,
    sensor_info_from_dict,
    sensor_info_to_dict,
)
from fusionkit.frames import Body, BodyFrame, SensorInfo, TruthFrame
from fusionkit.geometry import RigidTransform
from fusionkit.mesh.keys import ID_RE, ID_RULE
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "FUSION_APPROACHES",
    "FUSION_DATA_MODELS",
    "MAX_BODIES",
    "MAX_CONFIG_ENTRIES",
    "MAX_NOTES",
    "MAX_PAYLOAD_BYTES",
    "MAX_PERSONS",
    "MAX_SENSORS",
    "MAX_STATS_ENTRIES",
    "MAX_TEXT_LENGTH",
    "MAX_USERS",
    "MESSAGE_TYPES",
    "POSITION_DECIMALS",
    "QUAT_DECIMALS",
    "REGISTRATION_COMMANDS",
    "REGISTRATION_SOURCES",
    "REGISTRATION_STATUSES",
    "SCHEMA_VERSION",
    "TRANSFORM_QUAT_DECIMALS",
    "TRANSLATION_DECIMALS",
    "UNIT_QUATERNION_TOLERANCE",
    "USER_MODES",
    "BodyFrameMsg",
    "ClockReplyMsg",
    "ClockStatus",
    "Diversity",
    "ERROR_DECIMALS",
    "FusedFrameMsg",
    "FusedUserMsg",
    "FuserConfigMsg",
    "Message",
    "MessageError",
    "ModelInfoMsg",
    "ModelRef",
    "ModelStatusMsg",
    "ModelSwapMsg",
    "RatedFrameMsg",
    "RegistrationCommandMsg",
    "RegistrationMsg",
    "RegistrationStateMsg",
    "SensorInfoMsg",
    "ServiceStatsMsg",
    "TruthFrameMsg",
    "decode_message",
    "message_to_jsonable",
]

#: The schema version this module writes; it reads this version and older ones (only 1 exists).
SCHEMA_VERSION = 1
#: Payloads above this size are refused before parsing (a frame of 6 bodies is ~10 kB).
MAX_PAYLOAD_BYTES = 1 << 20
#: The Kinect v2 tracks at most 6 bodies.
MAX_BODIES = 6
MAX_PERSONS = 64
MAX_TEXT_LENGTH = 256
MAX_STATS_ENTRIES = 256
MAX_METRICS_BYTES = 64 * 1024
#: Predicted errors are rounded to 0.01 cm on the wire.
ERROR_DECIMALS = 2
#: Allowed deviation of a quaternion's norm from 1 (all-zero quaternions are also allowed).
UNIT_QUATERNION_TOLERANCE = 1e-2
#: A registration's transform on the wire: quaternion to 1e-9, translation to 1 µm.
TRANSFORM_QUAT_DECIMALS = 9
TRANSLATION_DECIMALS = 6
#: At most this many sensors in a registration state, and ids in a registration's path.
MAX_SENSORS = 64
#: At most this many notes (warnings) in a registration.
MAX_NOTES = 8
REGISTRATION_STATUSES = ("unregistered", "converging", "registered", "stale")
REGISTRATION_SOURCES = ("main", "skeleton", "marker", "manual", "restored", "none")
REGISTRATION_COMMANDS = ("reset", "set", "main", "freeze", "unfreeze")
USER_MODES = ("single", "pose")
#: The fuser's data models and fusion approaches (fusionkit.fusion.fuser.FuserSettings).
FUSION_DATA_MODELS = ("joint", "bone")
FUSION_APPROACHES = ("best", "weighted", "outlier")
#: At most this many users in a fused frame.
MAX_USERS = 64
#: At most this many names in a fuser config (and in each nested object of it).
MAX_CONFIG_ENTRIES = 64
#: At most this many numbers in an array value of a fuser config.
MAX_CONFIG_ARRAY = 16

_UNIT_NORM2_LO = (1.0 - UNIT_QUATERNION_TOLERANCE) ** 2
_UNIT_NORM2_HI = (1.0 + UNIT_QUATERNION_TOLERANCE) ** 2
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1
_U64_MAX = 2**64 - 1
_DUMPS_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
_NUMBER_TYPES = frozenset({int, float})
_HEX_RE = re.compile(r"[0-9a-f]{8,64}")
_POSITIONS_SHAPE = (JOINT_COUNT, 3)
_ORIENTATIONS_SHAPE = (JOINT_COUNT, 4)
_CONFIG_NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")


class MessageError(ValueError):
    """A payload (or a message to encode) is malformed.

    field: dotted path of the first bad value (``bodies[0].positions[3][1]``), ``payload`` for
    the payload as a whole. reason: what is wrong. ``str(err)`` is ``"<field>: <reason>"``.
    """

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


# --------------------------------------------------------------------------------------------
# Field validation (shared by decode and encode: the encoder validates what it will send)
# --------------------------------------------------------------------------------------------


def _brief(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _req(d: dict, key: str, where: str = "") -> Any:
    try:
        return d[key]
    except KeyError:
        raise MessageError(f"{where}.{key}" if where else key, "missing") from None


def _obj(v: Any, field: str) -> dict:
    if type(v) is not dict:
        raise MessageError(field, f"expected an object, got {_brief(v)}")
    return v


def _int(v: Any, field: str, lo: int = _I64_MIN, hi: int = _I64_MAX) -> int:
    if type(v) is not int:  # bool is a subclass of int, not an int here
        if not isinstance(v, np.integer):
            raise MessageError(field, f"expected an integer, got {_brief(v)}")
        v = int(v)
    if v < lo:
        raise MessageError(field, f"must be >= {lo}, got {v}")
    if v > hi:
        raise MessageError(field, f"must be <= {hi}, got {v}")
    return v


def _opt_int(v: Any, field: str) -> int | None:
    return None if v is None else _int(v, field)


def _float(v: Any, field: str, lo: float | None = None) -> float:
    if type(v) not in _NUMBER_TYPES and not isinstance(v, np.integer | np.floating):
        raise MessageError(field, f"expected a number, got {_brief(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise MessageError(field, f"not a finite number ({v!r})")
    if lo is not None and v < lo:
        raise MessageError(field, f"must be >= {lo}, got {v}")
    return v


def _id(v: Any, field: str) -> str:
    if type(v) is not str or ID_RE.fullmatch(v) is None:
        raise MessageError(field, f"invalid id {_brief(v)}; an id is {ID_RULE}")
    return v


def _text(v: Any, field: str) -> str:
    if type(v) is not str:
        raise MessageError(field, f"expected a string, got {_brief(v)}")
    if len(v) > MAX_TEXT_LENGTH:
        raise MessageError(field, f"at most {MAX_TEXT_LENGTH} characters, got {len(v)}")
    return v


def _bool(v: Any, field: str) -> bool:
    if type(v) is not bool:
        if not isinstance(v, np.bool_):
            raise MessageError(field, f"expected true/false, got {_brief(v)}")
        v = bool(v)
    return v


def _choice(v: Any, field: str, choices: tuple[str, ...]) -> str:
    if type(v) is not str or v not in choices:
        raise MessageError(field, f"expected one of {', '.join(choices)}; got {_brief(v)}")
    return v


def _list(v: Any, field: str, max_len: int, what: str) -> list:
    if type(v) is not list:
        raise MessageError(field, f"expected an array of {what}, got {_brief(v)}")
    if len(v) > max_len:
        raise MessageError(field, f"at most {max_len} {what}, got {len(v)}")
    return v


def _float_array(v: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` from nested JSON lists (or, when encoding, an
    array). Whole-array numpy checks; only a failure walks the lists to name the bad element.
    """
    if isinstance(v, np.ndarray):  # encoding: our own rounded array
        if v.dtype.kind not in "iuf":
            raise MessageError(field, f"expected numbers, got an array of {v.dtype}")
        if v.shape != shape:
            raise MessageError(field, f"expected shape {shape}, got {v.shape}")
        a = v.astype(np.float64, copy=False)
        if not np.isfinite(a).all():
            _raise_first_bad(a.tolist(), shape, field)
        return a
    if shape[0] == 0 and v == []:
        return np.zeros(shape, dtype=np.float64)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (ValueError, TypeError):
        _raise_first_bad(v, shape, field)
    # numpy turns booleans and numeric strings into floats: check the element types too.
    if a.shape != shape or not np.isfinite(a).all() or not _numbers_only(v, len(shape)):
        _raise_first_bad(v, shape, field)
    return a


def _numbers_only(v: list, ndim: int) -> bool:
    flat = v
    for _ in range(ndim - 1):
        flat = chain.from_iterable(flat)
    return set(map(type, flat)) <= _NUMBER_TYPES


def _raise_first_bad(v: Any, shape: tuple[int, ...], field: str) -> NoReturn:
    err = _first_bad(v, shape, field) or MessageError(field, f"expected shape {shape}")
    raise err


def _first_bad(v: Any, shape: tuple[int, ...], field: str) -> MessageError | None:
    if type(v) is not list:
        return MessageError(field, f"expected an array of shape {shape}, got {_brief(v)}")
    if len(v) != shape[0]:
        return MessageError(field, f"expected {shape[0]} elements, got {len(v)}")
    for k, x in enumerate(v):
        where = f"{field}[{k}]"
        if len(shape) > 1:
            err = _first_bad(x, shape[1:], where)
            if err is not None:
                return err
        elif type(x) not in _NUMBER_TYPES:
            return MessageError(where, f"expected a number, got {_brief(x)}")
        elif not math.isfinite(x):
            return MessageError(where, f"not a finite number ({x!r})")
    return None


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
        raise MessageError(field, f"expected an array of {JOINT_COUNT} states, got {_brief(v)}")
    if len(v) != JOINT_COUNT:
        raise MessageError(field, f"expected {JOINT_COUNT} tracking states, got {len(v)}")
    for j, s in enumerate(v):
        if type(s) is not int or not 0 <= s <= 2:
            raise MessageError(f"{field}[{j}]", f"expected a tracking state 0..2, got {_brief(s)}")
    raise MessageError(field, "malformed tracking states")  # unreachable


def _orientations(v: Any, field: str) -> np.ndarray:
    """(25, 4) quaternions (w, x, y, z), each unit-norm within the tolerance or all zeros."""
    q = _float_array(v, _ORIENTATIONS_SHAPE, field)
    norm2 = (q * q).sum(axis=1)
    if norm2.min() >= _UNIT_NORM2_LO and norm2.max() <= _UNIT_NORM2_HI:
        return q  # fast path: every joint has an orientation
    norm = np.sqrt(norm2)
    bad = (np.abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE) & (norm != 0.0)
    if bad.any():
        j = int(np.argmax(bad))
        raise MessageError(
            f"{field}[{j}]",
            f"not a unit quaternion (norm {norm[j]:.6g}); expected norm 1 ± "
            f"{UNIT_QUATERNION_TOLERANCE} or all zeros (no orientation)",
        )
    return q


def _quaternion(v: Any, field: str) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) within the orientations' tolerance; all zeros refused."""
    q = _float_array(v, (4,), field)
    norm2 = float(q @ q)
    if not _UNIT_NORM2_LO <= norm2 <= _UNIT_NORM2_HI:
        raise MessageError(
            field,
            f"not a unit quaternion (norm {math.sqrt(norm2):.6g}); expected norm 1 ± "
            f"{UNIT_QUATERNION_TOLERANCE}",
        )
    return q


def _transform_to_wire(t: Any, field: str) -> dict | None:
    """A RigidTransform (or None) as the wire's transform object:
    ``{"rotation": [w, x, y, z], "translation": [x, y, z]}`` (rounded), or None.
    """
    if t is None:
        return None
    if not isinstance(t, RigidTransform):
        raise TypeError(f"{field}: expected a RigidTransform or None, got {_brief(t)}")
    return {
        "rotation": _round(t.quat, TRANSFORM_QUAT_DECIMALS),
        "translation": _round(t.translation, TRANSLATION_DECIMALS),
    }


def _transform_from_wire(v: Any, field: str, source: str, target: str) -> RigidTransform:
    """The wire transform object at ``field`` as ``source2target``."""
    d = _obj(v, field)
    q = _quaternion(_req(d, "rotation", field), f"{field}.rotation")
    t = _float_array(_req(d, "translation", field), (3,), f"{field}.translation")
    return RigidTransform.from_quat(q, t, source, target)


def _name_map(v: Any, field: str, value: Callable[[Any, str], Any]) -> dict:
    """A stats mapping: at most MAX_STATS_ENTRIES id-like names -> validated values."""
    v = _obj(v, field)
    if len(v) > MAX_STATS_ENTRIES:
        raise MessageError(field, f"at most {MAX_STATS_ENTRIES} entries, got {len(v)}")
    out = {}
    for name, x in v.items():
        if type(name) is not str or ID_RE.fullmatch(name) is None:
            raise MessageError(field, f"invalid name {_brief(name)}; a name is {ID_RULE}")
        out[name] = value(x, f"{field}.{name}")
    return out


def _round(a: np.ndarray, decimals: int) -> np.ndarray:
    r = np.round(np.asarray(a, dtype=np.float64), decimals)
    r += 0.0  # -0.0 -> 0.0: the same value, one byte shorter
    return r


# --------------------------------------------------------------------------------------------
# Payload framing
# --------------------------------------------------------------------------------------------


def _load(payload: bytes | bytearray | memoryview) -> dict:
    """Size check, then parse: the payload's JSON object."""
    if isinstance(payload, bytes | bytearray):
        size = len(payload)
    elif isinstance(payload, memoryview):
        size = payload.nbytes
    else:
        raise TypeError(
            f"payload: expected bytes, bytearray or memoryview, got {type(payload).__name__}"
        )
    if size > MAX_PAYLOAD_BYTES:
        raise MessageError("payload", f"{size} bytes, over the limit of {MAX_PAYLOAD_BYTES}")
    try:
        d = orjson.loads(payload)
    except orjson.JSONDecodeError as e:
        raise MessageError("payload", f"not valid JSON ({e})") from None
    if type(d) is not dict:
        raise MessageError("payload", f"expected a JSON object, got {type(d).__name__}")
    return d


def _type_of(d: dict) -> str:
    """Check ``v`` (first: a newer sender's new types should say "upgrade"), return ``type``."""
    v = _req(d, "v")
    if type(v) is not int:
        raise MessageError("v", f"expected an integer schema version, got {_brief(v)}")
    if v > SCHEMA_VERSION:
        raise MessageError(
            "v",
            f"schema version {v} is newer than this reader ({SCHEMA_VERSION}); upgrade fusionkit",
        )
    if v < 1:
        raise MessageError(
            "v", f"unsupported schema version {v}; this reader reads 1..{SCHEMA_VERSION}"
        )
    t = _req(d, "type")
    if type(t) is not str:
        raise MessageError("type", f"expected a string, got {_brief(t)}")
    return t


def _dumps(d: dict) -> bytes:
    out = orjson.dumps(d, option=_DUMPS_OPTIONS)
    if len(out) > MAX_PAYLOAD_BYTES:
        raise MessageError("payload", f"{len(out)} bytes, over the limit of {MAX_PAYLOAD_BYTES}")
    return out


class _Wire:
    """Shared encode/decode; each message defines TYPE, _to_wire and _from_wire."""

    TYPE: ClassVar[str]

    def _to_wire(self) -> dict:
        raise NotImplementedError

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        raise NotImplementedError

    def encode(self) -> bytes:
        """The JSON payload; MessageError (naming the field) if the message breaks a rule."""
        d = self._to_wire()
        type(self)._from_wire(d)  # the reader's rules, applied before sending
        return _dumps(d)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Parse and validate a payload of this type; MessageError naming the first bad field."""
        d = _load(payload)
        t = _type_of(d)
        if t != cls.TYPE:
            raise MessageError("type", f"expected {cls.TYPE!r}, got {_brief(t)}")
        return cls._from_wire(d)

    @classmethod
    def summarise(cls, d: dict) -> dict:
        """The validated wire object as a printable dict, large arrays summarised.

        No message has large arrays yet; an image message would override this to replace its
        pixels by e.g. ``{"shape": [424, 512], "dtype": "uint16", "bytes": 434176}``.
        """
        return d


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BodyFrameMsg(_Wire):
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
            raise TypeError(f"frame: expected a BodyFrame, got {_brief(f)}")
        bodies = []
        for i, b in enumerate(f.bodies):
            if not isinstance(b, Body):
                raise TypeError(f"bodies[{i}]: expected a Body, got {_brief(b)}")
            bodies.append(
                {
                    "tracking_id": b.tracking_id,
                    "positions": _round(b.positions, POSITION_DECIMALS),
                    "states": b.states,
                    "orientations": _round(b.orientations, QUAT_DECIMALS),
                }
            )
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "sensor": f.sensor_id,
            "seq": f.seq,
            "t_capture_ns": f.t_capture_ns,
            "t_sent_ns": self.t_sent_ns,
            "bodies": bodies,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        sensor = _id(_req(d, "sensor"), "sensor")
        seq = _int(_req(d, "seq"), "seq", lo=0)
        t_capture = _int(_req(d, "t_capture_ns"), "t_capture_ns")
        t_sent = _opt_int(_req(d, "t_sent_ns"), "t_sent_ns")
        raw = _list(_req(d, "bodies"), "bodies", MAX_BODIES, "bodies")
        bodies = []
        seen: dict[int, int] = {}
        for i, b in enumerate(raw):
            w = f"bodies[{i}]"
            b = _obj(b, w)
            tid = _int(_req(b, "tracking_id", w), f"{w}.tracking_id", lo=0, hi=_U64_MAX)
            if tid in seen:
                raise MessageError(
                    f"{w}.tracking_id", f"duplicate tracking id {tid} (also bodies[{seen[tid]}])"
                )
            seen[tid] = i
            p = _float_array(_req(b, "positions", w), _POSITIONS_SHAPE, f"{w}.positions")
            s = _states(_req(b, "states", w), f"{w}.states")
            q = _orientations(_req(b, "orientations", w), f"{w}.orientations")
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
class SensorInfoMsg(_Wire):
    """What a sensor says about itself, the reply of ``{p}/sensors/{sensor}/info``.

    clock: its node's mesh-clock status, or None before the first sync.
    """

    TYPE: ClassVar[str] = "sensor_info"

    info: SensorInfo
    clock: ClockStatus | None = None

    def _to_wire(self) -> dict:
        if not isinstance(self.info, SensorInfo):
            raise TypeError(f"info: expected a SensorInfo, got {_brief(self.info)}")
        try:
            info = sensor_info_to_dict(self.info)
        except (TypeError, ValueError) as e:
            raise MessageError("info", str(e)) from None
        try:  # extra is free-form: make sure it can go on the wire
            orjson.dumps(info["extra"], option=_DUMPS_OPTIONS)
        except orjson.JSONEncodeError as e:
            raise MessageError("info.extra", f"not JSON-serialisable ({e})") from None
        c = self.clock
        if c is not None and not isinstance(c, ClockStatus):
            raise TypeError(f"clock: expected a ClockStatus or None, got {_brief(c)}")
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
        raw = _obj(_req(d, "info"), "info")
        _id(_req(raw, "sensor_id", "info"), "info.sensor_id")
        _text(_req(raw, "serial", "info"), "info.serial")
        if "source" in raw:
            _text(raw["source"], "info.source")
        try:
            info = sensor_info_from_dict(raw, "info")
        except ValueError as e:  # recording's field errors carry .field and .msg
            raise MessageError(getattr(e, "field", "info"), getattr(e, "msg", str(e))) from None
        c = _req(d, "clock")
        clock = None
        if c is not None:
            c = _obj(c, "clock")
            clock = ClockStatus(
                offset_ns=_int(_req(c, "offset_ns", "clock"), "clock.offset_ns"),
                rtt_ns=_int(_req(c, "rtt_ns", "clock"), "clock.rtt_ns", lo=0),
                t_sync_ns=_int(_req(c, "t_sync_ns", "clock"), "clock.t_sync_ns"),
                samples=_int(_req(c, "samples", "clock"), "clock.samples", lo=0),
            )
        return cls(info, clock)


@dataclass(frozen=True)
class TruthFrameMsg(_Wire):
    """Simulated ground truth on ``{p}/truth/world`` (evaluation and training only).

    frame.t_ns: mesh time. frame.positions: (P, 25, 3) world-frame metres.
    """

    TYPE: ClassVar[str] = "truth"

    frame: TruthFrame

    def _to_wire(self) -> dict:
        f = self.frame
        if not isinstance(f, TruthFrame):
            raise TypeError(f"frame: expected a TruthFrame, got {_brief(f)}")
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "t_ns": f.t_ns,
            "person_ids": f.person_ids.tolist(),
            "positions": _round(f.positions, POSITION_DECIMALS),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        t_ns = _int(_req(d, "t_ns"), "t_ns")
        raw_ids = _list(_req(d, "person_ids"), "person_ids", MAX_PERSONS, "person ids")
        ids: dict[int, int] = {}
        for i, pid in enumerate(raw_ids):
            pid = _int(pid, f"person_ids[{i}]")
            if pid in ids:
                raise MessageError(
                    f"person_ids[{i}]", f"duplicate person id {pid} (also person_ids[{ids[pid]}])"
                )
            ids[pid] = i
        shape = (len(ids), JOINT_COUNT, 3)
        p = _float_array(_req(d, "positions"), shape, "positions")
        return cls(TruthFrame(t_ns, np.array(list(ids), dtype=np.int64), p))


@dataclass(frozen=True)
class ClockReplyMsg(_Wire):
    """The mesh clock's reply on ``{p}/clock``: its time ``t_ns`` when it answered."""

    TYPE: ClassVar[str] = "clock"

    t_ns: int

    def _to_wire(self) -> dict:
        return {"type": self.TYPE, "v": SCHEMA_VERSION, "t_ns": self.t_ns}

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        return cls(_int(_req(d, "t_ns"), "t_ns"))


@dataclass(frozen=True)
class ServiceStatsMsg(_Wire):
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
                raise TypeError(f"{name}: expected a mapping, got {_brief(getattr(self, name))}")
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
            service=_id(_req(d, "service"), "service"),
            instance=_id(_req(d, "instance"), "instance"),
            t_ns=_int(_req(d, "t_ns"), "t_ns"),
            uptime_s=_float(_req(d, "uptime_s"), "uptime_s", lo=0.0),
            counters=_name_map(_req(d, "counters"), "counters", lambda x, f: _int(x, f, lo=0)),
            latency_ms=_name_map(
                _req(d, "latency_ms"), "latency_ms", lambda x, f: _float(x, f, lo=0.0)
            ),
        )


@dataclass(frozen=True)
class ModelRef:
    """Which error model rated a frame: its name, version and content hash (sha256 hex)."""

    name: str
    version: str
    sha256: str

    def _to_wire(self) -> dict:
        return {"name": self.name, "version": self.version, "sha256": self.sha256}

    @classmethod
    def _from_wire(cls, v: Any, field: str) -> Self:
        """From the object ``v`` at ``field`` ("" = the top level of a message)."""
        d = _obj(v, field or "payload")
        at = f"{field}." if field else ""
        sha = _text(_req(d, "sha256", field), f"{at}sha256")
        if _HEX_RE.fullmatch(sha) is None:
            raise MessageError(f"{at}sha256", f"expected hex digits, got {_brief(sha)}")
        return cls(
            name=_text(_req(d, "name", field), f"{at}name"),
            version=_text(_req(d, "version", field), f"{at}version"),
            sha256=sha,
        )


@dataclass(frozen=True)
class RatedFrameMsg(_Wire):
    """A body frame with a predicted error per joint, on ``{p}/sensors/{sensor}/rated``.

    The wire object is the ``bodies`` message's with ``"type": "rated"``, an ``errors_cm``
    array of 25 non-negative numbers (cm, rounded to 0.01) in every body, and ``model``: the
    error model that rated it. errors_cm: (B, 25) float, B = len(frame.bodies).
    t_rated_ns: mesh time at which the rating was published.
    """

    TYPE: ClassVar[str] = "rated"

    frame: BodyFrame
    errors_cm: np.ndarray
    model: ModelRef
    t_sent_ns: int | None = None
    t_rated_ns: int | None = None

    def _to_wire(self) -> dict:
        d = BodyFrameMsg(self.frame, self.t_sent_ns)._to_wire()
        d["type"] = self.TYPE
        e = np.asarray(self.errors_cm, dtype=np.float64)
        if e.shape != (len(self.frame.bodies), JOINT_COUNT):
            raise MessageError(
                "errors_cm",
                f"expected shape ({len(self.frame.bodies)}, {JOINT_COUNT}), got {e.shape}",
            )
        for i, b in enumerate(d["bodies"]):
            b["errors_cm"] = _round(e[i], ERROR_DECIMALS)
        if not isinstance(self.model, ModelRef):
            raise TypeError(f"model: expected a ModelRef, got {_brief(self.model)}")
        d["model"] = self.model._to_wire()
        d["t_rated_ns"] = self.t_rated_ns
        return d

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        inner = BodyFrameMsg._from_wire(d)
        raw = d["bodies"]  # validated as a list of objects by the line above
        errors = np.empty((len(raw), JOINT_COUNT), dtype=np.float64)
        for i, b in enumerate(raw):
            w = f"bodies[{i}].errors_cm"
            e = _float_array(_req(b, "errors_cm", f"bodies[{i}]"), (JOINT_COUNT,), w)
            if (e < 0).any():
                j = int(np.flatnonzero(e < 0)[0])
                raise MessageError(f"{w}[{j}]", f"must be >= 0, got {e[j]}")
            errors[i] = e
        return cls(
            frame=inner.frame,
            errors_cm=errors,
            model=ModelRef._from_wire(_req(d, "model"), "model"),
            t_sent_ns=inner.t_sent_ns,
            t_rated_ns=_opt_int(_req(d, "t_rated_ns"), "t_rated_ns"),
        )


def _metrics(v: Any, field: str) -> dict:
    """A JSON object of metrics (numbers, strings, nested objects and arrays), size-bounded."""
    d = _obj(v, field)
    if len(orjson.dumps(d)) > MAX_METRICS_BYTES:
        raise MessageError(field, f"larger than {MAX_METRICS_BYTES} bytes")
    return d


@dataclass(frozen=True)
class ModelInfoMsg(_Wire):
    """The error model a service is serving, answered on ``{p}/models/error/active``.

    kind: boosting | gamma | linear | state_linear. sha256: hex digest of the ONNX bytes.
    feature_names: the model's input columns in order. metrics: its cross-validated metrics.
    source: where it came from (a path, or ``upload``). t_loaded_ns: mesh time it went live.
    service / instance: who serves it.
    """

    TYPE: ClassVar[str] = "model_info"

    name: str
    kind: str
    version: str
    sha256: str
    feature_names: tuple[str, ...]
    metrics: Mapping[str, Any]
    source: str
    t_loaded_ns: int
    service: str
    instance: str

    def ref(self) -> ModelRef:
        return ModelRef(self.name, self.version, self.sha256)

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "name": self.name,
            "kind": self.kind,
            "version": self.version,
            "sha256": self.sha256,
            "feature_names": list(self.feature_names),
            "metrics": dict(self.metrics),
            "source": self.source,
            "t_loaded_ns": self.t_loaded_ns,
            "service": self.service,
            "instance": self.instance,
        }

    @classmethod
    def _from_wire(cls, d: dict, at: str = "") -> Self:
        """``at``: the field path when embedded in another message (e.g. ``serving``)."""
        f = f"{at}." if at else ""
        ref = ModelRef._from_wire(d, at)
        names = _list(_req(d, "feature_names", at), f"{f}feature_names", 64, "names")
        return cls(
            name=ref.name,
            kind=_text(_req(d, "kind", at), f"{f}kind"),
            version=ref.version,
            sha256=ref.sha256,
            feature_names=tuple(_text(n, f"{f}feature_names[{i}]") for i, n in enumerate(names)),
            metrics=_metrics(_req(d, "metrics", at), f"{f}metrics"),
            source=_text(_req(d, "source", at), f"{f}source"),
            t_loaded_ns=_int(_req(d, "t_loaded_ns", at), f"{f}t_loaded_ns"),
            service=_id(_req(d, "service", at), f"{f}service"),
            instance=_id(_req(d, "instance", at), f"{f}instance"),
        )


def _nested(d: dict) -> dict:
    """A message's wire object embedded in another: without its own type and version."""
    return {k: v for k, v in d.items() if k not in ("type", "v")}


@dataclass(frozen=True)
class ModelStatusMsg(_Wire):
    """The outcome of a model swap, on ``{p}/models/error/status`` (latched).

    accepted: True when ``candidate`` went live. message: what happened, in words a user can
    act on (for a refusal: why, e.g. "input width 8, expected 10 features ..."). serving: the
    model serving after the attempt (the old one when refused), or None.
    """

    TYPE: ClassVar[str] = "model_status"

    accepted: bool
    candidate: str
    message: str
    t_ns: int
    serving: ModelInfoMsg | None
    service: str
    instance: str

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "accepted": self.accepted,
            "candidate": self.candidate,
            "message": self.message[:MAX_TEXT_LENGTH],
            "t_ns": self.t_ns,
            "serving": None if self.serving is None else _nested(self.serving._to_wire()),
            "service": self.service,
            "instance": self.instance,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        accepted = _bool(_req(d, "accepted"), "accepted")
        serving = _req(d, "serving")
        return cls(
            accepted=accepted,
            candidate=_text(_req(d, "candidate"), "candidate"),
            message=_text(_req(d, "message"), "message"),
            t_ns=_int(_req(d, "t_ns"), "t_ns"),
            serving=None
            if serving is None
            else ModelInfoMsg._from_wire(_obj(serving, "serving"), "serving"),
            service=_id(_req(d, "service"), "service"),
            instance=_id(_req(d, "instance"), "instance"),
        )


@dataclass(frozen=True)
class ModelSwapMsg(_Wire):
    """A request to serve the model file at ``path``, on ``{p}/models/error/swap``.

    path: relative to the service's models directory (``models/`` by default); paths that
    leave it are refused. (A model can also be put as raw ONNX bytes on
    ``{p}/models/error/upload``.)
    """

    TYPE: ClassVar[str] = "model_swap"

    path: str

    def _to_wire(self) -> dict:
        return {"type": self.TYPE, "v": SCHEMA_VERSION, "path": self.path}

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        path = _text(_req(d, "path"), "path")
        if not path:
            raise MessageError("path", "empty")
        return cls(path)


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
        d = _obj(v, field)
        w = f"{field}.extent_m"
        raw = _list(_req(d, "extent_m", field), w, 3, "numbers")
        if len(raw) != 3:
            raise MessageError(w, f"expected 3 numbers, got {len(raw)}")
        extent = tuple(_float(x, f"{w}[{k}]", lo=0.0) for k, x in enumerate(raw))
        return cls(
            extent_m=extent,  # type: ignore[arg-type]
            floor_cells=_int(_req(d, "floor_cells", field), f"{field}.floor_cells", lo=0),
            poor=_bool(_req(d, "poor", field), f"{field}.poor"),
        )


@dataclass(frozen=True)
class RegistrationMsg(_Wire):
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
            raise TypeError(f"{f}diversity: expected a Diversity, got {_brief(self.diversity)}")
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
        sensor = _id(_req(d, "sensor_id", at), f"{f}sensor_id")
        main = _id(_req(d, "main_sensor", at), f"{f}main_sensor")
        status = _choice(_req(d, "status", at), f"{f}status", REGISTRATION_STATUSES)
        raw_t = _req(d, "transform", at)
        if status == "unregistered" and raw_t is not None:
            raise MessageError(f"{f}transform", "must be null when status is 'unregistered'")
        if status != "unregistered" and raw_t is None:
            raise MessageError(f"{f}transform", f"required when status is {status!r}")
        transform = (
            None if raw_t is None else _transform_from_wire(raw_t, f"{f}transform", sensor, main)
        )
        source = _choice(_req(d, "source", at), f"{f}source", REGISTRATION_SOURCES)
        raw_path = _list(_req(d, "path", at), f"{f}path", MAX_SENSORS, "sensor ids")
        path = tuple(_id(s, f"{f}path[{i}]") for i, s in enumerate(raw_path))
        rms = _req(d, "rms_cm", at)
        rms = None if rms is None else _float(rms, f"{f}rms_cm", lo=0.0)
        samples = _int(_req(d, "samples", at), f"{f}samples", lo=0)
        diversity = Diversity._from_wire(_req(d, "diversity", at), f"{f}diversity")
        frozen = _bool(_req(d, "frozen", at), f"{f}frozen")
        revision = _int(_req(d, "revision", at), f"{f}revision", lo=0)
        t_updated = _opt_int(_req(d, "t_updated_ns", at), f"{f}t_updated_ns")
        raw_notes = _list(_req(d, "notes", at), f"{f}notes", MAX_NOTES, "notes")
        notes = tuple(_text(n, f"{f}notes[{i}]") for i, n in enumerate(raw_notes))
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
class RegistrationStateMsg(_Wire):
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
                raise TypeError(f"sensors[{i}]: expected a RegistrationMsg, got {_brief(s)}")
            sensors.append(_nested(s._to_wire(f"sensors[{i}]")))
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
        main = _req(d, "main_sensor")
        main = None if main is None else _id(main, "main_sensor")
        user_mode = _choice(_req(d, "user_mode"), "user_mode", USER_MODES)
        frozen = _bool(_req(d, "frozen"), "frozen")
        raw = _list(_req(d, "sensors"), "sensors", MAX_SENSORS, "sensors")
        sensors = []
        seen: dict[str, int] = {}
        for i, s in enumerate(raw):
            w = f"sensors[{i}]"
            reg = RegistrationMsg._from_wire(_obj(s, w), w)
            if reg.sensor_id in seen:
                raise MessageError(
                    f"{w}.sensor_id",
                    f"duplicate sensor id {reg.sensor_id!r} (also sensors[{seen[reg.sensor_id]}])",
                )
            seen[reg.sensor_id] = i
            sensors.append(reg)
        return cls(
            main_sensor=main,
            user_mode=user_mode,
            frozen=frozen,
            sensors=tuple(sensors),
            t_ns=_int(_req(d, "t_ns"), "t_ns"),
            service=_id(_req(d, "service"), "service"),
            instance=_id(_req(d, "instance"), "instance"),
        )


@dataclass(frozen=True)
class RegistrationCommandMsg(_Wire):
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
        command = _choice(_req(d, "command"), "command", REGISTRATION_COMMANDS)
        sensor = _req(d, "sensor")
        if sensor is None:
            if command in ("set", "main"):
                raise MessageError("sensor", f"required for the command {command!r}")
        else:
            sensor = _id(sensor, "sensor")
        raw_t = _req(d, "transform")
        if command == "set" and raw_t is None:
            raise MessageError("transform", "required for the command 'set'")
        if command != "set" and raw_t is not None:
            raise MessageError("transform", f"must be null for the command {command!r}")
        transform = (
            None if raw_t is None else _transform_from_wire(raw_t, "transform", sensor, "main")
        )
        return cls(command, sensor, transform)


def _sensor_ids(v: Any, field: str) -> tuple[str, ...]:
    """At most MAX_SENSORS distinct sensor ids."""
    raw = _list(v, field, MAX_SENSORS, "sensor ids")
    seen: dict[str, int] = {}
    for i, s in enumerate(raw):
        _id(s, f"{field}[{i}]")
        if s in seen:
            raise MessageError(
                f"{field}[{i}]", f"duplicate sensor id {s!r} (also {field}[{seen[s]}])"
            )
        seen[s] = i
    return tuple(raw)


def _contributors(v: Any, field: str) -> np.ndarray:
    """(25,) int64 counts of contributing sensors, each 0..MAX_SENSORS."""
    if isinstance(v, np.ndarray):  # encoding: the core's array
        ok = v.shape == (JOINT_COUNT,) and v.dtype.kind in "iu"
        if ok and ((v >= 0) & (v <= MAX_SENSORS)).all():
            return v.astype(np.int64, copy=False)
        v = v.tolist()
    if type(v) is not list:
        raise MessageError(field, f"expected an array of {JOINT_COUNT} counts, got {_brief(v)}")
    if len(v) != JOINT_COUNT:
        raise MessageError(field, f"expected {JOINT_COUNT} counts, got {len(v)}")
    return np.array(
        [_int(c, f"{field}[{j}]", lo=0, hi=MAX_SENSORS) for j, c in enumerate(v)], dtype=np.int64
    )


def _nulls(v: Any) -> bool:
    """A JSON list of JOINT_COUNT items with at least one null (a joint not fused)."""
    return type(v) is list and len(v) == JOINT_COUNT and any(x is None for x in v)


def _joints_or_null(v: Any, width: int, field: str) -> np.ndarray:
    """(25, width) finite numbers; a joint may be null (no sensor saw it): NaN once decoded."""
    if not _nulls(v):
        return _float_array(v, (JOINT_COUNT, width), field)
    out = np.full((JOINT_COUNT, width), np.nan)
    for j, x in enumerate(v):
        if x is not None:
            out[j] = _float_array(x, (width,), f"{field}[{j}]")
    return out


def _errors(v: Any, field: str) -> np.ndarray:
    """(25,) finite non-negative errors in cm; null (NaN once decoded) for a joint not fused."""
    if _nulls(v):
        return np.array(
            [np.nan if x is None else _float(x, f"{field}[{j}]", lo=0.0) for j, x in enumerate(v)]
        )
    e = _float_array(v, (JOINT_COUNT,), field)
    if (e < 0).any():
        j = int(np.flatnonzero(e < 0)[0])
        raise MessageError(f"{field}[{j}]", f"must be >= 0, got {e[j]}")
    return e


def _with_nulls(a: Any, decimals: int) -> Any:
    """Rounded for the wire; joints (rows, or elements of a 1-d array) that are entirely NaN
    become null. Anything else non-finite stays, for the validation to name."""
    r = _round(a, decimals)
    gone = np.isnan(r) if r.ndim == 1 else np.isnan(r).all(axis=-1)
    if not gone.any():
        return r
    return [None if g else x for g, x in zip(gone.tolist(), r.tolist(), strict=True)]


@dataclass(frozen=True)
class FusedUserMsg(_Wire):
    """One fused user on ``{p}/fused/users/{user_id}`` (latched), and each entry of a
    :class:`FusedFrameMsg`'s ``users``.

    user_id: the fuser's id of the user (>= 0; stable over time, kept through short
    occlusions); its key chunk is the decimal string. t_ns: the fused time (mesh ns; the
    frame's). seq: the fused frame's sequence number. positions: (25, 3) metres in the world
    (the main sensor's camera) frame; a joint no sensor could give is NaN (null on the wire).
    orientations: (25, 4) quaternions (w, x, y, z), unit or all zeros. errors_cm: (25,) the
    fused predicted error per joint (cm, >= 0; NaN / null where there is none).
    contributors: (25,) how many sensors contributed to each joint (0..64). sensors: the
    sensors that saw this user in this frame (distinct ids).
    """

    TYPE: ClassVar[str] = "fused_user"

    user_id: int
    t_ns: int
    seq: int
    positions: np.ndarray
    orientations: np.ndarray
    errors_cm: np.ndarray
    contributors: np.ndarray
    sensors: tuple[str, ...] = ()

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "user_id": self.user_id,
            "t_ns": self.t_ns,
            "seq": self.seq,
            **self._content(),
        }

    def _content(self) -> dict:
        """The per-user members (what a fused frame's ``users`` entries hold besides the id)."""
        return {
            "positions": _with_nulls(self.positions, POSITION_DECIMALS),
            "orientations": _round(self.orientations, QUAT_DECIMALS),
            "errors_cm": _with_nulls(self.errors_cm, ERROR_DECIMALS),
            "contributors": np.asarray(self.contributors),
            "sensors": list(self.sensors),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        return cls._from_content(
            d, "", _int(_req(d, "t_ns"), "t_ns"), _int(_req(d, "seq"), "seq", lo=0)
        )

    @classmethod
    def _from_content(cls, d: dict, at: str, t_ns: int, seq: int) -> Self:
        """``at``: the field path when nested in a frame (``users[1]``); t_ns, seq: the frame's."""
        f = f"{at}." if at else ""
        return cls(
            user_id=_int(_req(d, "user_id", at), f"{f}user_id", lo=0),
            t_ns=t_ns,
            seq=seq,
            positions=_joints_or_null(_req(d, "positions", at), 3, f"{f}positions"),
            orientations=_orientations(_req(d, "orientations", at), f"{f}orientations"),
            errors_cm=_errors(_req(d, "errors_cm", at), f"{f}errors_cm"),
            contributors=_contributors(_req(d, "contributors", at), f"{f}contributors"),
            sensors=_sensor_ids(_req(d, "sensors", at), f"{f}sensors"),
        )


@dataclass(frozen=True)
class FusedFrameMsg(_Wire):
    """The fuser's output at one tick, on ``{p}/fused/frame`` (every tick, also without users).

    t_ns: the fused time (mesh ns): the tick's mesh time minus ``delay_ns``. seq: increments
    per fused frame (>= 0). t_published_ns: the mesh time of publication. delay_ns: the
    fuser's delay (>= 0). rate_hz: its output rate (> 0). data_model: one of
    :data:`FUSION_DATA_MODELS`; approach: one of :data:`FUSION_APPROACHES`. registered: at
    least two sensors are placed in the world (False: the single-user mode of an unregistered
    mesh).
    sensors: the sensors that contributed to this frame (distinct). users: at most
    :data:`MAX_USERS` :class:`FusedUserMsg` with distinct ids; on the wire without their
    ``type``, ``v``, ``t_ns`` and ``seq`` (the frame's), decoded with the frame's.
    """

    TYPE: ClassVar[str] = "fused_frame"

    t_ns: int
    seq: int
    t_published_ns: int
    delay_ns: int
    rate_hz: float
    data_model: str
    approach: str
    registered: bool
    sensors: tuple[str, ...] = ()
    users: tuple[FusedUserMsg, ...] = ()

    def _to_wire(self) -> dict:
        users = []
        for i, u in enumerate(self.users):
            if not isinstance(u, FusedUserMsg):
                raise TypeError(f"users[{i}]: expected a FusedUserMsg, got {_brief(u)}")
            for name in ("t_ns", "seq"):
                if getattr(u, name) != getattr(self, name):
                    raise MessageError(
                        f"users[{i}].{name}",
                        f"must be the frame's {name} {getattr(self, name)!r}, "
                        f"got {_brief(getattr(u, name))}",
                    )
            users.append({"user_id": u.user_id, **u._content()})
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "t_ns": self.t_ns,
            "seq": self.seq,
            "t_published_ns": self.t_published_ns,
            "delay_ns": self.delay_ns,
            "rate_hz": self.rate_hz,
            "data_model": self.data_model,
            "approach": self.approach,
            "registered": self.registered,
            "sensors": list(self.sensors),
            "users": users,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        t_ns = _int(_req(d, "t_ns"), "t_ns")
        seq = _int(_req(d, "seq"), "seq", lo=0)
        rate = _float(_req(d, "rate_hz"), "rate_hz")
        if rate <= 0:
            raise MessageError("rate_hz", f"must be > 0, got {rate}")
        raw = _list(_req(d, "users"), "users", MAX_USERS, "users")
        users = []
        seen: dict[int, int] = {}
        for i, u in enumerate(raw):
            w = f"users[{i}]"
            user = FusedUserMsg._from_content(_obj(u, w), w, t_ns, seq)
            if user.user_id in seen:
                raise MessageError(
                    f"{w}.user_id",
                    f"duplicate user id {user.user_id} (also users[{seen[user.user_id]}])",
                )
            seen[user.user_id] = i
            users.append(user)
        return cls(
            t_ns=t_ns,
            seq=seq,
            t_published_ns=_int(_req(d, "t_published_ns"), "t_published_ns"),
            delay_ns=_int(_req(d, "delay_ns"), "delay_ns", lo=0),
            rate_hz=rate,
            data_model=_choice(_req(d, "data_model"), "data_model", FUSION_DATA_MODELS),
            approach=_choice(_req(d, "approach"), "approach", FUSION_APPROACHES),
            registered=_bool(_req(d, "registered"), "registered"),
            sensors=_sensor_ids(_req(d, "sensors"), "sensors"),
            users=tuple(users),
        )


def _config_value(v: Any, field: str, nested: bool) -> Any:
    """One value of a fuser config: a scalar, a short array of numbers, or (not nested) an
    object of those."""
    if v is None or type(v) is bool:
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if type(v) in _NUMBER_TYPES or isinstance(v, np.integer | np.floating):
        if isinstance(v, np.integer) or type(v) is int:
            return _int(v, field)
        return _float(v, field)
    if type(v) is str:
        return _text(v, field)
    if isinstance(v, list | tuple | np.ndarray):
        items = list(v)
        if len(items) > MAX_CONFIG_ARRAY:
            raise MessageError(field, f"at most {MAX_CONFIG_ARRAY} numbers, got {len(items)}")
        return [_float(x, f"{field}[{i}]") for i, x in enumerate(items)]
    if isinstance(v, Mapping) and not nested:
        return _config_map(v, field, nested=True)
    what = "a number, string, boolean, null or array of numbers" + (
        "" if nested else ", or an object of those"
    )
    raise MessageError(field, f"expected {what}; got {_brief(v)}")


def _config_map(v: Any, field: str, nested: bool = False) -> dict:
    if not isinstance(v, Mapping):
        raise MessageError(field, f"expected an object, got {_brief(v)}")
    if len(v) > MAX_CONFIG_ENTRIES:
        raise MessageError(field, f"at most {MAX_CONFIG_ENTRIES} entries, got {len(v)}")
    out = {}
    for name, x in v.items():
        if type(name) is not str or _CONFIG_NAME_RE.fullmatch(name) is None:
            raise MessageError(
                field, f"invalid name {_brief(name)}; a name is lower case [a-z][a-z0-9_]*"
            )
        out[name] = _config_value(x, f"{field}.{name}", nested)
    return out


@dataclass(frozen=True)
class FuserConfigMsg(_Wire):
    """The fuser's run-time settings on ``{p}/config/fuser``.

    Put (or sent as a query's payload) it changes the running fuser's settings: ``settings``
    is then a partial dict of ``fusionkit.fusion.fuser.FuserSettings`` fields (``{"rate_hz":
    60, "filters": {"kalman_output": false}}``), checked by the core (a bad name or value is
    refused, the old settings kept). Answered by the fuser, it holds every setting
    (``FuserSettings.to_dict()``). The wire checks only the shape: names, and values that are
    numbers, strings, booleans, null, arrays of at most 16 numbers, or one level of nested
    objects of those.
    """

    TYPE: ClassVar[str] = "fuser_config"

    settings: Mapping[str, Any]

    def _to_wire(self) -> dict:
        if not isinstance(self.settings, Mapping):
            raise TypeError(f"settings: expected a mapping, got {_brief(self.settings)}")
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "settings": _config_map(self.settings, "settings"),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        return cls(_config_map(_req(d, "settings"), "settings"))


Message = (
    BodyFrameMsg
    | SensorInfoMsg
    | TruthFrameMsg
    | ClockReplyMsg
    | ServiceStatsMsg
    | RatedFrameMsg
    | ModelInfoMsg
    | ModelStatusMsg
    | ModelSwapMsg
    | RegistrationMsg
    | RegistrationStateMsg
    | RegistrationCommandMsg
    | FusedUserMsg
    | FusedFrameMsg
    | FuserConfigMsg
)

#: Wire ``"type"`` -> message class.
MESSAGE_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {
        cls.TYPE: cls
        for cls in (
            BodyFrameMsg,
            SensorInfoMsg,
            TruthFrameMsg,
            ClockReplyMsg,
            ServiceStatsMsg,
            RatedFrameMsg,
            ModelInfoMsg,
            ModelStatusMsg,
            ModelSwapMsg,
            RegistrationMsg,
            RegistrationStateMsg,
            RegistrationCommandMsg,
            FusedUserMsg,
            FusedFrameMsg,
            FuserConfigMsg,
        )
    }
)


def _class_of(d: dict) -> type[Message]:
    t = _type_of(d)
    try:
        return MESSAGE_TYPES[t]
    except KeyError:
        known = ", ".join(sorted(MESSAGE_TYPES))
        raise MessageError("type", f"unknown message type {_brief(t)}; known: {known}") from None


def decode_message(payload: bytes | bytearray | memoryview) -> Message:
    """Decode any message, dispatching on its ``"type"``; MessageError naming the bad field."""
    d = _load(payload)
    return _class_of(d)._from_wire(d)


def message_to_jsonable(payload: bytes | bytearray | memoryview, *, summarise: bool = True) -> dict:
    """The payload's JSON object after full validation (what ``fusionkit sub`` prints).

    summarise: pass it through the message's :meth:`summarise` (large arrays replaced by a
    summary); False returns the object as received.
    """
    d = _load(payload)
    cls = _class_of(d)
    cls._from_wire(d)
    return cls.summarise(d) if summarise else d
