"""Simulated people: body builds and forward kinematics to the 25 Kinect joints.

A pose is given, per time sample, by *controls* (see :class:`PoseControls`): where the pelvis is,
which way the body faces, how the torso leans and twists, and where each hand and ankle should
be. Elbows and knees follow from a two-bone inverse kinematics solve, so every pose keeps the
build's bone lengths exactly; the simulated *tracker* is what makes them vary.

Body frame: x to the person's left, y up, z forward (the same handedness as Kinect camera space).
Segment ratios are from Drillis & Contini's anthropometric table (fractions of body height),
varied per build.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionkit.skeleton import JOINT_COUNT
from fusionkit.skeleton import JointType as J

__all__ = ["BodyBuild", "PoseControls", "DEFAULT_BUILDS", "forward_kinematics", "two_bone_ik"]


@dataclass(frozen=True)
class BodyBuild:
    """A person's build. height_m: standing height; the ratios scale segment groups around the
    anthropometric mean (1.0 = average); torso_radius_m: half-depth of the torso, for occlusion."""

    name: str
    height_m: float
    leg_ratio: float = 1.0
    arm_ratio: float = 1.0
    shoulder_ratio: float = 1.0
    hip_ratio: float = 1.0
    torso_radius_m: float = 0.13

    def __post_init__(self) -> None:
        if not 1.2 <= self.height_m <= 2.2:
            raise ValueError(f"height_m: {self.height_m} is not a human height (1.2-2.2 m)")

    # Segment lengths in metres (Kinect joint to Kinect joint).
    @property
    def pelvis_height(self) -> float:  # SpineBase above the floor when standing
        return self.leg_reach + self.ankle_height + 0.04 * self.height_m

    @property
    def ankle_height(self) -> float:
        return 0.039 * self.height_m

    @property
    def thigh(self) -> float:
        return 0.245 * self.height_m * self.leg_ratio

    @property
    def shank(self) -> float:
        return 0.246 * self.height_m * self.leg_ratio

    @property
    def upper_arm(self) -> float:
        return 0.172 * self.height_m * self.arm_ratio

    @property
    def forearm(self) -> float:
        return 0.150 * self.height_m * self.arm_ratio

    @property
    def trunk(self) -> float:
        """SpineBase -> SpineShoulder: what puts the Head joint (the head's centre) at 0.935 h
        when standing, whatever the leg ratio (neck and head add 0.105 h above the trunk)."""
        return (0.935 - 0.105) * self.height_m - self.pelvis_height

    @property
    def spine_low(self) -> float:  # SpineBase -> SpineMid
        return 0.49 * self.trunk

    @property
    def spine_up(self) -> float:  # SpineMid -> SpineShoulder
        return 0.51 * self.trunk

    @property
    def shoulder_half_width(self) -> float:
        return 0.102 * self.height_m * self.shoulder_ratio

    @property
    def hip_half_width(self) -> float:
        return 0.046 * self.height_m * self.hip_ratio

    @property
    def leg_reach(self) -> float:
        return self.thigh + self.shank

    @property
    def arm_reach(self) -> float:
        return self.upper_arm + self.forearm


#: Five distinct builds, 1.55-1.95 m, with varied proportions.
DEFAULT_BUILDS: tuple[BodyBuild, ...] = (
    BodyBuild(
        "petite",
        1.56,
        leg_ratio=0.98,
        arm_ratio=0.97,
        shoulder_ratio=0.92,
        hip_ratio=1.08,
        torso_radius_m=0.11,
    ),
    BodyBuild(
        "average-f",
        1.68,
        leg_ratio=1.02,
        arm_ratio=0.99,
        shoulder_ratio=0.95,
        hip_ratio=1.05,
        torso_radius_m=0.12,
    ),
    BodyBuild("average-m", 1.78, shoulder_ratio=1.04, torso_radius_m=0.14),
    BodyBuild(
        "tall-long-legs",
        1.88,
        leg_ratio=1.04,
        arm_ratio=1.03,
        shoulder_ratio=1.0,
        hip_ratio=0.95,
        torso_radius_m=0.13,
    ),
    BodyBuild(
        "tall-broad",
        1.94,
        leg_ratio=0.97,
        arm_ratio=1.01,
        shoulder_ratio=1.08,
        hip_ratio=1.02,
        torso_radius_m=0.16,
    ),
)


@dataclass(frozen=True)
class PoseControls:
    """Pose controls for T time samples. All arrays have leading length T.

    root: (T, 3) SpineBase position in the world (m). heading: (T,) yaw of the facing direction
    (rad; facing = (sin h, 0, cos h)). lean_fwd, lean_side, twist: (T,) torso rotation (rad).
    hand_l, hand_r: (T, 3) hand (wrist) targets relative to the shoulder, in the torso frame (m).
    ankle_l, ankle_r: (T, 3) ankle targets relative to the hip joint, in the pelvis frame (m).
    head_pitch: (T,) nod of the head (rad).
    """

    root: np.ndarray
    heading: np.ndarray
    lean_fwd: np.ndarray
    lean_side: np.ndarray
    twist: np.ndarray
    hand_l: np.ndarray
    hand_r: np.ndarray
    ankle_l: np.ndarray
    ankle_r: np.ndarray
    head_pitch: np.ndarray


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2
    )


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def _apply(R: np.ndarray, v) -> np.ndarray:
    """R (T, 3, 3) applied to v (3,) or (T, 3) -> (T, 3)."""
    v = np.broadcast_to(np.asarray(v, dtype=np.float64), R.shape[:-1])
    return np.einsum("tij,tj->ti", R, v)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def two_bone_ik(origin: np.ndarray, target: np.ndarray, l1: float, l2: float, hint: np.ndarray):
    """Two-bone inverse kinematics, vectorised over T.

    origin, target, hint: (T, 3). The middle joint bends towards ``hint`` (a direction).
    Returns (middle (T, 3), end (T, 3)); the end is the target pulled within reach.
    """
    d = target - origin
    r = np.linalg.norm(d, axis=-1, keepdims=True)
    u = d / np.maximum(r, 1e-9)
    r = np.clip(r, abs(l1 - l2) + 1e-3, (l1 + l2) * 0.9995)
    cos_a = np.clip((l1 * l1 + r * r - l2 * l2) / (2 * l1 * r), -1.0, 1.0)
    h = hint - np.sum(hint * u, axis=-1, keepdims=True) * u
    # A hint parallel to the limb gives no bend plane: fall back to any perpendicular.
    fallback = np.cross(u, np.array([0.0, 0.0, 1.0]))
    h = np.where(np.linalg.norm(h, axis=-1, keepdims=True) < 1e-6, fallback, h)
    h = _unit(h)
    middle = origin + l1 * (cos_a * u + np.sqrt(1.0 - cos_a * cos_a) * h)
    return middle, origin + r * u


def forward_kinematics(build: BodyBuild, c: PoseControls) -> np.ndarray:
    """World positions (T, 25, 3) in metres of the Kinect joints for pose controls ``c``."""
    T = len(c.heading)
    R_pelvis = _rot_y(c.heading)  # body frame (left, up, forward) -> world
    R_torso = R_pelvis @ _rot_y(c.twist) @ _rot_x(c.lean_fwd) @ _rot_z(c.lean_side)
    R_head = R_torso @ _rot_x(c.head_pitch)
    b = build
    X = np.empty((T, JOINT_COUNT, 3))

    X[:, J.SpineBase] = c.root
    X[:, J.SpineMid] = c.root + _apply(R_torso, (0.0, b.spine_low, -0.01))
    X[:, J.SpineShoulder] = X[:, J.SpineMid] + _apply(R_torso, (0.0, b.spine_up, 0.0))
    X[:, J.Neck] = X[:, J.SpineShoulder] + _apply(R_torso, (0.0, 0.045 * b.height_m, 0.01))
    X[:, J.Head] = X[:, J.Neck] + _apply(R_head, (0.0, 0.060 * b.height_m, 0.02))

    arm_sides = (
        (
            +1.0,
            J.ShoulderLeft,
            J.ElbowLeft,
            J.WristLeft,
            J.HandLeft,
            J.HandTipLeft,
            J.ThumbLeft,
            c.hand_l,
        ),
        (
            -1.0,
            J.ShoulderRight,
            J.ElbowRight,
            J.WristRight,
            J.HandRight,
            J.HandTipRight,
            J.ThumbRight,
            c.hand_r,
        ),
    )
    for side, sh, el, wr, ha, tip, th, target in arm_sides:
        X[:, sh] = X[:, J.SpineShoulder] + _apply(
            R_torso, (side * b.shoulder_half_width, -0.025 * b.height_m, -0.01)
        )
        hint = _apply(R_torso, (side * 0.6, -0.6, -0.55))  # elbows bend out, down and back
        X[:, el], X[:, wr] = two_bone_ik(
            X[:, sh], X[:, sh] + _apply(R_torso, target), b.upper_arm, b.forearm, hint
        )
        fore = _unit(X[:, wr] - X[:, el])
        X[:, ha] = X[:, wr] + 0.045 * b.height_m * fore
        X[:, tip] = X[:, ha] + 0.040 * b.height_m * fore
        palm_out = _unit(np.cross(fore, _apply(R_torso, (0.0, 0.0, 1.0))) * side)
        # The thumb: a fixed length from the wrist, between the forearm and the palm's front.
        thumb_dir = _unit(fore + _unit(_apply(R_torso, (0.0, 0.0, 1.0)) - 0.3 * palm_out))
        X[:, th] = X[:, wr] + 0.035 * b.height_m * thumb_dir

    leg_sides = (
        (+1.0, J.HipLeft, J.KneeLeft, J.AnkleLeft, J.FootLeft, c.ankle_l),
        (-1.0, J.HipRight, J.KneeRight, J.AnkleRight, J.FootRight, c.ankle_r),
    )
    for side, hip, knee, ankle, foot, target in leg_sides:
        X[:, hip] = c.root + _apply(R_pelvis, (side * b.hip_half_width, -0.04 * b.height_m, 0.0))
        hint = _apply(R_pelvis, (side * 0.1, 0.0, 1.0))  # knees bend forward
        X[:, knee], X[:, ankle] = two_bone_ik(
            X[:, hip], X[:, hip] + _apply(R_pelvis, target), b.thigh, b.shank, hint
        )
        X[:, foot] = X[:, ankle] + _apply(R_pelvis, (side * 0.01, -0.035, 0.075 * b.height_m))
    return X
