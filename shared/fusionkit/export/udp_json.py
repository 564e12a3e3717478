"""Fused people as UDP JSON in the layout OpenPTrack v2 sends its pose tracks.

OpenPTrack's ``ros2udp_converter`` sends each person's skeleton as one compact JSON document
per UDP datagram (default port :data:`OPT_PORT`, 21234), and every 0.25 s a heartbeat with the
ids alive; receivers written for it read both. We send the same documents::

    {"header": {"seq": int, "stamp": {"sec": int, "nsec": int}, "frame_id": "world"},
     "pose_tracks": [{"id": int, "height": float|null, "orientation": float|null,
                      "age": float, "joints": {"<NAME>": {"x": float, "y": float, "z": float,
                                                          "confidence": float|null}, ...}},
                     ...]}
    {"header": {"seq": int, "stamp": {...}, "frame_id": "heartbeat"},
     "alive_IDs": [int, ...], "max_ID": int}

* header: ``seq`` the fused frame's sequence number, ``stamp`` its fused time (mesh time, ns
  split into sec / nsec).
* axes: metres in the world frame (the main sensor's camera space) turned to OpenPTrack's
  z-up convention (ROS REP 103: x forward, y left, z up): ``(x, y, z)_opt = (z, x, y)_kinect``
  (a proper rotation). The origin stays at the main sensor (OpenPTrack puts it on the floor).
* joints: ``joint_set="opt"`` (default) the 15 names OpenPTrack's skeletons have
  (:data:`OPT_JOINTS`, mapped from the Kinect joints); ``"kinect"`` the 25 Kinect SDK 2.0
  JointType names. Positions rounded to 1 mm. ``confidence`` is ``5 / (5 + error_cm)`` of
  the fused predicted error (1 for no error, 0.5 at 5 cm), null where the fuser gave none.
* track: ``id`` the fused user id; ``height`` the head joint above the lowest foot or ankle
  joint (m); ``orientation`` the person's heading about z (radians, atan2 of the forward
  direction, which is up x (right hip - left hip)); ``age`` seconds since the id was first
  sent. OpenPTrack's pose recognition fields (``predicted_pose_name``, ``poses``, ...) are not
  sent: nothing here recognises poses.
* NaN is never sent: a joint the fuser could not place is left out of ``joints`` (as
  OpenPTrack leaves out its empty joints), a number that cannot be computed is null.

Packets. A datagram holds at most ``mtu`` bytes of payload (default :data:`DEFAULT_MTU`, 1472:
one Ethernet frame) and one person, in id order, as OpenPTrack sends them (its receivers read
``pose_tracks[0]`` of every datagram). A person too big for one datagram is split by joints
into parts, a datagram each, the track carrying two extra members ``"part"`` (1-based) and
``"parts"``. No packet is sent for a frame without people; the heartbeat says who is alive.
Pure: no socket here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson

from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.skeleton import JOINT_NAMES, JointType

__all__ = [
    "DEFAULT_MTU",
    "HEARTBEAT_INTERVAL_S",
    "JOINT_SETS",
    "MIN_MTU",
    "OPT_JOINTS",
    "OPT_PORT",
    "heartbeat_packet",
    "pose_packets",
    "pose_track",
    "to_opt_axes",
]

#: OpenPTrack's UDP port.
OPT_PORT = 21234
#: One Ethernet frame's UDP payload (1500 - 20 IP - 8 UDP).
DEFAULT_MTU = 1472
#: The smallest MTU accepted: a header and one joint of any track fit with room to spare.
MIN_MTU = 512
#: OpenPTrack's heartbeat interval.
HEARTBEAT_INTERVAL_S = 0.25
#: Metres are rounded to this many decimals (1 mm).
POSITION_DECIMALS = 3

J = JointType
#: OpenPTrack's skeleton joints, in its order, and the Kinect joint each is taken from
#: (OpenPTrack's NECK is the middle of the shoulders, its CHEST the middle of the trunk).
OPT_JOINTS: dict[str, int] = {
    "HEAD": J.Head,
    "NECK": J.SpineShoulder,
    "RIGHT_SHOULDER": J.ShoulderRight,
    "RIGHT_ELBOW": J.ElbowRight,
    "RIGHT_WRIST": J.WristRight,
    "LEFT_SHOULDER": J.ShoulderLeft,
    "LEFT_ELBOW": J.ElbowLeft,
    "LEFT_WRIST": J.WristLeft,
    "RIGHT_HIP": J.HipRight,
    "RIGHT_KNEE": J.KneeRight,
    "RIGHT_ANKLE": J.AnkleRight,
    "LEFT_HIP": J.HipLeft,
    "LEFT_KNEE": J.KneeLeft,
    "LEFT_ANKLE": J.AnkleLeft,
    "CHEST": J.SpineMid,
}
_KINECT_JOINTS = {name: i for i, name in enumerate(JOINT_NAMES)}
#: The joint sets by name.
JOINT_SETS: dict[str, Mapping[str, int]] = {"opt": OPT_JOINTS, "kinect": _KINECT_JOINTS}

#: Kinect camera space -> OpenPTrack (ROS) axes: rows pick (z, x, y).
_KINECT_TO_OPT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_FEET = [J.FootLeft, J.FootRight, J.AnkleLeft, J.AnkleRight]
#: The predicted error (cm) at which the confidence is one half.
_HALF_CONFIDENCE_CM = 5.0


def to_opt_axes(points: np.ndarray) -> np.ndarray:
    """(..., 3) Kinect camera space -> OpenPTrack's z-up axes: (z, x, y)."""
    return np.asarray(points, dtype=np.float64) @ _KINECT_TO_OPT.T


def _number(x: float, decimals: int) -> float | None:
    """A finite number rounded, or None (never NaN or infinity on the wire)."""
    return round(float(x), decimals) if math.isfinite(x) else None


def _heading(p: np.ndarray) -> float:
    """The heading about z (radians) of the forward direction up x (right hip - left hip);
    NaN when the hips are missing or vertical."""
    right = p[J.HipRight] - p[J.HipLeft]
    # forward = z x right (both frames right-handed: for a person facing the sensor it points
    # back at the sensor)
    fx, fy = -right[1], right[0]
    if not (math.isfinite(fx) and math.isfinite(fy)) or math.hypot(fx, fy) < 1e-6:
        return math.nan
    return math.atan2(fy, fx)


def _height(p: np.ndarray) -> float:
    """The head joint above the lowest foot / ankle joint (m), NaN when either is missing."""
    feet = p[_FEET, 2]
    feet = feet[np.isfinite(feet)]
    if not feet.size:
        return math.nan
    return float(p[J.Head, 2] - feet.min())


def pose_track(user: FusedUserMsg, age_s: float, joint_set: str = "opt") -> dict[str, Any]:
    """One fused user as an OpenPTrack pose track (see the module doc); NaN-free."""
    names = JOINT_SETS[joint_set]
    p = to_opt_axes(user.positions)
    joints: dict[str, dict[str, float | None]] = {}
    for name, j in names.items():
        x, y, z = p[j]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        e = float(user.errors_cm[j])
        confidence = _HALF_CONFIDENCE_CM / (_HALF_CONFIDENCE_CM + e) if e >= 0 else math.nan
        joints[name] = {
            "x": round(float(x), POSITION_DECIMALS),
            "y": round(float(y), POSITION_DECIMALS),
            "z": round(float(z), POSITION_DECIMALS),
            "confidence": _number(confidence, 3),
        }
    return {
        "id": user.user_id,
        "height": _number(_height(p), POSITION_DECIMALS),
        "orientation": _number(_heading(p), 4),
        "age": _number(age_s, 3) or 0.0,
        "joints": joints,
    }


def _header(frame: FusedFrameMsg, frame_id: str) -> dict[str, Any]:
    sec, nsec = divmod(frame.t_ns, 1_000_000_000)
    return {"seq": frame.seq, "stamp": {"sec": sec, "nsec": nsec}, "frame_id": frame_id}


def heartbeat_packet(frame: FusedFrameMsg, max_id: int) -> bytes:
    """OpenPTrack's heartbeat: the ids alive in ``frame`` and the largest id sent so far."""
    return orjson.dumps(
        {
            "header": _header(frame, "heartbeat"),
            "alive_IDs": [u.user_id for u in frame.users],
            "max_ID": max_id,
        }
    )


def _split(track: dict[str, Any], room: int) -> list[bytes]:
    """A track too big for ``room`` bytes as parts, each a track with a subset of the joints
    and ``part`` / ``parts``; ValueError when even one joint does not fit."""
    joints = list(track["joints"].items())
    groups: list[list[tuple[str, Any]]] = [[]]
    for item in joints:
        trial = groups[-1] + [item]
        # the final part numbers are at most len(joints): probing with it bounds the size
        probe = {**track, "joints": dict(trial), "part": len(joints), "parts": len(joints)}
        if len(orjson.dumps(probe)) <= room:
            groups[-1] = trial
        elif groups[-1]:
            groups.append([item])
        else:
            raise ValueError(
                f"mtu: {room} bytes leave no room for one joint of track {track['id']}"
            )
    n = len(groups)
    return [
        orjson.dumps({**track, "joints": dict(g), "part": k, "parts": n})
        for k, g in enumerate(groups, start=1)
    ]


def pose_packets(
    frame: FusedFrameMsg,
    ages_s: Mapping[int, float],
    mtu: int = DEFAULT_MTU,
    joint_set: str = "opt",
    frame_id: str = "world",
) -> list[bytes]:
    """The datagrams of one fused frame, each at most ``mtu`` bytes (see the module doc).

    ages_s: seconds since each user id was first sent (0 for an id missing from it).
    """
    if mtu < MIN_MTU:
        raise ValueError(f"mtu: at least {MIN_MTU} bytes, got {mtu}")
    if joint_set not in JOINT_SETS:
        raise ValueError(f"joint_set: one of {sorted(JOINT_SETS)}, got {joint_set!r}")
    if not frame.users:
        return []
    prefix = b'{"header":' + orjson.dumps(_header(frame, frame_id)) + b',"pose_tracks":['
    suffix = b"]}"
    room = mtu - len(prefix) - len(suffix)
    packets: list[bytes] = []
    for user in sorted(frame.users, key=lambda u: u.user_id):
        track = pose_track(user, ages_s.get(user.user_id, 0.0), joint_set)
        encoded = orjson.dumps(track)
        for piece in [encoded] if len(encoded) <= room else _split(track, room):
            packets.append(prefix + piece + suffix)
    return packets
