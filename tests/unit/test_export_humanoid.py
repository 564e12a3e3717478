"""The Kinect -> Unity humanoid conversion: T-pose, raised limbs, heading, missing joints."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.export.humanoid import (
    BONE_NAMES,
    BONES,
    T_POSE,
    humanoid_pose,
    kinect_to_unity,
    unity_to_kinect,
)
from fusionkit.skeleton import JOINT_COUNT, PARENTS, JointType

J = JointType
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
#: Where the test person stands: 2.5 m in front of the sensor (Unity z = -2.5).
STAND = np.array([0.3, -0.9, -2.5])


def _descendants(joint: int) -> list[int]:
    """The joint and every joint below it in the Kinect tree."""
    out, frontier = [joint], [joint]
    while frontier:
        frontier = [c for c in range(JOINT_COUNT) if PARENTS[c] in frontier]
        out += frontier
    return out


def _kinect(unity: np.ndarray, heading_deg: float = 0.0) -> np.ndarray:
    """A skeleton given in Unity avatar space (facing +z), turned by ``heading_deg`` about the
    vertical, placed at STAND, as the sensor sees it (Kinect camera space)."""
    turn = Rotation.from_euler("y", heading_deg, degrees=True)
    return unity_to_kinect(turn.apply(np.array(unity)) + STAND)  # (scipy: no read-only input)


def _rotate_limb(rotation: Rotation, pivot: int) -> np.ndarray:
    """The T-pose with the limb below ``pivot`` turned rigidly by ``rotation`` about it."""
    p = T_POSE.copy()
    below = _descendants(pivot)[1:]
    p[below] = rotation.apply(p[below] - p[pivot]) + p[pivot]
    return p


def _angle_axis(q: np.ndarray) -> tuple[float, np.ndarray]:
    rv = Rotation.from_quat(q).as_rotvec()
    angle = float(np.linalg.norm(rv))
    return np.degrees(angle), rv / angle if angle > 0 else rv


def _assert_identity_except(pose, bones: set[str], atol: float = 1e-9) -> None:
    for name in BONE_NAMES:
        if name not in bones:
            assert np.allclose(pose.rotation(name), IDENTITY, atol=atol), name


def test_the_axis_flip_is_its_own_inverse_and_turns_z():
    p = np.array([[0.1, 0.2, 2.5]])
    assert np.allclose(kinect_to_unity(p), [[0.1, 0.2, -2.5]])
    assert np.allclose(unity_to_kinect(kinect_to_unity(p)), p)


def test_a_t_pose_facing_the_sensor_gives_identity_everywhere():
    pose = humanoid_pose(_kinect(T_POSE))
    assert pose is not None
    assert pose.measured.all()
    _assert_identity_except(pose, set())
    # the root is the person's SpineBase in Unity space; a child bone its T-pose offset
    assert np.allclose(pose.position("Hips"), T_POSE[J.SpineBase] + STAND)
    assert np.allclose(pose.position("LeftLowerArm"), T_POSE[J.ElbowLeft] - T_POSE[J.ShoulderLeft])


@pytest.mark.parametrize("heading", [90.0, -35.0, 180.0])
def test_a_turned_t_pose_turns_only_the_hips_about_the_vertical(heading):
    pose = humanoid_pose(_kinect(T_POSE, heading))
    angle, axis = _angle_axis(pose.rotation("Hips"))
    assert angle == pytest.approx(abs(heading), abs=1e-6)
    assert np.allclose(axis, [0, np.sign(heading), 0], atol=1e-6)
    _assert_identity_except(pose, {"Hips"})


# (bone, pivot joint, rotation in Unity axes, expected axis): raising an arm sideways turns
# about the forward axis (z), forward about the vertical (y); a leg forward about x.
RAISES = [
    ("LeftUpperArm", J.ShoulderLeft, "z", -90.0, "up"),
    ("RightUpperArm", J.ShoulderRight, "z", 90.0, "up"),
    ("LeftUpperArm", J.ShoulderLeft, "y", 90.0, "forward"),
    ("RightUpperArm", J.ShoulderRight, "y", -90.0, "forward"),
    ("LeftUpperArm", J.ShoulderLeft, "z", 90.0, "down"),
    ("LeftUpperLeg", J.HipLeft, "x", -90.0, "forward"),
    ("RightLowerLeg", J.KneeRight, "x", 90.0, "back"),
]


@pytest.mark.parametrize(("bone", "pivot", "axis", "degrees", "where"), RAISES)
@pytest.mark.parametrize("heading", [0.0, 60.0])
def test_a_limb_raised_90_degrees_turns_that_bone_alone(bone, pivot, axis, degrees, where, heading):
    turn = Rotation.from_euler(axis, degrees, degrees=True)
    pose = humanoid_pose(_kinect(_rotate_limb(turn, pivot), heading))
    angle, got_axis = _angle_axis(pose.rotation(bone))
    assert angle == pytest.approx(90.0, abs=1e-6), where
    expected = np.zeros(3)
    expected["xyz".index(axis)] = np.sign(degrees)
    assert np.allclose(got_axis, expected, atol=1e-6), (where, got_axis)
    _assert_identity_except(pose, {bone, "Hips"})
    # the limb's pose does not depend on where the person faces
    assert np.allclose(Rotation.from_quat(pose.rotation("Hips")).magnitude(), np.radians(heading))


def test_a_turned_forearm_with_its_thumb_turns_the_hand_roll_not_the_fingers():
    """Pronation: the hand (and thumb) turn about the forearm axis; the palm roll is measured
    from the thumb, the fingers keep the hand's frame."""
    turn = Rotation.from_euler("x", 40.0, degrees=True)  # about the left forearm's axis (-x)
    pose = humanoid_pose(_kinect(_rotate_limb(turn, J.WristLeft)))
    angle, axis = _angle_axis(pose.rotation("LeftHand"))
    assert angle == pytest.approx(40.0, abs=1e-6)
    assert np.allclose(axis, [1, 0, 0], atol=1e-6)
    _assert_identity_except(pose, {"LeftHand"})


def test_a_curled_hand_tip_bends_the_four_fingers():
    p = T_POSE.copy()
    p[J.HandTipLeft] = p[J.HandLeft] + Rotation.from_euler("z", 60.0, degrees=True).apply(
        p[J.HandTipLeft] - p[J.HandLeft]
    )
    pose = humanoid_pose(_kinect(p))
    fingers = {f"Left{f}Proximal" for f in ("Index", "Middle", "Ring", "Little")}
    for name in fingers:
        assert _angle_axis(pose.rotation(name))[0] == pytest.approx(60.0, abs=1e-6)
    _assert_identity_except(pose, fingers)


def _bend(pivot: int, towards, degrees: float) -> np.ndarray:
    """The T-pose with the limb below ``pivot`` bent rigidly by ``degrees`` from its T-pose
    direction towards the unit direction ``towards`` (Unity axes)."""
    p = T_POSE.copy()
    child = next(c for c in range(JOINT_COUNT) if PARENTS[c] == pivot)
    aim = (p[child] - p[pivot]) / np.linalg.norm(p[child] - p[pivot])
    axis = np.cross(aim, towards)
    return _rotate_limb(
        Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)), pivot
    )


def _rotvec_deg(pose, bone: str) -> np.ndarray:
    return np.degrees(Rotation.from_quat(pose.rotation(bone)).as_rotvec())


def test_an_elbow_bent_forward_is_a_hinge_of_the_lower_arm_alone():
    pose = humanoid_pose(_kinect(_bend(J.ElbowLeft, [0, 0, 1], 90.0)))
    assert _rotvec_deg(pose, "LeftLowerArm") == pytest.approx([0, 90, 0], abs=1e-6)
    _assert_identity_except(pose, {"LeftLowerArm"})
    pose = humanoid_pose(_kinect(_bend(J.ElbowRight, [0, 0, 1], 90.0)))
    assert _rotvec_deg(pose, "RightLowerArm") == pytest.approx([0, -90, 0], abs=1e-6)
    _assert_identity_except(pose, {"RightLowerArm"})


def test_a_knee_bent_back_is_a_hinge_of_the_lower_leg_alone():
    pose = humanoid_pose(_kinect(_bend(J.KneeLeft, [0, 0, -1], 70.0)))
    assert _rotvec_deg(pose, "LeftLowerLeg") == pytest.approx([70, 0, 0], abs=1e-6)
    _assert_identity_except(pose, {"LeftLowerLeg"})


def test_the_elbows_bend_plane_sets_the_upper_arms_roll():
    """The forearm bent down instead of forward: the upper arm has rolled 90 degrees about its
    own axis, and the elbow is still a hinge about the same local axis."""
    pose = humanoid_pose(_kinect(_bend(J.ElbowLeft, [0, -1, 0], 90.0), 40.0))
    assert _rotvec_deg(pose, "LeftUpperArm") == pytest.approx([90, 0, 0], abs=1e-6)
    assert _rotvec_deg(pose, "LeftLowerArm") == pytest.approx([0, 90, 0], abs=1e-6)
    # the hand, carried rigidly, turns back about its own (local x) axis
    angle, axis = _angle_axis(pose.rotation("LeftHand"))
    assert angle == pytest.approx(90.0, abs=1e-6) and abs(axis[0]) == pytest.approx(1.0)
    _assert_identity_except(pose, {"Hips", "LeftUpperArm", "LeftLowerArm", "LeftHand"})


def test_the_roll_fades_in_smoothly_as_the_elbow_bends():
    """Bent down by 0..60 degrees: no roll while nearly straight (10 degrees), all of it from
    30, continuous and monotone between."""
    rolls = []
    for bend in np.arange(0.0, 61.0, 1.0):
        pose = humanoid_pose(_kinect(_bend(J.ElbowLeft, [0, -1, 0], bend)))
        rolls.append(_rotvec_deg(pose, "LeftUpperArm")[0])
    rolls = np.array(rolls)
    assert np.allclose(rolls[:11], 0.0, atol=1e-6)
    assert np.allclose(rolls[30:], 90.0, atol=1e-6)
    assert (np.diff(rolls) >= -1e-9).all() and np.diff(rolls).max() < 12.0


def _errors(cm: float = 0.5, **joints: float) -> np.ndarray:
    """(25,) predicted errors: ``cm`` everywhere, and the named joints' own."""
    e = np.full(JOINT_COUNT, cm)
    for name, value in joints.items():
        e[J[name]] = value
    return e


def test_small_predicted_errors_change_nothing():
    p = _kinect(_bend(J.ElbowLeft, [0, -1, 0], 90.0), 30.0)
    exact, with_errors = humanoid_pose(p), humanoid_pose(p, _errors(0.3))
    assert np.allclose(exact.local_rotations, with_errors.local_rotations)


def test_an_uncertain_thumb_leaves_the_palm_in_line_with_the_forearm():
    turn = Rotation.from_euler("x", 40.0, degrees=True)  # pronation, as above
    p = _kinect(_rotate_limb(turn, J.WristLeft))
    sure = humanoid_pose(p, _errors(0.3))
    assert _angle_axis(sure.rotation("LeftHand"))[0] == pytest.approx(40.0, abs=1e-6)
    unsure = humanoid_pose(p, _errors(0.3, ThumbLeft=6.0))
    _assert_identity_except(unsure, set())


def test_uncertain_hand_joints_keep_the_fingers_straight_and_fade_smoothly():
    p = T_POSE.copy()
    p[J.HandTipLeft] = p[J.HandLeft] + Rotation.from_euler("z", 60.0, degrees=True).apply(
        p[J.HandTipLeft] - p[J.HandLeft]
    )
    curls = []
    for cm in np.arange(0.0, 6.01, 0.25):
        pose = humanoid_pose(_kinect(p), _errors(0.3, HandTipLeft=cm))
        curls.append(_angle_axis(pose.rotation("LeftMiddleProximal"))[0])
    curls = np.array(curls)
    assert curls[0] == pytest.approx(60.0, abs=1e-6) and curls[-1] == pytest.approx(0.0, abs=1e-6)
    assert (np.diff(curls) <= 1e-9).all() and -np.diff(curls).max() < 10.0


def test_uncertain_joints_never_take_the_heading_away():
    pose = humanoid_pose(_kinect(T_POSE, 70.0), _errors(20.0))
    angle, axis = _angle_axis(pose.rotation("Hips"))
    assert angle == pytest.approx(70.0, abs=1e-6) and np.allclose(axis, [0, 1, 0])
    unknown = humanoid_pose(_kinect(T_POSE, 70.0), np.full(JOINT_COUNT, np.nan))
    assert np.allclose(
        unknown.local_rotations, humanoid_pose(_kinect(T_POSE, 70.0)).local_rotations
    )
    with pytest.raises(ValueError, match="errors_cm"):
        humanoid_pose(_kinect(T_POSE), np.zeros(3))


def _global_rotations(pose) -> list[Rotation]:
    out: list[Rotation] = []
    index = {b.name: i for i, b in enumerate(BONES)}
    for i, bone in enumerate(BONES):
        local = Rotation.from_quat(pose.local_rotations[i])
        out.append(local if bone.parent is None else out[index[bone.parent]] * local)
    return out


def test_random_poses_give_unit_quaternions_and_bones_that_point_where_the_joints_are():
    """Forward kinematics of the local rotations (heading included) points every aimed bone's
    T-pose direction along the observed one."""
    rng = np.random.default_rng(7)
    for _ in range(30):
        unity = T_POSE + rng.normal(0.0, 0.08, T_POSE.shape)
        kinect = _kinect(unity, rng.uniform(-180.0, 180.0))
        pose = humanoid_pose(kinect)
        q = pose.local_rotations
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
        assert (q[:, 3] >= 0).all()
        g = _global_rotations(pose)
        p = kinect_to_unity(kinect)
        for i, bone in enumerate(BONES):
            if bone.aim is None:
                continue
            got = g[i].apply(T_POSE[bone.aim] - T_POSE[bone.joint])
            d = p[bone.aim] - p[bone.joint]
            cos = got @ d / np.linalg.norm(got) / np.linalg.norm(d)
            assert cos == pytest.approx(1.0, abs=1e-9), bone.name


def test_missing_joints_never_give_a_nan():
    rng = np.random.default_rng(3)
    base = _kinect(T_POSE)
    for k in (1, 3, 8, 15, 24):
        for _ in range(10):
            p = base.copy()
            p[rng.choice(JOINT_COUNT, size=k, replace=False)] = np.nan
            pose = humanoid_pose(p)
            assert pose is not None
            assert np.isfinite(pose.local_rotations).all()
            assert np.isfinite(pose.local_positions).all()
            assert np.allclose(np.linalg.norm(pose.local_rotations, axis=1), 1.0)


def test_a_missing_elbow_leaves_the_arm_at_its_parents_rotation():
    p = _kinect(_rotate_limb(Rotation.from_euler("z", -90.0, degrees=True), J.ShoulderLeft))
    p[J.ElbowLeft] = np.nan
    pose = humanoid_pose(p)
    for name in ("LeftUpperArm", "LeftLowerArm"):
        assert not pose.measured[BONE_NAMES.index(name)]
        assert np.allclose(pose.rotation(name), IDENTITY)
    # the hand still aims where its own joints say: the whole 90 degrees, relative to identity
    assert _angle_axis(pose.rotation("LeftHand"))[0] == pytest.approx(90.0, abs=1e-6)
    # its offset falls back to the T-pose's
    assert np.allclose(pose.position("LeftLowerArm"), T_POSE[J.ElbowLeft] - T_POSE[J.ShoulderLeft])


def test_no_joint_at_all_gives_no_pose_and_a_wrong_shape_is_refused():
    assert humanoid_pose(np.full((JOINT_COUNT, 3), np.nan)) is None
    with pytest.raises(ValueError, match="positions"):
        humanoid_pose(np.zeros((20, 3)))
