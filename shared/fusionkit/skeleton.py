"""The Kinect v2 skeleton: joints, tracking states, the kinematic tree, and the two views of a body.

Joint order and names follow the Kinect for Windows SDK 2.0 ``JointType`` enumeration
(SpineBase = 0 ... ThumbRight = 24). Positions are in Kinect *camera space*: metres, origin at the
IR sensor, +Z out of the sensor along its optical axis, +Y up, +X to the sensor's left
(right-handed).

The paper ("Data Modelling") uses two views of one skeleton:

* the **absolute skeleton**, shape ``(..., 25, 3)``: every joint's position;
* the **relative skeleton**, same shape: the root (SpineBase) keeps its absolute position and every
  other joint ``j`` holds its bone vector ``P_j - P_parent(j)``.

Both conversions are vectorised over any leading axes (frames, bodies).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

__all__ = [
    "JointType",
    "TrackingState",
    "JOINT_COUNT",
    "JOINT_NAMES",
    "PARENTS",
    "BONES",
    "ROOT",
    "MIRROR",
    "LEFT_JOINTS",
    "RIGHT_JOINTS",
    "TOPOLOGICAL_ORDER",
    "JOINT_GROUPS",
    "to_relative",
    "to_absolute",
    "bone_lengths",
    "mirror_labels",
]


class JointType(IntEnum):
    """Kinect v2 SDK joint ids."""

    SpineBase = 0
    SpineMid = 1
    Neck = 2
    Head = 3
    ShoulderLeft = 4
    ElbowLeft = 5
    WristLeft = 6
    HandLeft = 7
    ShoulderRight = 8
    ElbowRight = 9
    WristRight = 10
    HandRight = 11
    HipLeft = 12
    KneeLeft = 13
    AnkleLeft = 14
    FootLeft = 15
    HipRight = 16
    KneeRight = 17
    AnkleRight = 18
    FootRight = 19
    SpineShoulder = 20
    HandTipLeft = 21
    ThumbLeft = 22
    HandTipRight = 23
    ThumbRight = 24


class TrackingState(IntEnum):
    """Kinect v2 SDK per-joint tracking state."""

    NotTracked = 0
    Inferred = 1
    Tracked = 2


J = JointType
JOINT_COUNT = 25
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JointType)
ROOT = int(J.SpineBase)

# Parent of each joint in the SDK's kinematic tree (-1 for the root).
_PARENT_OF = {
    J.SpineBase: None,
    J.SpineMid: J.SpineBase,
    J.SpineShoulder: J.SpineMid,
    J.Neck: J.SpineShoulder,
    J.Head: J.Neck,
    J.ShoulderLeft: J.SpineShoulder,
    J.ElbowLeft: J.ShoulderLeft,
    J.WristLeft: J.ElbowLeft,
    J.HandLeft: J.WristLeft,
    J.HandTipLeft: J.HandLeft,
    J.ThumbLeft: J.WristLeft,
    J.ShoulderRight: J.SpineShoulder,
    J.ElbowRight: J.ShoulderRight,
    J.WristRight: J.ElbowRight,
    J.HandRight: J.WristRight,
    J.HandTipRight: J.HandRight,
    J.ThumbRight: J.WristRight,
    J.HipLeft: J.SpineBase,
    J.KneeLeft: J.HipLeft,
    J.AnkleLeft: J.KneeLeft,
    J.FootLeft: J.AnkleLeft,
    J.HipRight: J.SpineBase,
    J.KneeRight: J.HipRight,
    J.AnkleRight: J.KneeRight,
    J.FootRight: J.AnkleRight,
}
PARENTS: np.ndarray = np.array(
    [-1 if (p := _PARENT_OF[j]) is None else int(p) for j in JointType], dtype=np.int64
)
PARENTS.setflags(write=False)

#: The 24 bones as (parent, child) pairs, in joint-id order of the child.
BONES: tuple[tuple[int, int], ...] = tuple(
    (int(PARENTS[c]), c) for c in range(JOINT_COUNT) if PARENTS[c] >= 0
)


def _topological_order() -> tuple[int, ...]:
    order, placed = [ROOT], {ROOT}
    while len(order) < JOINT_COUNT:
        for j in range(JOINT_COUNT):
            if j not in placed and int(PARENTS[j]) in placed:
                order.append(j)
                placed.add(j)
    return tuple(order)


#: Joints ordered so that every parent comes before its children.
TOPOLOGICAL_ORDER: tuple[int, ...] = _topological_order()

LEFT_JOINTS: tuple[int, ...] = tuple(int(j) for j in JointType if j.name.endswith("Left"))
RIGHT_JOINTS: tuple[int, ...] = tuple(int(j) for j in JointType if j.name.endswith("Right"))

#: MIRROR[j] is the joint that j becomes when left and right are swapped (itself on the midline).
MIRROR: np.ndarray = np.arange(JOINT_COUNT, dtype=np.int64)
for _l in LEFT_JOINTS:
    _r = int(JointType[JOINT_NAMES[_l].replace("Left", "Right")])
    MIRROR[_l], MIRROR[_r] = _r, _l
MIRROR.setflags(write=False)

#: Joint groups in the layout of the paper's Table 1 (left/right pooled).
JOINT_GROUPS: dict[str, tuple[int, ...]] = {
    "Head": (J.Head,),
    "Neck": (J.Neck,),
    "Spine Shoulder": (J.SpineShoulder,),
    "Shoulder l/r": (J.ShoulderLeft, J.ShoulderRight),
    "Elbow l/r": (J.ElbowLeft, J.ElbowRight),
    "Wrist l/r": (J.WristLeft, J.WristRight),
    "Spine Mid": (J.SpineMid,),
    "Spine Base": (J.SpineBase,),
    "Hip l/r": (J.HipLeft, J.HipRight),
    "Knee l/r": (J.KneeLeft, J.KneeRight),
    "Ankle l/r": (J.AnkleLeft, J.AnkleRight),
    "Foot l/r": (J.FootLeft, J.FootRight),
}


def _check_joints(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2 or x.shape[-2:] != (JOINT_COUNT, 3):
        raise ValueError(f"{name}: expected shape (..., {JOINT_COUNT}, 3), got {x.shape}")
    return x


def to_relative(absolute: np.ndarray) -> np.ndarray:
    """Absolute skeleton (..., 25, 3) -> relative skeleton (..., 25, 3).

    The root keeps its absolute position; every other joint holds ``P_j - P_parent(j)``.
    """
    absolute = _check_joints(absolute, "absolute")
    relative = absolute.copy()
    child = np.arange(JOINT_COUNT) != ROOT
    relative[..., child, :] = absolute[..., child, :] - absolute[..., PARENTS[child], :]
    return relative


def to_absolute(relative: np.ndarray) -> np.ndarray:
    """Relative skeleton (..., 25, 3) -> absolute: the bone vectors summed along the chain."""
    relative = _check_joints(relative, "relative")
    absolute = np.empty_like(relative)
    absolute[..., ROOT, :] = relative[..., ROOT, :]
    for j in TOPOLOGICAL_ORDER[1:]:
        absolute[..., j, :] = absolute[..., PARENTS[j], :] + relative[..., j, :]
    return absolute


def bone_lengths(absolute: np.ndarray) -> np.ndarray:
    """Length in metres of each bone, (..., 24), ordered as :data:`BONES`."""
    absolute = _check_joints(absolute, "absolute")
    parents = np.array([p for p, _ in BONES])
    children = np.array([c for _, c in BONES])
    return np.linalg.norm(absolute[..., children, :] - absolute[..., parents, :], axis=-1)


def mirror_labels(joints: np.ndarray) -> np.ndarray:
    """Swap left and right joint labels of (..., 25, k) data (positions keep their values)."""
    joints = np.asarray(joints)
    if joints.ndim < 2 or joints.shape[-2] != JOINT_COUNT:
        raise ValueError(f"joints: expected shape (..., {JOINT_COUNT}, k), got {joints.shape}")
    return joints[..., MIRROR, :]
