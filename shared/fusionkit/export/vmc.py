"""The VMC protocol (OSC over UDP) of one fused user: the messages and their bundles.

VMC (protocol.vmc.info) drives a humanoid avatar in VSeeFace, EVMC4U (Unity), VMC4UE (Unreal)
and VMC4B (Blender). We are its *Performer*: we send to a *Marionette*, by default on UDP port
:data:`VMC_PORT` (39539). Per fused frame, these messages (OSC types in parentheses)::

    /VMC/Ext/OK        (i) loaded: 1 when the bones below follow, 0 when nobody is tracked
    /VMC/Ext/T         (f) the sender's relative time, seconds
    /VMC/Ext/Root/Pos  (s) "root" (f) p.x p.y p.z (f) q.x q.y q.z q.w
    /VMC/Ext/Bone/Pos  (s) HumanBodyBones name (f) p.x p.y p.z (f) q.x q.y q.z q.w   (per bone)

Bone positions and rotations are *local* (the parent bone's frame), rotations relative to the
humanoid T-pose, in Unity's axes: :mod:`fusionkit.export.humanoid`. The root stays at the
origin with no rotation: the whole placement of the person (position in the main sensor's
frame, turned to Unity axes, and heading) is in the Hips bone, so a Marionette that ignores
the root still places the avatar. The Hips' height is measured from the floor (``floor_y``:
the floor's height in the world frame, which the Kinect does not know; :func:`floor_sample`
is what one skeleton's feet say of it), so the avatar stands on its own floor. When nobody
is tracked only ``/VMC/Ext/OK`` (0) and ``/VMC/Ext/T`` are sent: the avatar keeps its last
pose. ``/VMC/Ext/OK`` has the protocol's first form, one int, which every Marionette reads
(the later forms add calibration and tracking states that a Performer without calibration has
nothing to say in, and that the protocol's own reference does not implement yet).

The messages go in OSC bundles (time tag "immediately") of at most ``max_bytes`` each, by
default :data:`DEFAULT_MAX_BYTES` (1472: one Ethernet frame's UDP payload, so no IP
fragment can be lost); a frame that does not fit in one bundle is split over several,
OK / T / root first. Pure: no socket here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from fusionkit.export.humanoid import BONE_NAMES, T_POSE, HumanoidPose
from fusionkit.skeleton import JointType

__all__ = [
    "BONE_POS",
    "DEFAULT_MAX_BYTES",
    "FEET",
    "OK",
    "ROOT_POS",
    "TIME",
    "VMC_PORT",
    "VmcMessage",
    "encode_bundles",
    "floor_sample",
    "vmc_messages",
]

#: The Marionette's usual port.
VMC_PORT = 39539
#: The largest bundle by default: a UDP payload in one Ethernet frame (1500 - 20 - 8).
DEFAULT_MAX_BYTES = 1472

OK = "/VMC/Ext/OK"
TIME = "/VMC/Ext/T"
ROOT_POS = "/VMC/Ext/Root/Pos"
BONE_POS = "/VMC/Ext/Bone/Pos"

#: One OSC message: its address and arguments (str, int or float).
VmcMessage = tuple[str, list[Any]]

_ROOT = ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
#: "#bundle\0" and the 8-byte time tag, then a 4-byte size before each element.
_BUNDLE_HEADER = 16
_ELEMENT_SIZE = 4


#: The joints that stand on the floor, and their height above it in the T-pose (m).
FEET = (JointType.FootLeft, JointType.FootRight, JointType.AnkleLeft, JointType.AnkleRight)
_FOOT_HEIGHTS = T_POSE[list(FEET), 1]
_HIPS = BONE_NAMES.index("Hips")


def floor_sample(positions: np.ndarray) -> float | None:
    """The floor's height (m, y of the world frame) one skeleton's feet suggest: over its foot
    and ankle joints, the lowest of (joint height - that joint's height above the floor in the
    T-pose). None without a foot joint. positions: (25, 3) Kinect camera space, NaN: missing.
    """
    y = np.asarray(positions, dtype=np.float64)[list(FEET), 1] - _FOOT_HEIGHTS
    y = y[np.isfinite(y)]
    return float(y.min()) if y.size else None


def vmc_messages(
    pose: HumanoidPose | None, time_s: float, floor_y: float = 0.0
) -> list[VmcMessage]:
    """The VMC messages of one frame: OK, T, and (with a pose) the root and every bone.

    pose: the driving user's humanoid pose, None when nobody is tracked. time_s: the sender's
    relative time (seconds since the output started). floor_y: the floor's height in the world
    frame (m): the Hips' height is sent above it.
    """
    tracked = pose is not None
    out: list[VmcMessage] = [
        (OK, [int(tracked)]),
        (TIME, [float(time_s)]),
    ]
    if pose is None:
        return out
    out.append((ROOT_POS, list(_ROOT)))
    positions = pose.local_positions.tolist()
    positions[_HIPS][1] -= float(floor_y)  # the Hips' height: above the floor
    rotations = pose.local_rotations.tolist()
    for name, p, q in zip(BONE_NAMES, positions, rotations, strict=True):
        out.append((BONE_POS, [name, *p, *q]))
    return out


def _message(address: str, args: Sequence[Any]) -> OscMessage:
    builder = OscMessageBuilder(address)
    for a in args:
        if isinstance(a, bool) or not isinstance(a, str | int | float):
            raise TypeError(f"{address}: an argument must be str, int or float, got {a!r}")
        builder.add_arg(a, "f" if isinstance(a, float) else None)
    return builder.build()


def encode_bundles(
    messages: Sequence[VmcMessage], max_bytes: int = DEFAULT_MAX_BYTES
) -> list[bytes]:
    """The messages as OSC bundle datagrams of at most ``max_bytes`` each, in order.

    Raises ValueError when one message alone does not fit in a bundle of ``max_bytes``.
    """
    built = [_message(address, args) for address, args in messages]
    bundles: list[bytes] = []
    group: list[OscMessage] = []
    size = _BUNDLE_HEADER

    def flush() -> None:
        builder = OscBundleBuilder(IMMEDIATELY)
        for m in group:
            builder.add_content(m)  # type: ignore[arg-type]  # python-osc types it as a bundle
        bundles.append(builder.build().dgram)

    for m in built:
        need = _ELEMENT_SIZE + m.size
        if _BUNDLE_HEADER + need > max_bytes:
            raise ValueError(
                f"max_bytes {max_bytes}: the message {m.address} needs {_BUNDLE_HEADER + need} "
                "bytes in a bundle"
            )
        if size + need > max_bytes:
            flush()
            group, size = [], _BUNDLE_HEADER
        group.append(m)
        size += need
    if group:
        flush()
    return bundles
