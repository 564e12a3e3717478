"""The wire and validation core of the mesh's messages: payload framing, the field checks every
message's decoder (and encoder) applies, and the :class:`Wire` base a message derives from.

Payload framing: one JSON object (orjson) of at most :data:`MAX_PAYLOAD_BYTES`, checked before
parsing, with ``"type"`` (which message) and ``"v"`` (the schema version, an integer, not newer
than :data:`SCHEMA_VERSION` and not older than 1). Field checks: integers are JSON integers
(never booleans or floats) and fit in a signed 64-bit int unless a range says otherwise; numbers
are finite; arrays have exact shapes; ids follow :data:`fusionkit.mesh.keys.ID_RE`; free text is
at most :data:`MAX_TEXT_LENGTH` characters; orientations are unit quaternions within
:data:`UNIT_QUATERNION_TOLERANCE` or all zeros. Every failure is a :class:`MessageError` naming
the dotted path of the first bad value.

The field checks are the domain modules' vocabulary, called as ``wire.integer(value, field)``:
each returns the checked value (numpy scalars and arrays become Python values or float64
arrays) or raises a MessageError naming ``field``. Code outside :mod:`fusionkit.mesh.messages`
uses the messages, not these.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from itertools import chain
from typing import Any, ClassVar, NoReturn, Self

import numpy as np
import orjson

from fusionkit.mesh.keys import ID_RE, ID_RULE
from fusionkit.skeleton import JOINT_COUNT

#: The schema version this module writes; it reads this version and older ones (only 1 exists).
SCHEMA_VERSION = 1
#: Payloads above this size are refused before parsing (a frame of 6 bodies is ~10 kB).
MAX_PAYLOAD_BYTES = 1 << 20
#: Free text (a serial, a source, a note, a model's name) is at most this many characters.
MAX_TEXT_LENGTH = 256
#: Predicted errors are rounded to 0.01 cm on the wire.
ERROR_DECIMALS = 2
#: Allowed deviation of a quaternion's norm from 1 (all-zero quaternions are also allowed).
UNIT_QUATERNION_TOLERANCE = 1e-2
#: At most this many sensors in a registration state, ids in a registration's path, and
#: sensors in a fused frame or user.
MAX_SENSORS = 64

_UNIT_NORM2_LO = (1.0 - UNIT_QUATERNION_TOLERANCE) ** 2
_UNIT_NORM2_HI = (1.0 + UNIT_QUATERNION_TOLERANCE) ** 2
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1
#: The largest unsigned 64-bit integer (the Kinect SDK's tracking ids go up to it).
U64_MAX = 2**64 - 1
#: orjson's options for every payload: numpy arrays are written as JSON arrays.
DUMPS_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
#: The Python types of a JSON number once parsed (bool is not one of them).
NUMBER_TYPES = frozenset({int, float})
_ORIENTATIONS_SHAPE = (JOINT_COUNT, 4)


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


def brief(v: Any) -> str:
    """A short repr of ``v`` for an error message (at most 40 characters)."""
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def req(d: dict, key: str, where: str = "") -> Any:
    """``d[key]``; missing: a MessageError at ``where.key`` (``key`` at the top level)."""
    try:
        return d[key]
    except KeyError:
        raise MessageError(f"{where}.{key}" if where else key, "missing") from None


def obj(v: Any, field: str) -> dict:
    """A JSON object."""
    if type(v) is not dict:
        raise MessageError(field, f"expected an object, got {brief(v)}")
    return v


def integer(v: Any, field: str, lo: int = _I64_MIN, hi: int = _I64_MAX) -> int:
    """An integer in ``lo..hi`` (a signed 64-bit int by default); never a bool or a float."""
    if type(v) is not int:  # bool is a subclass of int, not an int here
        if not isinstance(v, np.integer):
            raise MessageError(field, f"expected an integer, got {brief(v)}")
        v = int(v)
    if v < lo:
        raise MessageError(field, f"must be >= {lo}, got {v}")
    if v > hi:
        raise MessageError(field, f"must be <= {hi}, got {v}")
    return v


def opt_integer(v: Any, field: str) -> int | None:
    """None or a signed 64-bit integer."""
    return None if v is None else integer(v, field)


def number(v: Any, field: str, lo: float | None = None) -> float:
    """A finite number (an integer or a float, never a bool), >= ``lo`` when given."""
    if type(v) not in NUMBER_TYPES and not isinstance(v, np.integer | np.floating):
        raise MessageError(field, f"expected a number, got {brief(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise MessageError(field, f"not a finite number ({v!r})")
    if lo is not None and v < lo:
        raise MessageError(field, f"must be >= {lo}, got {v}")
    return v


def ident(v: Any, field: str) -> str:
    """An id following :data:`fusionkit.mesh.keys.ID_RE`."""
    if type(v) is not str or ID_RE.fullmatch(v) is None:
        raise MessageError(field, f"invalid id {brief(v)}; an id is {ID_RULE}")
    return v


def text(v: Any, field: str) -> str:
    """A string of at most :data:`MAX_TEXT_LENGTH` characters."""
    if type(v) is not str:
        raise MessageError(field, f"expected a string, got {brief(v)}")
    if len(v) > MAX_TEXT_LENGTH:
        raise MessageError(field, f"at most {MAX_TEXT_LENGTH} characters, got {len(v)}")
    return v


def boolean(v: Any, field: str) -> bool:
    """true or false."""
    if type(v) is not bool:
        if not isinstance(v, np.bool_):
            raise MessageError(field, f"expected true/false, got {brief(v)}")
        v = bool(v)
    return v


def choice(v: Any, field: str, choices: tuple[str, ...]) -> str:
    """One of the strings ``choices``."""
    if type(v) is not str or v not in choices:
        raise MessageError(field, f"expected one of {', '.join(choices)}; got {brief(v)}")
    return v


def array(v: Any, field: str, max_len: int, what: str) -> list:
    """A JSON array of at most ``max_len`` items (``what``: the items, for the message)."""
    if type(v) is not list:
        raise MessageError(field, f"expected an array of {what}, got {brief(v)}")
    if len(v) > max_len:
        raise MessageError(field, f"at most {max_len} {what}, got {len(v)}")
    return v


def float_array(v: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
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
    """Every element of the ``ndim``-deep nested lists ``v`` is a JSON number."""
    flat: Iterable[Any] = v
    for _ in range(ndim - 1):
        flat = chain.from_iterable(flat)
    return set(map(type, flat)) <= NUMBER_TYPES


def _raise_first_bad(v: Any, shape: tuple[int, ...], field: str) -> NoReturn:
    err = _first_bad(v, shape, field) or MessageError(field, f"expected shape {shape}")
    raise err


def _first_bad(v: Any, shape: tuple[int, ...], field: str) -> MessageError | None:
    if type(v) is not list:
        return MessageError(field, f"expected an array of shape {shape}, got {brief(v)}")
    if len(v) != shape[0]:
        return MessageError(field, f"expected {shape[0]} elements, got {len(v)}")
    for k, x in enumerate(v):
        where = f"{field}[{k}]"
        if len(shape) > 1:
            err = _first_bad(x, shape[1:], where)
            if err is not None:
                return err
        elif type(x) not in NUMBER_TYPES:
            return MessageError(where, f"expected a number, got {brief(x)}")
        elif not math.isfinite(x):
            return MessageError(where, f"not a finite number ({x!r})")
    return None


def orientations(v: Any, field: str) -> np.ndarray:
    """(25, 4) quaternions (w, x, y, z), each unit-norm within the tolerance or all zeros."""
    q = float_array(v, _ORIENTATIONS_SHAPE, field)
    found = _bad_quaternions(q)
    if found is not None:
        norm, bad = found
        j = int(np.argmax(bad))
        raise MessageError(
            f"{field}[{j}]",
            f"not a unit quaternion (norm {norm[j]:.6g}); expected norm 1 ± "
            f"{UNIT_QUATERNION_TOLERANCE} or all zeros (no orientation)",
        )
    return q


def unit_or_zero(q: np.ndarray) -> bool:
    """Whether every quaternion of ``q`` (..., 4) passes :func:`orientations`' rule (unit-norm
    within the tolerance, or all zeros: no orientation)."""
    return _bad_quaternions(q) is None


def _bad_quaternions(q: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """None when every quaternion of ``q`` (..., 4) is unit-norm within the tolerance or all
    zeros; else (their norms, which ones are neither)."""
    norm2 = (q * q).sum(axis=-1)
    if norm2.min() >= _UNIT_NORM2_LO and norm2.max() <= _UNIT_NORM2_HI:
        return None  # fast path: every joint has an orientation
    norm = np.sqrt(norm2)
    bad = (np.abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE) & (norm != 0.0)
    return (norm, bad) if bad.any() else None


def quaternion(v: Any, field: str) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) within the orientations' tolerance; all zeros refused."""
    q = float_array(v, (4,), field)
    norm2 = float(q @ q)
    if not _UNIT_NORM2_LO <= norm2 <= _UNIT_NORM2_HI:
        raise MessageError(
            field,
            f"not a unit quaternion (norm {math.sqrt(norm2):.6g}); expected norm 1 ± "
            f"{UNIT_QUATERNION_TOLERANCE}",
        )
    return q


def rounded(a: np.ndarray, decimals: int) -> np.ndarray:
    """``a`` as float64 rounded to ``decimals`` for the wire (-0.0 written as 0.0)."""
    r = np.round(np.asarray(a, dtype=np.float64), decimals)
    r += 0.0  # -0.0 -> 0.0: the same value, one byte shorter
    return r


def nested(d: dict) -> dict:
    """A message's wire object embedded in another: without its own type and version."""
    return {k: v for k, v in d.items() if k not in ("type", "v")}


def distinct(seen: dict, key: Any, i: int, field: str, what: str, items: str) -> None:
    """Record ``key`` as that of item ``i`` of the array ``items``; a MessageError at ``field``
    when an earlier item had it (``seen``: key -> index, filled as the items are read)."""
    if key in seen:
        raise MessageError(field, f"duplicate {what} {key!r} (also {items}[{seen[key]}])")
    seen[key] = i


def sensor_ids(v: Any, field: str) -> tuple[str, ...]:
    """At most MAX_SENSORS distinct sensor ids."""
    raw = array(v, field, MAX_SENSORS, "sensor ids")
    seen: dict[str, int] = {}
    for i, s in enumerate(raw):
        ident(s, f"{field}[{i}]")
        distinct(seen, s, i, f"{field}[{i}]", "sensor id", field)
    return tuple(raw)


def envelope(kind: str) -> dict:
    """What every message's wire object starts with: its type and the schema version."""
    return {"type": kind, "v": SCHEMA_VERSION}


def sensor_frame_header(
    kind: str, sensor: str, seq: int, t_capture_ns: int, t_sent_ns: int | None
) -> dict:
    """The members every per-sensor frame starts with (bodies, markers): its type, version,
    sensor, seq, capture and send times."""
    return {
        **envelope(kind),
        "sensor": sensor,
        "seq": seq,
        "t_capture_ns": t_capture_ns,
        "t_sent_ns": t_sent_ns,
    }


def read_sensor_frame_header(d: dict) -> tuple[str, int, int, int | None]:
    """(sensor, seq >= 0, t_capture_ns, t_sent_ns or None) of a per-sensor frame."""
    return (
        ident(req(d, "sensor"), "sensor"),
        integer(req(d, "seq"), "seq", lo=0),
        integer(req(d, "t_capture_ns"), "t_capture_ns"),
        opt_integer(req(d, "t_sent_ns"), "t_sent_ns"),
    )


# --------------------------------------------------------------------------------------------
# Payload framing
# --------------------------------------------------------------------------------------------


def load_payload(payload: bytes | bytearray | memoryview) -> dict:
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


def type_of(d: dict) -> str:
    """Check ``v`` (first: a newer sender's new types should say "upgrade"), return ``type``."""
    v = req(d, "v")
    if type(v) is not int:
        raise MessageError("v", f"expected an integer schema version, got {brief(v)}")
    if v > SCHEMA_VERSION:
        raise MessageError(
            "v",
            f"schema version {v} is newer than this reader ({SCHEMA_VERSION}); upgrade fusionkit",
        )
    if v < 1:
        raise MessageError(
            "v", f"unsupported schema version {v}; this reader reads 1..{SCHEMA_VERSION}"
        )
    t = req(d, "type")
    if type(t) is not str:
        raise MessageError("type", f"expected a string, got {brief(t)}")
    return t


def _dumps(d: dict) -> bytes:
    out = orjson.dumps(d, option=DUMPS_OPTIONS)
    if len(out) > MAX_PAYLOAD_BYTES:
        raise MessageError("payload", f"{len(out)} bytes, over the limit of {MAX_PAYLOAD_BYTES}")
    return out


class Wire:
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
        d = load_payload(payload)
        t = type_of(d)
        if t != cls.TYPE:
            raise MessageError("type", f"expected {cls.TYPE!r}, got {brief(t)}")
        return cls._from_wire(d)

    @classmethod
    def summarise(cls, d: dict) -> dict:
        """The validated wire object as a printable dict, large arrays summarised.

        No message has large arrays yet; an image message would override this to replace its
        pixels by e.g. ``{"shape": [424, 512], "dtype": "uint16", "bytes": 434176}``.
        """
        return d
