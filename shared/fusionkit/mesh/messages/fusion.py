"""The fuser's messages: fused users, the fused frame of each tick, the run-time settings.

Wire format (times are int nanoseconds of MESH time, positions metres)::

    fused_user   {"type":"fused_user","v":1,"user_id":int>=0,"t_ns":int,"seq":int>=0,
                  "positions":[[x,y,z]|null]*25,"orientations":[[w,x,y,z]]*25,
                  "errors_cm":[float>=0|null]*25,"contributors":[0..64]*25,"sensors":[id]*<=64}
                 (null: a joint that could not be fused, e.g. no sensor tracked it)
    fused_frame  {"type":"fused_frame","v":1,"t_ns":int,"seq":int>=0,"t_published_ns":int,
                  "delay_ns":int>=0,"rate_hz":float>0,"data_model":"joint"|"bone",
                  "approach":"best"|"weighted"|"outlier","registered":bool,"sensors":[id]*<=64,
                  "users":[fused_user]*<=64,"epoch_ns":int>=0}
                 (users without their type, v, t_ns and seq; epoch_ns optional, 0 when absent)
    fuser_config {"type":"fuser_config","v":1,"settings":{name: value | {name: value}}}


Positions are rounded on encode to 4 decimals (0.1 mm), quaternions to 5, errors to 2 (0.01 cm).
A fused frame holds at most :data:`MAX_USERS` users with distinct ``user_id``s and at most
:data:`~fusionkit.mesh.messages.wire.MAX_SENSORS` distinct sensors; a fuser config's settings
are at most :data:`MAX_CONFIG_ENTRIES` names (``[a-z][a-z0-9_]*``) of numbers, strings,
booleans, null, short arrays of numbers, or one level of nested objects of those
(``filters``); what the values mean is the fusion core's to check (``FuserSettings.updated``).
The data models and approaches are the core's (:mod:`fusionkit.fusion.settings`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from fusionkit.formats.recording import POSITION_DECIMALS, QUAT_DECIMALS
from fusionkit.fusion.settings import APPROACHES, DATA_MODELS
from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.wire import ERROR_DECIMALS, MAX_SENSORS, SCHEMA_VERSION, MessageError
from fusionkit.pipeline.schedule import delay_ns
from fusionkit.skeleton import JOINT_COUNT

if TYPE_CHECKING:  # the core's types, for the converter's signature only
    from fusionkit.fusion.fuser import FusedFrame, FuserSettings

#: The fuser's data models and fusion approaches: the fusion core's (FuserSettings).
FUSION_DATA_MODELS = DATA_MODELS
FUSION_APPROACHES = APPROACHES
#: At most this many users in a fused frame.
MAX_USERS = 64
#: At most this many names in a fuser config (and in each nested object of it).
MAX_CONFIG_ENTRIES = 64
#: At most this many numbers in an array value of a fuser config.
MAX_CONFIG_ARRAY = 16
_CONFIG_NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,63}")


def _contributors(v: Any, field: str) -> np.ndarray:
    """(25,) int64 counts of contributing sensors, each 0..MAX_SENSORS."""
    if isinstance(v, np.ndarray):  # encoding: the core's array
        ok = v.shape == (JOINT_COUNT,) and v.dtype.kind in "iu"
        if ok and ((v >= 0) & (v <= MAX_SENSORS)).all():
            return v.astype(np.int64, copy=False)
        v = v.tolist()
    if type(v) is not list:
        raise MessageError(field, f"expected an array of {JOINT_COUNT} counts, got {wire.brief(v)}")
    if len(v) != JOINT_COUNT:
        raise MessageError(field, f"expected {JOINT_COUNT} counts, got {len(v)}")
    # fast path, whole-list checks (the exporter decodes every frame); a failure walks the list
    # to name the bad element (type(True) is bool, so a boolean count takes the walk)
    if set(map(type, v)) == {int} and min(v) >= 0 and max(v) <= MAX_SENSORS:
        return np.array(v, dtype=np.int64)
    return np.array(
        [wire.integer(c, f"{field}[{j}]", lo=0, hi=MAX_SENSORS) for j, c in enumerate(v)],
        dtype=np.int64,
    )


def _nulls(v: Any) -> bool:
    """A JSON list of JOINT_COUNT items with at least one null (a joint not fused)."""
    # ``None in v`` compares by identity first: no element's __eq__ decides it
    return type(v) is list and len(v) == JOINT_COUNT and None in v


def _joints_or_null(v: Any, width: int, field: str) -> np.ndarray:
    """(25, width) finite numbers; a joint may be null (no sensor saw it): NaN once decoded."""
    if not _nulls(v):
        return wire.float_array(v, (JOINT_COUNT, width), field)
    out = np.full((JOINT_COUNT, width), np.nan)
    for j, x in enumerate(v):
        if x is not None:
            out[j] = wire.float_array(x, (width,), f"{field}[{j}]")
    return out


def _errors(v: Any, field: str) -> np.ndarray:
    """(25,) finite non-negative errors in cm; null (NaN once decoded) for a joint not fused."""
    if _nulls(v):
        return np.array(
            [
                np.nan if x is None else wire.number(x, f"{field}[{j}]", lo=0.0)
                for j, x in enumerate(v)
            ]
        )
    e = wire.float_array(v, (JOINT_COUNT,), field)
    if (e < 0).any():
        j = int(np.flatnonzero(e < 0)[0])
        raise MessageError(f"{field}[{j}]", f"must be >= 0, got {e[j]}")
    return e


def _with_nulls(a: Any, decimals: int) -> Any:
    """Rounded for the wire; joints (rows, or elements of a 1-d array) that are entirely NaN
    become null. Anything else non-finite stays, for the validation to name."""
    r = wire.rounded(a, decimals)
    gone = np.isnan(r) if r.ndim == 1 else np.isnan(r).all(axis=-1)
    if not gone.any():
        return r
    return [None if g else x for g, x in zip(gone.tolist(), r.tolist(), strict=True)]


@dataclass(frozen=True)
class FusedUserMsg(wire.Wire):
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
            "orientations": wire.rounded(self.orientations, QUAT_DECIMALS),
            "errors_cm": _with_nulls(self.errors_cm, ERROR_DECIMALS),
            "contributors": np.asarray(self.contributors),
            "sensors": list(self.sensors),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        return cls._from_content(
            d,
            "",
            wire.integer(wire.req(d, "t_ns"), "t_ns"),
            wire.integer(wire.req(d, "seq"), "seq", lo=0),
        )

    @classmethod
    def _from_content(
        cls,
        d: dict,
        at: str,
        t_ns: int,
        seq: int,
        arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> Self:
        """``at``: the field path when nested in a frame (``users[1]``); t_ns, seq: the frame's.
        arrays: (positions, orientations, errors_cm) already validated (see
        :func:`_arrays_at_once`), or None to validate this user's own."""
        f = f"{at}." if at else ""
        user_id = wire.integer(wire.req(d, "user_id", at), f"{f}user_id", lo=0)
        if arrays is None:
            arrays = (
                _joints_or_null(wire.req(d, "positions", at), 3, f"{f}positions"),
                wire.orientations(wire.req(d, "orientations", at), f"{f}orientations"),
                _errors(wire.req(d, "errors_cm", at), f"{f}errors_cm"),
            )
        positions, orientations, errors_cm = arrays
        return cls(
            user_id=user_id,
            t_ns=t_ns,
            seq=seq,
            positions=positions,
            orientations=orientations,
            errors_cm=errors_cm,
            contributors=_contributors(wire.req(d, "contributors", at), f"{f}contributors"),
            sensors=wire.sensor_ids(wire.req(d, "sensors", at), f"{f}sensors"),
        )


@dataclass(frozen=True)
class FusedFrameMsg(wire.Wire):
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
    epoch_ns: the mesh time at which this fuser run began (>= 0; 0: not said, a sender of
    before epochs). ``seq`` counts the ticks of one epoch, the skipped ones too (a gap in
    ``seq`` is a tick the fuser missed); a new epoch is a restarted fuser, whose ``seq``
    starts again, while its user ids never repeat the earlier run's.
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
    epoch_ns: int = 0

    def _to_wire(self) -> dict:
        users = []
        for i, u in enumerate(self.users):
            if not isinstance(u, FusedUserMsg):
                raise TypeError(f"users[{i}]: expected a FusedUserMsg, got {wire.brief(u)}")
            for name in ("t_ns", "seq"):
                if getattr(u, name) != getattr(self, name):
                    raise MessageError(
                        f"users[{i}].{name}",
                        f"must be the frame's {name} {getattr(self, name)!r}, "
                        f"got {wire.brief(getattr(u, name))}",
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
            "epoch_ns": wire.integer(self.epoch_ns, "epoch_ns", lo=0),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        t_ns = wire.integer(wire.req(d, "t_ns"), "t_ns")
        seq = wire.integer(wire.req(d, "seq"), "seq", lo=0)
        rate = wire.number(wire.req(d, "rate_hz"), "rate_hz")
        if rate <= 0:
            raise MessageError("rate_hz", f"must be > 0, got {rate}")
        raw = wire.array(wire.req(d, "users"), "users", MAX_USERS, "users")
        users = decode_users(raw, t_ns, seq)
        return cls(
            t_ns=t_ns,
            seq=seq,
            t_published_ns=wire.integer(wire.req(d, "t_published_ns"), "t_published_ns"),
            delay_ns=wire.integer(wire.req(d, "delay_ns"), "delay_ns", lo=0),
            rate_hz=rate,
            data_model=wire.choice(wire.req(d, "data_model"), "data_model", FUSION_DATA_MODELS),
            approach=wire.choice(wire.req(d, "approach"), "approach", FUSION_APPROACHES),
            registered=wire.boolean(wire.req(d, "registered"), "registered"),
            sensors=wire.sensor_ids(wire.req(d, "sensors"), "sensors"),
            users=tuple(users),
            epoch_ns=wire.integer(d.get("epoch_ns", 0), "epoch_ns", lo=0),
        )


def decode_users(raw: list, t_ns: int, seq: int) -> list[FusedUserMsg]:
    """A fused frame's ``users`` (the parsed JSON array), each with distinct ids; MessageError
    naming the first bad field. The arrays are checked for all users at once when they can be
    (:func:`_arrays_at_once`), else user by user."""
    arrays = _arrays_at_once(raw)
    users: list[FusedUserMsg] = []
    seen: dict[int, int] = {}
    for i, u in enumerate(raw):
        w = f"users[{i}]"
        mine = None if arrays is None else (arrays[0][i], arrays[1][i], arrays[2][i])
        user = FusedUserMsg._from_content(wire.obj(u, w), w, t_ns, seq, mine)
        wire.distinct(seen, user.user_id, i, f"{w}.user_id", "user id", "users")
        users.append(user)
    return users


def _arrays_at_once(raw: list) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Every user's (positions (U, 25, 3), orientations (U, 25, 4), errors_cm (U, 25)), each
    kind checked once for all users (one ``float_array`` per kind instead of one per user: the
    exporter and every consumer decode each frame), when every joint is fused (no null) and
    every value valid. None otherwise (a null joint, a missing field, a bad value): each user
    then checks its own, which decodes it or names what is wrong, exactly as before."""
    if not raw:
        return None  # no users: nothing to check
    try:
        if not all(type(u) is dict for u in raw):
            return None
        P, Q, E = ([u[k] for u in raw] for k in ("positions", "orientations", "errors_cm"))
    except KeyError:
        return None
    if any(_nulls(v) for v in P) or any(_nulls(v) for v in E):
        return None
    n = (len(raw), JOINT_COUNT)
    try:
        positions = wire.float_array(P, (*n, 3), "users")
        orientations = wire.float_array(Q, (*n, 4), "users")
        errors = wire.float_array(E, n, "users")
    except MessageError:
        return None
    if not wire.unit_or_zero(orientations) or (errors < 0).any():
        return None
    return positions, orientations, errors


def fused_messages(
    frame: FusedFrame,
    settings: FuserSettings,
    t_published_ns: int,
    epoch_ns: int = 0,
    delay: int | None = None,
) -> tuple[FusedFrameMsg, tuple[FusedUserMsg, ...]]:
    """The Fuser core's fused frame as the wire's frame and per-user messages (the one
    converter: the fuser service publishes them, ``fusionkit export`` writes them).
    t_published_ns: the mesh time of publication; epoch_ns: when the fuser's run began;
    delay: the delay (ns) the frame was fused with (None: the settings' ``delay_s``; the
    fuser service's adapts, fusionkit.pipeline.schedule.AdaptiveDelay)."""
    users = tuple(
        FusedUserMsg(
            user_id=int(u.user_id),
            t_ns=int(frame.t_ns),
            seq=int(frame.seq),
            positions=u.positions,
            orientations=u.orientations,
            errors_cm=u.errors_cm,
            contributors=np.asarray(u.contributors),
            sensors=tuple(u.sensors),
        )
        for u in frame.users
    )
    msg = FusedFrameMsg(
        t_ns=int(frame.t_ns),
        seq=int(frame.seq),
        t_published_ns=int(t_published_ns),
        delay_ns=delay_ns(settings.delay_s) if delay is None else int(delay),
        rate_hz=float(settings.rate_hz),
        data_model=settings.data_model,
        approach=settings.approach,
        registered=bool(frame.registered),
        sensors=tuple(frame.sensors),
        users=users,
        epoch_ns=int(epoch_ns),
    )
    return msg, users


def _config_value(v: Any, field: str, nested: bool) -> Any:
    """One value of a fuser config: a scalar, a short array of numbers, or (not nested) an
    object of those."""
    if v is None or type(v) is bool:
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if type(v) in wire.NUMBER_TYPES or isinstance(v, np.integer | np.floating):
        if isinstance(v, np.integer) or type(v) is int:
            return wire.integer(v, field)
        return wire.number(v, field)
    if type(v) is str:
        return wire.text(v, field)
    if isinstance(v, list | tuple | np.ndarray):
        items = list(v)
        if len(items) > MAX_CONFIG_ARRAY:
            raise MessageError(field, f"at most {MAX_CONFIG_ARRAY} numbers, got {len(items)}")
        return [wire.number(x, f"{field}[{i}]") for i, x in enumerate(items)]
    if isinstance(v, Mapping) and not nested:
        return _config_map(v, field, nested=True)
    what = "a number, string, boolean, null or array of numbers" + (
        "" if nested else ", or an object of those"
    )
    raise MessageError(field, f"expected {what}; got {wire.brief(v)}")


def _config_map(v: Any, field: str, nested: bool = False) -> dict:
    if not isinstance(v, Mapping):
        raise MessageError(field, f"expected an object, got {wire.brief(v)}")
    if len(v) > MAX_CONFIG_ENTRIES:
        raise MessageError(field, f"at most {MAX_CONFIG_ENTRIES} entries, got {len(v)}")
    out = {}
    for name, x in v.items():
        if type(name) is not str or _CONFIG_NAME_RE.fullmatch(name) is None:
            raise MessageError(
                field, f"invalid name {wire.brief(name)}; a name is lower case [a-z][a-z0-9_]*"
            )
        out[name] = _config_value(x, f"{field}.{name}", nested)
    return out


@dataclass(frozen=True)
class FuserConfigMsg(wire.Wire):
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
            raise TypeError(f"settings: expected a mapping, got {wire.brief(self.settings)}")
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "settings": _config_map(self.settings, "settings"),
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        return cls(_config_map(wire.req(d, "settings"), "settings"))
