"""The BVH writer against the BVH reader: a moving skeleton survives the round trip, known poses
give the rotations they should, and what cannot be reproduced (bone lengths that vary) is
held to what the module promises (bone directions exact)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.export.bvh_writer import (
    FRAMES_FIELD_WIDTH,
    REST_DIRECTIONS,
    BvhEncoder,
    KinectBvhSkeleton,
    bvh_header,
    bvh_text,
    estimate_bone_lengths,
    frames_field,
    frames_field_offset,
    motion_lines,
)
from fusionkit.formats.bvh import BvhError, parse_bvh
from fusionkit.sim.body import DEFAULT_BUILDS, forward_kinematics
from fusionkit.sim.mocap import load_clip
from fusionkit.sim.motion import MotionGenerator
from fusionkit.skeleton import BONES, JOINT_COUNT, PARENTS, ROOT, JointType, to_absolute

J = JointType
RATE_HZ = 30.0


@pytest.fixture(scope="module")
def sim_motion() -> np.ndarray:
    """20 s of natural movement (walks, turns, pointing, squats, jumps) of one build, 30 Hz."""
    gen = MotionGenerator("natural", DEFAULT_BUILDS[3], np.random.default_rng(7), fs=RATE_HZ)
    return forward_kinematics(DEFAULT_BUILDS[3], gen.take(int(20 * RATE_HZ)))


def _round_trip(X: np.ndarray, frame_time: float = 1 / RATE_HZ) -> np.ndarray:
    text = bvh_text(X, frame_time)
    motion = parse_bvh(text)
    skeleton = KinectBvhSkeleton(estimate_bone_lengths(X))
    assert motion.names == skeleton.names
    assert motion.n_frames == len(X)
    assert motion.frame_time == pytest.approx(frame_time, rel=1e-7)
    return motion.global_positions()[:, skeleton.kinect_index]


def test_moving_skeleton_round_trip_within_1mm(sim_motion):
    P = _round_trip(sim_motion)
    err = np.linalg.norm(P - sim_motion, axis=-1)
    assert err.max() < 1e-3, f"max {err.max() * 1e3:.3f} mm at joint {err.max(0).argmax()}"
    # the motion really moves: the root travels and the arms swing
    assert np.ptp(sim_motion[:, ROOT], axis=0).max() > 0.5


def test_root_channels_and_euler_order(sim_motion):
    skeleton = KinectBvhSkeleton(estimate_bone_lengths(sim_motion))
    motion = parse_bvh(bvh_text(sim_motion, 1 / RATE_HZ))
    assert motion.channels[0] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Xrotation",
        "Yrotation",
    )
    assert all(c == ("Zrotation", "Xrotation", "Yrotation") for c in motion.channels[1:])
    assert np.abs(motion.offsets[0]).max() == 0  # the root's position channels are absolute
    np.testing.assert_allclose(motion.motion[:, :3], sim_motion[:, ROOT], atol=1e-5)
    # each Kinect joint's offset is the user's bone length along its rest direction
    for j in range(JOINT_COUNT):
        if j != ROOT:
            offset = motion.offsets[skeleton.kinect_index[j]]
            np.testing.assert_allclose(np.linalg.norm(offset), skeleton.bone_lengths[j], atol=1e-5)


def test_bone_lengths_are_the_users(sim_motion):
    b = DEFAULT_BUILDS[3]
    L = estimate_bone_lengths(sim_motion)
    assert L[J.KneeLeft] == pytest.approx(b.thigh, abs=1e-9)
    assert L[J.AnkleRight] == pytest.approx(b.shank, abs=1e-9)
    assert L[J.ElbowLeft] == pytest.approx(b.upper_arm, abs=1e-9)
    # a few wild frames do not move the median; a bone never seen takes the default
    noisy = sim_motion.copy()
    noisy[:5, J.HandLeft] += 0.5
    noisy[:, J.ThumbRight] = np.nan
    L2 = estimate_bone_lengths(noisy)
    assert L2[J.HandLeft] == pytest.approx(L[J.HandLeft], abs=2e-3)
    assert L2[J.ThumbRight] > 0 and np.isfinite(L2).all()


def _t_pose(facing_camera: bool = False) -> np.ndarray:
    """A T-pose of default bone lengths, facing +z (the rest pose) or the camera (-z)."""
    from fusionkit.export.bvh_writer import DEFAULT_BONE_LENGTHS

    rel = DEFAULT_BONE_LENGTHS[:, None] * REST_DIRECTIONS
    rel[ROOT] = (0.2, 1.0, 2.5)
    X = to_absolute(rel)
    if facing_camera:  # turn 180 degrees about the vertical through the root
        X = (X - X[ROOT]) * (-1, 1, -1) + X[ROOT]
    return X


def _angles(X: np.ndarray) -> dict[str, np.ndarray]:
    """Each BVH joint's (Z, X, Y) angles for one pose."""
    skeleton = KinectBvhSkeleton(estimate_bone_lengths(X[None]))
    row = BvhEncoder(skeleton).encode(X)[0]
    return {n: row[3 + 3 * i : 6 + 3 * i] for i, n in enumerate(skeleton.names)}


def test_t_pose_is_the_rest_pose():
    for name, zxy in _angles(_t_pose()).items():
        np.testing.assert_allclose(zxy, 0, atol=1e-6, err_msg=name)
    turned = _angles(_t_pose(facing_camera=True))
    z, x, y = turned.pop("SpineBase")
    assert Rotation.from_euler("ZXY", [z, x, y], degrees=True).magnitude() == pytest.approx(np.pi)
    np.testing.assert_allclose(
        Rotation.from_euler("ZXY", [z, x, y], degrees=True).as_matrix(),
        np.diag([-1.0, 1.0, -1.0]),
        atol=1e-9,
    )
    for name, zxy in turned.items():
        np.testing.assert_allclose(zxy, 0, atol=1e-6, err_msg=name)


def _raise_left_arm(X: np.ndarray, direction) -> np.ndarray:
    """The left arm from the shoulder (elbow, wrist, hand, tip, thumb) turned rigidly so that the
    upper arm points along ``direction``."""
    X = X.copy()
    sh = X[J.ShoulderLeft]
    R = Rotation.align_vectors([direction], [X[J.ElbowLeft] - sh])[0]
    for j in (J.ElbowLeft, J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft):
        X[j] = sh + R.apply(X[j] - sh)
    return X


def test_raised_arm_rotations():
    up = _angles(_raise_left_arm(_t_pose(), (0, 1, 0)))
    # +x onto +y: 90 degrees about z, the rest of the arm follows unrotated
    np.testing.assert_allclose(up["ShoulderLeft"], (90, 0, 0), atol=1e-6)
    for name in ("ElbowLeft", "WristLeft", "HandLeft", "ShoulderRight", "SpineBase"):
        np.testing.assert_allclose(up[name], 0, atol=1e-6, err_msg=name)
    forward = _angles(_raise_left_arm(_t_pose(), (0, 0, 1)))
    # +x onto +z: -90 degrees about y
    np.testing.assert_allclose(forward["ShoulderLeft"], (0, 0, -90), atol=1e-6)
    down = _angles(_raise_left_arm(_t_pose(), (0, -1, 0)))
    np.testing.assert_allclose(down["ShoulderLeft"], (-90, 0, 0), atol=1e-6)


def test_varying_bone_lengths_keep_every_bone_direction():
    """CMU motion retargeted to the Kinect joints: bone lengths vary by centimetres, which fixed
    offsets cannot follow, but every bone still points where the fused one does."""
    clip = load_clip()
    X = clip.positions[::8][:200]
    P = _round_trip(X, clip.frame_time_s * 8)
    for parent, child in BONES:
        a = X[:, child] - X[:, parent]
        b = P[:, child] - P[:, parent]
        cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.01, J(child).name
    np.testing.assert_allclose(P[:, ROOT], X[:, ROOT], atol=1e-5)


def test_missing_joints_hold_the_previous_rotation(sim_motion):
    X = sim_motion[:60].copy()
    X[30:40, J.ElbowLeft] = np.nan  # no elbow: the shoulder and elbow bones hold
    X[35, ROOT] = np.nan
    skeleton = KinectBvhSkeleton(estimate_bone_lengths(X))
    enc = BvhEncoder(skeleton)
    rows = enc.encode(X)
    assert np.isfinite(rows).all()
    # shoulder and elbow bones for 10 frames; the root's frame and both hip branches once
    assert enc.held == 2 * 10 + 3 and enc.root_held == 1
    i = skeleton.names.index("ShoulderLeft")
    cols = slice(3 + 3 * i, 6 + 3 * i)
    np.testing.assert_array_equal(rows[30:40, cols], np.repeat(rows[29:30, cols], 10, axis=0))
    np.testing.assert_array_equal(rows[35, :3], rows[34, :3])
    # encoding in pieces gives the same rows as in one go (state carried between calls)
    enc2 = BvhEncoder(skeleton)
    pieces = np.concatenate([enc2.encode(X[:33]), enc2.encode(X[33:])])
    np.testing.assert_allclose(pieces, rows, atol=1e-9)


def test_angles_are_continuous_through_turns(sim_motion):
    skeleton = KinectBvhSkeleton(estimate_bone_lengths(sim_motion))
    rows = BvhEncoder(skeleton).encode(sim_motion)
    assert np.abs(np.diff(rows[:, 3:], axis=0)).max() < 180


def test_frames_field_rewritten_in_place():
    X = _t_pose()[None].repeat(3, axis=0)
    skeleton = KinectBvhSkeleton(estimate_bone_lengths(X))
    header = bvh_header(skeleton, 1 / RATE_HZ)
    at = frames_field_offset(header)
    assert header[at : at + FRAMES_FIELD_WIDTH] == frames_field(0)
    text = header + motion_lines(BvhEncoder(skeleton).encode(X))
    with pytest.raises(BvhError, match="Frames: 0"):
        parse_bvh(text)
    fixed = text[:at] + frames_field(3) + text[at + FRAMES_FIELD_WIDTH :]
    assert parse_bvh(fixed).n_frames == 3
    with pytest.raises(ValueError, match="does not fit"):
        frames_field(10**FRAMES_FIELD_WIDTH)
    with pytest.raises(ValueError, match="frame_time_s"):
        bvh_header(skeleton, 0.0)


def test_hierarchy_is_the_kinect_tree_plus_branches():
    skeleton = KinectBvhSkeleton(np.full(JOINT_COUNT, 0.1))
    names = skeleton.names
    assert len(names) == JOINT_COUNT + 6
    assert set(JointType.__members__) <= set(names)
    for j in range(JOINT_COUNT):  # every Kinect joint's BVH ancestors hold its Kinect parent
        if j == ROOT:
            continue
        node = skeleton.kinect_index[j]
        parent = names[skeleton.parents[node]]
        assert parent == J(PARENTS[j]).name or parent == f"{J(PARENTS[j]).name}_{J(j).name}"
    # branch joints sit at their parent (zero offset)
    for i, n in enumerate(names):
        if "_" in n:
            assert not skeleton.offsets[i].any()
