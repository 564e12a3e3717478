"""The fused Kinect skeleton as a Unity humanoid: bone names, axes, and local bone rotations.

Avatar tools (VSeeFace, EVMC4U in Unity, VMC4UE in Unreal, VMC4B in Blender) pose a humanoid
rig by Unity ``HumanBodyBones`` names, each bone's rotation *local* (relative to its parent
bone) and *relative to the humanoid T-pose*: a normalised rig (VRM) has identity local
rotations in its T-pose, facing +z with the arms along +-x.

Axes. The fused positions are metres in the world frame, which is the main sensor's Kinect
camera space (right-handed: +x to the sensor's left, +y up, +z out of the sensor). Unity is
left-handed, +x right, +y up, +z forward. The conversion flips z::

    p_unity = (x, y, -z)_kinect

so a person facing the main sensor faces Unity +z (the humanoid's own forward, identity Hips
rotation) with their right hand towards +x. Unity's origin is the main sensor; the floor is
wherever the fused skeleton's feet are (the Kinect does not know it).

Bones. The Kinect -> humanoid mapping (:data:`BONES`): every bone sits at a Kinect joint and
points at another (its *aim*); some bones also take their roll about the aim from a second
joint pair (their *twist*):

=====================  ==============  ==============  ==================================
HumanBodyBones         at joint        aims at         twist from
=====================  ==============  ==============  ==================================
Hips                   SpineBase       SpineMid        HipLeft -> HipRight
Spine                  SpineMid        SpineShoulder   (from Hips)
Chest                  SpineShoulder   Neck            ShoulderLeft -> ShoulderRight
Neck                   Neck            Head
Head                   Head            -               (the Kinect has no head rotation)
Left/RightShoulder     SpineShoulder   Shoulder*       (clavicle)
Left/RightUpperArm     Shoulder*       Elbow*          Elbow* -> Wrist* (the elbow's bend
                                                       plane; the forearm bends to +z)
Left/RightLowerArm     Elbow*          Wrist*
Left/RightHand         Wrist*          Hand*           Wrist* -> Thumb* (the palm's roll)
Left/RightThumbProx.   Wrist*          Thumb*          (thumb opening, about the palm normal)
Left/Right{Index,      Hand*           HandTip*        (finger curl; the four fingers alike:
Middle,Ring,Little}                                    the Kinect's one hand tip)
Proximal
Left/RightUpperLeg     Hip*            Knee*           Knee* -> Ankle* (the knee's bend
                                                       plane; the shin bends to -z)
Left/RightLowerLeg     Knee*           Ankle*
Left/RightFoot         Ankle*          Foot*
=====================  ==============  ==============  ==================================

UpperChest, Toes, Eyes, Jaw and the intermediate and distal finger bones have no Kinect
counterpart and are not produced (a receiver keeps them at its rest pose).

Rotations. :data:`T_POSE` is the Kinect skeleton in the humanoid's T-pose (Unity axes, facing
+z); each bone's reference aim and twist come from it (the straight limbs' bend directions,
which the T-pose cannot show, are given: elbows bend forward, knees back). A bone's global
rotation ``G_b`` maps its T-pose directions onto the observed ones:

* the swing: ``S_b = A @ G_parent``, A the shortest-arc rotation from ``G_parent @ aim_ref``
  to the observed aim;
* with a twist pair, then the roll about the aim: ``G_b = R(aim, w phi) @ S_b``, phi the
  angle about the aim from ``S_b @ twist_ref`` to the twist vector's part orthogonal to the
  aim, w its weight: 1 when the twist vector is at least 30 degrees off the aim, 0 below 10
  degrees, smooth between (a nearly straight elbow or knee has no bend plane: the roll fades
  to the swing's instead of jumping);
* aim only, ``G_b = S_b`` (a limb bone's roll about its own axis cannot be seen in the two
  points on it, so it keeps its parent's);
* no aim (Head), or a missing / degenerate aim: ``G_b = G_parent`` (identity local rotation).

Uncertain joints. Given the joints' predicted errors (``errors_cm``), the limbs' rolls (elbow,
knee, palm) are weighted by their trust too, and so are the swings of the short hand, thumb
and finger bones (A then turns by that fraction of its angle): 1 while the vector's direction
is known to 6 degrees (combined error of its two joints over its length), 0 from 30 degrees,
smooth between. A thumb 5 cm from the wrist with errors of several cm says nothing about the
palm: the hand then stays in line with the forearm and the fingers straight, instead of
flickering. The torso's rolls (hips, chest) are always used: without them there is no
heading.

The local rotation is ``L_b = G_parent.T @ G_b`` (Hips: its global rotation), and the local
position ``G_parent.T @ (p_joint(b) - p_joint(parent))`` (Hips: its position in Unity space);
a bone whose joints are missing takes its T-pose offset. The finger bones always take a
template offset (:data:`FINGER_OFFSETS`: the Kinect has no finger bases). The fused joint
orientations are not used: they follow the SDK's bone-aligned convention whose roll about the
bone is noisy, and are all zeros where the sensors gave none; positions determine every
rotation above. A missing joint (NaN) never gives a NaN: the bone falls back as described.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.skeleton import JOINT_COUNT, JointType

__all__ = [
    "BONES",
    "BONE_NAMES",
    "FINGER_OFFSETS",
    "KINECT_TO_UNITY",
    "T_POSE",
    "BoneSpec",
    "HumanoidPose",
    "humanoid_pose",
    "kinect_to_unity",
    "unity_to_kinect",
]

J = JointType

#: Kinect camera space -> Unity space (and back: the matrix is its own inverse).
KINECT_TO_UNITY: np.ndarray = np.diag([1.0, 1.0, -1.0])
KINECT_TO_UNITY.setflags(write=False)


def kinect_to_unity(points: np.ndarray) -> np.ndarray:
    """(..., 3) metres in Kinect camera space -> Unity space: (x, y, -z)."""
    return np.asarray(points, dtype=np.float64) @ KINECT_TO_UNITY


def unity_to_kinect(points: np.ndarray) -> np.ndarray:
    """(..., 3) metres in Unity space -> Kinect camera space (the same flip)."""
    return np.asarray(points, dtype=np.float64) @ KINECT_TO_UNITY


def _t_pose() -> np.ndarray:
    """The Kinect joints in the humanoid T-pose, (25, 3) metres, Unity axes, facing +z.

    Left joints at -x; arms straight along -+x with the palms down (thumbs forward, 45 degrees
    off the hand); legs straight down; feet pointing forward and down (the Kinect's foot joint
    sits lower and ahead of the ankle on a flat foot).
    """
    left = {
        J.ShoulderLeft: (-0.18, 1.40, 0.0),
        J.ElbowLeft: (-0.46, 1.40, 0.0),
        J.WristLeft: (-0.71, 1.40, 0.0),
        J.HandLeft: (-0.78, 1.40, 0.0),
        J.HandTipLeft: (-0.86, 1.40, 0.0),
        J.ThumbLeft: (-0.76, 1.40, 0.05),
        J.HipLeft: (-0.09, 0.90, 0.0),
        J.KneeLeft: (-0.09, 0.50, 0.0),
        J.AnkleLeft: (-0.09, 0.09, 0.0),
        J.FootLeft: (-0.09, 0.04, 0.11),
    }
    p = np.zeros((JOINT_COUNT, 3))
    p[J.SpineBase] = (0.0, 0.95, 0.0)
    p[J.SpineMid] = (0.0, 1.20, 0.0)
    p[J.SpineShoulder] = (0.0, 1.42, 0.0)
    p[J.Neck] = (0.0, 1.50, 0.0)
    p[J.Head] = (0.0, 1.62, 0.0)
    for joint, xyz in left.items():
        p[joint] = xyz
        p[JointType[joint.name.replace("Left", "Right")]] = (-xyz[0], xyz[1], xyz[2])
    p.setflags(write=False)
    return p


#: The reference skeleton (see :func:`_t_pose`): identity local rotations by definition.
T_POSE: np.ndarray = _t_pose()


@dataclass(frozen=True)
class BoneSpec:
    """One humanoid bone: its ``HumanBodyBones`` name, its parent's (None: Hips), the Kinect
    joint it sits at, the joint it aims at (None: no aim), the joint pair whose vector sets its
    roll about the aim (None: keeps its parent's roll), that vector's direction in the T-pose,
    orthogonal to the aim (None: taken from :data:`T_POSE`); whether the roll fades when its
    joints are uncertain (``fades``: limbs, whose fallback, the parent's roll, is a sound
    pose; not the torso, whose heading a noisy roll still gives better than none), and whether
    the aim does too (``aim_fades``: the short hand and finger bones, which then stay in line
    with their parent rather than flicker)."""

    name: str
    parent: str | None
    joint: int
    aim: int | None = None
    twist: tuple[int, int] | None = None
    twist_ref: tuple[float, float, float] | None = None
    fades: bool = False
    aim_fades: bool = False


#: The T-pose's bend directions of the straight limbs: the forearm bends forward, the shin back.
_FORWARD = (0.0, 0.0, 1.0)
_BACK = (0.0, 0.0, -1.0)


def _side(side: str) -> tuple[BoneSpec, ...]:
    """The arm, hand and leg bones of one side ("Left" / "Right")."""

    def j(name: str) -> int:
        return int(JointType[name + side])

    fingers = tuple(
        BoneSpec(f"{side}{f}Proximal", f"{side}Hand", j("Hand"), j("HandTip"), aim_fades=True)
        for f in ("Index", "Middle", "Ring", "Little")
    )
    return (
        BoneSpec(f"{side}Shoulder", "Chest", J.SpineShoulder, j("Shoulder")),
        BoneSpec(
            f"{side}UpperArm",
            f"{side}Shoulder",
            j("Shoulder"),
            j("Elbow"),
            (j("Elbow"), j("Wrist")),
            _FORWARD,
            fades=True,
        ),
        BoneSpec(f"{side}LowerArm", f"{side}UpperArm", j("Elbow"), j("Wrist")),
        BoneSpec(
            f"{side}Hand",
            f"{side}LowerArm",
            j("Wrist"),
            j("Hand"),
            (j("Wrist"), j("Thumb")),
            fades=True,
            aim_fades=True,
        ),
        BoneSpec(f"{side}ThumbProximal", f"{side}Hand", j("Wrist"), j("Thumb"), aim_fades=True),
        *fingers,
        BoneSpec(
            f"{side}UpperLeg", "Hips", j("Hip"), j("Knee"), (j("Knee"), j("Ankle")), _BACK, True
        ),
        BoneSpec(f"{side}LowerLeg", f"{side}UpperLeg", j("Knee"), j("Ankle")),
        BoneSpec(f"{side}Foot", f"{side}LowerLeg", j("Ankle"), j("Foot")),
    )


#: The humanoid bones produced, parents before children (see the module doc's table).
BONES: tuple[BoneSpec, ...] = (
    BoneSpec("Hips", None, J.SpineBase, J.SpineMid, (J.HipLeft, J.HipRight)),
    BoneSpec("Spine", "Hips", J.SpineMid, J.SpineShoulder),
    BoneSpec("Chest", "Spine", J.SpineShoulder, J.Neck, (J.ShoulderLeft, J.ShoulderRight)),
    BoneSpec("Neck", "Chest", J.Neck, J.Head),
    BoneSpec("Head", "Neck", J.Head),
    *_side("Left"),
    *_side("Right"),
)
BONE_NAMES: tuple[str, ...] = tuple(b.name for b in BONES)
_INDEX = {name: i for i, name in enumerate(BONE_NAMES)}
_PARENT_INDEX = tuple(-1 if b.parent is None else _INDEX[b.parent] for b in BONES)


def _finger_offsets() -> dict[str, tuple[float, float, float]]:
    left = {
        "ThumbProximal": (-0.025, -0.01, 0.025),
        "IndexProximal": (-0.075, 0.0, 0.025),
        "MiddleProximal": (-0.08, 0.0, 0.005),
        "RingProximal": (-0.075, 0.0, -0.015),
        "LittleProximal": (-0.065, 0.0, -0.035),
    }
    out = {}
    for finger, (x, y, z) in left.items():
        out[f"Left{finger}"] = (x, y, z)
        out[f"Right{finger}"] = (-x, y, z)
    return out


#: Local positions (metres, in the hand's frame) of the finger bones: a template, since the
#: Kinect has no finger bases (a receiver that applies positions keeps the fingers apart).
FINGER_OFFSETS: dict[str, tuple[float, float, float]] = _finger_offsets()

#: The roll's weight rises from 0 to 1 between these sines of the twist vector's angle to the
#: aim (10 and 30 degrees).
_ROLL_SINES = (np.sin(np.radians(10.0)), 0.5)
#: The roll's trust falls from 1 to 0 between these angular uncertainties (radians) of the
#: twist vector: its joints' predicted errors over its length (6 and 30 degrees).
_ROLL_UNCERTAINTY = (0.1, 0.5)
#: Shorter vectors than this (metres) give no direction.
_MIN_LENGTH = 1e-6


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross costs ten times more on one pair)."""
    return np.array(
        (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    )


def _unit(v: np.ndarray) -> np.ndarray | None:
    """v / |v|, or None for a missing (NaN) or too short vector."""
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < _MIN_LENGTH:
        return None
    return v / n


def _smoothstep(x: float) -> float:
    """0 below 0, 1 above 1, 3x^2 - 2x^3 between: a ramp without kinks."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _roll(aim: np.ndarray, twist: np.ndarray) -> tuple[float, np.ndarray | None]:
    """(weight, unit direction) of the twist vector's part orthogonal to the unit ``aim``
    (weight 0 and None when it is missing or too close to the aim to trust)."""
    n = float(np.linalg.norm(twist))
    t = twist - (twist @ aim) * aim
    m = float(np.linalg.norm(t))
    if not (np.isfinite(n) and np.isfinite(m)) or n < _MIN_LENGTH:
        return 0.0, None
    lo, hi = _ROLL_SINES
    w = _smoothstep((m / n - lo) / (hi - lo))  # no kink where the roll starts to count
    return (w, t / m) if w > 0.0 else (0.0, None)


def _about(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation matrix of ``angle`` radians about the unit ``axis``."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    # Rodrigues: R = I + sin(a) K + (1 - cos(a)) K^2
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation matrix taking unit vector a onto unit vector b."""
    c = float(a @ b)
    if c < -1.0 + 1e-9:  # opposite: half a turn about any axis orthogonal to a
        u = _cross(a, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(u) < 1e-6:
            u = _cross(a, np.array([0.0, 1.0, 0.0]))
        u /= np.linalg.norm(u)
        return 2.0 * np.outer(u, u) - np.eye(3)
    x, y, z = _cross(a, b)
    vx = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    # Rodrigues with sin = |v|, cos = c: R = I + [v]x + [v]x^2 / (1 + c)
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _references() -> tuple[np.ndarray, np.ndarray]:
    """(B, 3) each bone's unit T-pose aim and (B, 3) its unit T-pose twist direction,
    orthogonal to the aim (zeros for a bone without an aim / a twist)."""
    aims, twists = np.zeros((len(BONES), 3)), np.zeros((len(BONES), 3))
    for i, b in enumerate(BONES):
        if b.aim is None:
            continue
        v = T_POSE[b.aim] - T_POSE[b.joint]
        aims[i] = v / np.linalg.norm(v)
        if b.twist is not None:
            v = np.array(b.twist_ref) if b.twist_ref else T_POSE[b.twist[1]] - T_POSE[b.twist[0]]
            v = v - (v @ aims[i]) * aims[i]
            twists[i] = v / np.linalg.norm(v)
    return aims, twists


_AIM_REFS, _TWIST_REFS = _references()
_PARENTS = np.array(_PARENT_INDEX, dtype=np.int64)
_JOINTS = np.array([b.joint for b in BONES], dtype=np.int64)
#: Each bone's joint's and its parent bone's joint (the root: its own).
_PARENT_JOINTS = np.where(_PARENTS >= 0, _JOINTS[np.maximum(_PARENTS, 0)], _JOINTS)
_T_POSE_OFFSETS = T_POSE[_JOINTS] - T_POSE[_PARENT_JOINTS]
_FINGERS = np.array([b.name in FINGER_OFFSETS for b in BONES])
_FINGER_OFFSETS = np.array([FINGER_OFFSETS.get(b.name, (0.0, 0.0, 0.0)) for b in BONES])


def _trust(errors_m: np.ndarray | None, a: int, b: int, length: float) -> float:
    """How far a twist vector from joint a to b of ``length`` metres can be trusted for a roll
    (0..1) given the joints' predicted errors (metres; None or NaN: unknown, full trust)."""
    if errors_m is None or not length > 0.0:
        return 1.0
    e = float(np.hypot(errors_m[a], errors_m[b]))
    if not np.isfinite(e):
        return 1.0
    lo, hi = _ROLL_UNCERTAINTY
    # the vector's direction is uncertain by about (combined error / length) radians
    return _smoothstep((hi - e / length) / (hi - lo))


def _length(p: np.ndarray, bone: BoneSpec) -> float:
    assert bone.aim is not None
    return float(np.linalg.norm(p[bone.aim] - p[bone.joint]))


def _part_of(rotation: np.ndarray, t: float) -> np.ndarray:
    """The fraction ``t`` (0..1) of a rotation matrix: the same axis, t times the angle."""
    if t >= 1.0:
        return rotation
    rv = Rotation.from_matrix(rotation).as_rotvec()
    return Rotation.from_rotvec(t * rv).as_matrix()


def _global_rotations(
    p: np.ndarray, errors_m: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(B, 3, 3) each bone's global rotation relative to the T-pose and (B,) measured, for the
    joints ``p`` (25, 3) in Unity axes, parents first (see the module doc)."""
    n = len(BONES)
    G = np.empty((n, 3, 3))
    measured = np.zeros(n, dtype=bool)
    for i, bone in enumerate(BONES):
        parent = np.eye(3) if _PARENT_INDEX[i] < 0 else G[_PARENT_INDEX[i]]
        G[i] = parent  # no aim, or a missing one: the parent's rotation
        if bone.aim is None:  # Head: nothing to measure, by design
            measured[i] = True
            continue
        aim = _unit(p[bone.aim] - p[bone.joint])
        if aim is None:
            continue
        arc = _shortest_arc(parent @ _AIM_REFS[i], aim)
        if bone.aim_fades:
            arc = _part_of(arc, _trust(errors_m, bone.joint, bone.aim, _length(p, bone)))
        swing = arc @ parent
        G[i] = swing
        measured[i] = True
        if bone.twist is None:
            continue
        a, b = bone.twist
        v = p[b] - p[a]
        w, bend = _roll(aim, v)
        if bend is None:
            continue
        if bone.fades:
            w *= _trust(errors_m, a, b, float(np.linalg.norm(v)))
        predicted = swing @ _TWIST_REFS[i]  # orthogonal to the aim, as the reference is
        # phi: the signed angle about the aim from the swing's twist direction to the bend
        phi = np.arctan2(_cross(predicted, bend) @ aim, predicted @ bend)
        G[i] = _about(aim, w * phi) @ swing
    return G, measured


@dataclass(frozen=True)
class HumanoidPose:
    """One person as humanoid bones, in :data:`BONE_NAMES` order (B bones).

    local_positions: (B, 3) metres, Unity axes, in the parent bone's frame (Hips: in Unity
    space). local_rotations: (B, 4) unit quaternions (x, y, z, w) as Unity and VMC write them,
    relative to the T-pose, w >= 0. measured: (B,) False where a joint the bone needs was
    missing or degenerate and it fell back to its parent's rotation.
    """

    local_positions: np.ndarray
    local_rotations: np.ndarray
    measured: np.ndarray

    def rotation(self, bone: str) -> np.ndarray:
        """The local rotation (x, y, z, w) of one bone by name."""
        return self.local_rotations[_INDEX[bone]]

    def position(self, bone: str) -> np.ndarray:
        """The local position (metres) of one bone by name."""
        return self.local_positions[_INDEX[bone]]


def _hips_position(p: np.ndarray) -> np.ndarray | None:
    """The root: SpineBase, else the hips' midpoint, else the mean of the joints present."""
    for candidates in ((J.SpineBase,), (J.HipLeft, J.HipRight)):
        pts = p[list(candidates)]
        if np.isfinite(pts).all():
            return np.asarray(pts.mean(axis=0))
    present = np.isfinite(p).all(axis=1)
    return p[present].mean(axis=0) if present.any() else None


def humanoid_pose(
    positions: np.ndarray, errors_cm: np.ndarray | None = None
) -> HumanoidPose | None:
    """The humanoid pose of one fused skeleton (see the module doc for the method).

    positions: (25, 3) metres in Kinect camera space (the world frame), NaN for a missing
    joint. errors_cm: (25,) the joints' predicted errors (cm; NaN: unknown), which lower the
    trust in a roll whose joints are uncertain (None: every roll fully trusted). Returns None
    when no joint is present at all.
    """
    kinect = np.asarray(positions, dtype=np.float64)
    if kinect.shape != (JOINT_COUNT, 3):
        raise ValueError(f"positions: expected shape ({JOINT_COUNT}, 3), got {kinect.shape}")
    p = kinect_to_unity(kinect)
    root = _hips_position(p)
    if root is None:
        return None
    errors_m = None
    if errors_cm is not None:
        errors_m = np.asarray(errors_cm, dtype=np.float64) / 100.0
        if errors_m.shape != (JOINT_COUNT,):
            raise ValueError(f"errors_cm: expected shape ({JOINT_COUNT},), got {errors_m.shape}")
    G, measured = _global_rotations(p, errors_m)
    # the parents' rotations (the root's: none); local = G_parent^T @ G
    parent = np.tile(np.eye(3), (len(BONES), 1, 1))
    child = _PARENTS >= 0
    parent[child] = G[_PARENTS[child]]
    local = np.einsum("kji,kjl->kil", parent, G)
    # offsets: G_parent^T @ (p_joint - p_parent_joint), the T-pose's where a joint is missing
    d = p[_JOINTS] - p[_PARENT_JOINTS]
    offsets = np.einsum("kji,kj->ki", parent, d)
    gone = ~np.isfinite(offsets).all(axis=1)
    offsets[gone] = _T_POSE_OFFSETS[gone]
    offsets[_FINGERS] = _FINGER_OFFSETS[_FINGERS]
    offsets[~child] = root
    quats = Rotation.from_matrix(local).as_quat()  # (x, y, z, w)
    quats[quats[:, 3] < 0] *= -1.0
    bad = ~np.isfinite(quats).all(axis=1)
    quats[bad] = (0.0, 0.0, 0.0, 1.0)
    return HumanoidPose(local_positions=offsets, local_rotations=quats, measured=measured)
