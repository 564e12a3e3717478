"""The versioned frame model of the exporter's ``/api/v1`` (REST and the WebSocket stream).

One fused frame as JSON (what the browser viewer and game-engine clients read)::

    {"v": 1, "t_ns": int, "seq": int, "rate_hz": float, "delay_ns": int, "registered": bool,
     "approach": str, "data_model": str, "sensors": [id],
     "users": [{"user_id": int, "sensors": [id],
                "joints": {"<JointName>": {"position": [x, y, z] | null,
                                           "orientation": [w, x, y, z],
                                           "error_cm": float | null, "contributors": int}}}],
     "markers": [{"id": int, "position": [x, y, z], "error_cm": float}],
     "rigid_bodies": [{"name": str, "position": [x, y, z], "orientation": [w, x, y, z],
                       "error_cm": float, "confidence": float, "markers": [int]}]}

Positions are metres in the world frame (the main sensor's Kinect camera space: x left to right
as the camera sees it, y up, z away from the camera), quaternions (w, x, y, z); joint names
are the Kinect SDK 2.0 ``JointType`` names in ``JointType`` order. A joint the fuser could not
give has ``position`` and ``error_cm`` null: NaN never appears in the JSON. Markers and rigid
bodies come from the fuser's ``{p}/fused/markers`` and ``{p}/fused/rigid/{name}``
(:func:`fused_markers`, :func:`rigid_body`); a rigid body's ``markers`` are the fused marker ids
of its definition's markers in order, -1 for one not seen.

A :class:`FrameFilter` (from the stream's query ``users=1,3&joints=Head,HandLeft``) keeps a
subset of the users and joints. Pure conversions: no mesh, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusionkit.mesh.messages import FusedFrameMsg, FusedMarkersMsg, FusedUserMsg, RigidBodyMsg
from fusionkit.skeleton import JOINT_NAMES, JointType

__all__ = [
    "FRAME_VERSION",
    "FrameFilter",
    "Marker",
    "RigidBody",
    "frame_v1",
    "fused_markers",
    "marker_v1",
    "rigid_body",
    "rigid_body_v1",
    "user_v1",
]

FRAME_VERSION = 1
#: At most this many ids / names in one filter (a query is bounded like any other input).
MAX_FILTER_ITEMS = 64


@dataclass(frozen=True)
class Marker:
    """A fused marker: id, position (3,) metres in the world frame, predicted error in cm."""

    id: int
    position: tuple[float, float, float]
    error_cm: float


@dataclass(frozen=True)
class RigidBody:
    """A fused rigid body: its pose (position metres, orientation (w, x, y, z)) in the world
    frame, predicted error (cm), confidence 0..1 and the ids of the markers that define it."""

    name: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    error_cm: float
    confidence: float
    markers: tuple[int, ...] = ()


@dataclass(frozen=True)
class FrameFilter:
    """Which users (by ``user_id``) and joints (``JointType`` indices, ascending) to keep;
    None keeps all."""

    users: frozenset[int] | None = None
    joints: tuple[int, ...] | None = None

    @classmethod
    def parse(cls, query: Mapping[str, str]) -> FrameFilter:
        """From query options ``users=1,3`` and ``joints=Head,HandLeft`` (others refused).

        Raises ValueError naming the option and the bad value.
        """
        unknown = sorted(set(query) - {"users", "joints"})
        if unknown:
            raise ValueError(f"unknown query option(s) {', '.join(unknown)}; known: users, joints")
        users = joints = None
        if "users" in query:
            users = frozenset(_user_id(v) for v in _items("users", query["users"]))
        if "joints" in query:
            names = _items("joints", query["joints"])
            bad = [n for n in names if n not in JointType.__members__]
            if bad:
                raise ValueError(
                    f"joints: unknown joint name(s) {', '.join(map(repr, bad[:4]))}; "
                    f"known: {', '.join(JOINT_NAMES)}"
                )
            joints = tuple(sorted({int(JointType[n]) for n in names}))
        return cls(users=users, joints=joints)

    @property
    def key(self) -> tuple[Any, ...]:
        """Hashable identity (frames encoded once per filter)."""
        return (None if self.users is None else tuple(sorted(self.users)), self.joints)


def _items(option: str, text: str) -> list[str]:
    items = [s.strip() for s in text.split(",")]
    if not text or any(not s for s in items):
        raise ValueError(f"{option}: expected a comma-separated list, got {text[:40]!r}")
    if len(items) > MAX_FILTER_ITEMS:
        raise ValueError(f"{option}: at most {MAX_FILTER_ITEMS} items, got {len(items)}")
    return items


def _user_id(text: str) -> int:
    if not text.isdigit() or len(text) > 18:
        raise ValueError(f"users: a user id is a non-negative integer, got {text[:20]!r}")
    return int(text)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def user_v1(user: FusedUserMsg, joints: Sequence[int] | None = None) -> dict[str, Any]:
    """One fused user as the v1 JSON object (``joints``: JointType indices to keep, None: all)."""
    P = np.asarray(user.positions)
    E = np.asarray(user.errors_cm)
    # a joint not fused is NaN in the message: null here (one numpy test per array, not per joint)
    fused = np.isfinite(P).all(axis=1).tolist()
    rated = np.isfinite(E).tolist()
    pos, err = P.tolist(), E.tolist()
    quat = np.asarray(user.orientations).tolist()
    con = np.asarray(user.contributors).tolist()
    out = {}
    for j in range(len(JOINT_NAMES)) if joints is None else joints:
        out[JOINT_NAMES[j]] = {
            "position": pos[j] if fused[j] else None,
            "orientation": quat[j],
            "error_cm": err[j] if rated[j] else None,
            "contributors": con[j],
        }
    return {"user_id": user.user_id, "sensors": list(user.sensors), "joints": out}


def fused_markers(msg: FusedMarkersMsg) -> list[Marker]:
    """The fuser's markers of one tick (ids stable while tracked, world frame)."""
    ids, pos, err = msg.ids.tolist(), msg.positions.tolist(), msg.errors_cm.tolist()
    return [Marker(i, (p[0], p[1], p[2]), e) for i, p, e in zip(ids, pos, err, strict=True)]


def rigid_body(msg: RigidBodyMsg) -> RigidBody:
    """A rigid body's pose; ``markers`` are the fused marker ids of its definition's markers in
    order, -1 for one not seen in this frame."""
    p, q = msg.position.tolist(), msg.orientation.tolist()
    return RigidBody(
        name=msg.name,
        position=(p[0], p[1], p[2]),
        orientation=(q[0], q[1], q[2], q[3]),
        error_cm=float(msg.error_cm),
        confidence=float(msg.confidence),
        markers=tuple(int(i) for i in msg.marker_ids),
    )


def marker_v1(m: Marker) -> dict[str, Any]:
    return {"id": m.id, "position": list(m.position), "error_cm": _finite_or_none(m.error_cm)}


def rigid_body_v1(b: RigidBody) -> dict[str, Any]:
    return {
        "name": b.name,
        "position": list(b.position),
        "orientation": list(b.orientation),
        "error_cm": _finite_or_none(b.error_cm),
        "confidence": b.confidence,
        "markers": list(b.markers),
    }


def frame_v1(
    frame: FusedFrameMsg,
    select: FrameFilter | None = None,
    markers: Iterable[Marker] = (),
    rigid_bodies: Iterable[RigidBody] = (),
) -> dict[str, Any]:
    """A fused frame as the v1 JSON object (see the module doc); ``select`` keeps a subset."""
    select = select or FrameFilter()
    users = [
        user_v1(u, select.joints)
        for u in frame.users
        if select.users is None or u.user_id in select.users
    ]
    return {
        "v": FRAME_VERSION,
        "t_ns": frame.t_ns,
        "seq": frame.seq,
        "rate_hz": frame.rate_hz,
        "delay_ns": frame.delay_ns,
        "registered": frame.registered,
        "approach": frame.approach,
        "data_model": frame.data_model,
        "sensors": list(frame.sensors),
        "users": users,
        "markers": [marker_v1(m) for m in markers],
        "rigid_bodies": [rigid_body_v1(b) for b in rigid_bodies],
    }
