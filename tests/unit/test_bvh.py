"""BVH reader, forward kinematics, and CMU -> Kinect retargeting."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from fusionkit.formats.bvh import BvhError, BvhMotion, parse_bvh, read_bvh
from fusionkit.sim.mocap import (
    CMU_CREDIT,
    CMU_UNIT_TO_METRES,
    MocapClip,
    mocap_clip_from_bvh,
    resample,
    retarget_to_kinect,
)
from fusionkit.skeleton import BONES, JOINT_COUNT, JointType, bone_lengths, to_absolute, to_relative

J = JointType
UP = np.array([0.0, 1.0, 0.0])


def rx(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# A root with a non-zero OFFSET and a child with a different rotation order, plus an End Site.
TWO_JOINTS = """\
HIERARCHY
ROOT Root
{
  OFFSET 0.5 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Child
  {
    OFFSET 0 2 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 1 0 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0 0 0 0 0 0 0 0 0
1 2 3 90 90 0 0 0 0
1 2 3 30 40 50 60 70 80
"""


def _two_joint_expected(frame: list[float]) -> np.ndarray:
    tx, ty, tz, z, x, y, cx, cy, cz = frame
    root_r = rz(z) @ rx(x) @ ry(y)  # "Zrotation Xrotation Yrotation"
    child_r = rx(cx) @ ry(cy) @ rz(cz)  # "Xrotation Yrotation Zrotation"
    root = np.array([0.5 + tx, ty, tz])
    child = root + root_r @ [0, 2, 0]
    end = child + root_r @ child_r @ [1, 0, 0]
    return np.stack([root, child, end])


class TestParseHandMade:
    def test_structure(self):
        m = parse_bvh(TWO_JOINTS)
        assert m.names == ("Root", "Child")
        assert m.parents.tolist() == [-1, 0]
        np.testing.assert_array_equal(m.offsets, [[0.5, 0, 0], [0, 2, 0]])
        assert m.channels[0][3:] == ("Zrotation", "Xrotation", "Yrotation")
        assert m.channels[1] == ("Xrotation", "Yrotation", "Zrotation")
        assert m.motion.shape == (3, 9)
        assert m.n_frames == 3 and m.frame_time == pytest.approx(0.04)
        assert m.end_site_names == ("Child_End",)
        assert m.end_site_parents.tolist() == [1]
        assert m.index("Child_End") == 2

    def test_fk_known_rotation(self):
        m = parse_bvh(TWO_JOINTS)
        p = m.global_positions(end_sites=True)
        assert p.shape == (3, 3, 3)
        # Frame 1 by hand: Rz(90) Rx(90) maps the child offset (0, 2, 0) to (0, 0, 2), and the end
        # site's (1, 0, 0) to (0, 1, 0). (The other order, Rx Rz, would give (-2, 0, 0).)
        np.testing.assert_allclose(p[1], [[1.5, 2, 3], [1.5, 2, 5], [1.5, 3, 5]], atol=1e-12)
        for f, frame in enumerate(m.motion):
            np.testing.assert_allclose(p[f], _two_joint_expected(frame.tolist()), atol=1e-12)

    def test_scale_and_without_end_sites(self):
        m = parse_bvh(TWO_JOINTS)
        p = m.global_positions(scale=0.1)
        assert p.shape == (3, 2, 3)
        np.testing.assert_allclose(p, m.global_positions(end_sites=True)[:, :2] * 0.1)

    def test_frozen_and_read_only(self):
        m = parse_bvh(TWO_JOINTS)
        with pytest.raises(dataclasses.FrozenInstanceError):
            m.frame_time = 1.0
        with pytest.raises(ValueError):
            m.motion[0, 0] = 1.0


def _broken(old: str, new: str) -> str:
    assert old in TWO_JOINTS
    return TWO_JOINTS.replace(old, new, 1)


MALFORMED = {
    "missing MOTION": (TWO_JOINTS.split("MOTION")[0], 15, "missing MOTION"),
    "channel count": (_broken("1 2 3 90 90 0 0 0 0", "1 2 3 90 90 0 0 0"), 20, "has 8 values"),
    "non-numeric": (_broken("1 2 3 30 40", "1 2 3 30 abc"), 21, "non-numeric value 'abc'"),
    "unknown channel": (
        _broken("Xrotation Yrotation Z", "Xrotation Wrotation Z"),
        9,
        "'Wrotation'",
    ),
    "frames mismatch": (_broken("Frames: 3", "Frames: 4"), 17, "'Frames: 4' but 3 frame lines"),
    "bad offset": (_broken("OFFSET 0 2 0", "OFFSET 0 two 0"), 8, "non-numeric value 'two'"),
    "bad frame time": (_broken("Frame Time: 0.04", "Frame Time: fast"), 18, "frame time"),
    "no End Site brace": (_broken("End Site\n    {", "End Site\n    ("), 11, "expected '{'"),
}


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_malformed_raises_naming_the_line(case):
    text, line, fragment = MALFORMED[case]
    with pytest.raises(BvhError) as err:
        parse_bvh(text, source="bad.bvh")
    assert re.search(rf"\bbad\.bvh, line {line}:", str(err.value)), str(err.value)
    assert fragment in str(err.value)
    assert isinstance(err.value, ValueError)


# --- the real CMU file ----------------------------------------------------------------------


@pytest.fixture
def cmu_path(shared_data):
    path = shared_data / "cmu_mocap" / "01_01.bvh"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture
def cmu_motion(cmu_path) -> BvhMotion:
    return read_bvh(cmu_path)


@pytest.fixture
def cmu_clip(cmu_motion) -> MocapClip:
    return mocap_clip_from_bvh(cmu_motion)


def test_cmu_file_header(cmu_motion, cmu_path):
    m = cmu_motion
    assert m.n_frames == 2752
    assert m.frame_time == pytest.approx(1 / 120, rel=1e-4)
    assert m.n_joints == 31 and m.names[0] == "Hips" and m.parents[0] == -1
    assert m.motion.shape == (2752, 6 + 3 * 30)
    assert len(m.end_site_names) == 7
    assert m.source == str(cmu_path)
    assert abs(CMU_UNIT_TO_METRES - 0.056444) < 1e-6  # 1 unit = 1/0.45 inch


def test_cmu_rigid_skeleton(cmu_motion):
    """FK keeps every parent-child distance fixed: the BVH skeleton is rigid."""
    p = cmu_motion.global_positions(scale=CMU_UNIT_TO_METRES)
    child = np.arange(1, cmu_motion.n_joints)
    lengths = np.linalg.norm(p[:, child] - p[:, cmu_motion.parents[child]], axis=-1)
    expected = np.linalg.norm(cmu_motion.offsets[child], axis=-1) * CMU_UNIT_TO_METRES
    np.testing.assert_allclose(lengths, np.broadcast_to(expected, lengths.shape), atol=1e-9)


def test_cmu_is_y_up(cmu_motion):
    p = cmu_motion.global_positions()
    head, hips = p[:, cmu_motion.index("Head")], p[:, cmu_motion.index("Hips")]
    toe = p[:, cmu_motion.index("LeftToeBase")]
    assert np.all(head[:, 1] > hips[:, 1]) and np.all(hips[:, 1] > toe[:, 1])


def test_retarget_heights_at_rest(cmu_clip):
    p = cmu_clip.positions
    assert p.shape == (2752, JOINT_COUNT, 3)
    rest = p[0]  # frame 0 of 01_01 is the rest (T) pose
    # CMU's head bone ends about 10 cm above the neck, so Kinect Head (its end) is ~1.50 m for
    # subject 01; the CMU torso is short for its legs.
    assert 1.45 < rest[J.Head, 1] < 1.9
    assert 0.85 < rest[J.SpineBase, 1] < 1.1
    feet = [J.AnkleLeft, J.AnkleRight, J.FootLeft, J.FootRight]
    assert np.all(rest[feet, 1] < 0.1)
    assert p[:, feet, 1].min() == pytest.approx(0.0, abs=1e-12)
    chain = [J.Head, J.Neck, J.SpineShoulder, J.SpineMid, J.SpineBase, J.HipLeft, J.KneeLeft]
    assert np.all(np.diff(rest[chain, 1]) < 0), "heights must fall from head to knee"
    assert np.all(rest[[J.KneeLeft, J.KneeRight], 1] > rest[[J.AnkleLeft, J.AnkleRight], 1])


def test_retarget_recentred_and_credited(cmu_clip, cmu_motion):
    np.testing.assert_allclose(cmu_clip.positions[:, J.SpineBase][:, [0, 2]].mean(0), 0, atol=1e-9)
    assert cmu_clip.credit == CMU_CREDIT and "NSF EIA-0196217" in cmu_clip.credit
    assert cmu_clip.frame_time_s == pytest.approx(1 / 120, rel=1e-4)
    raw = retarget_to_kinect(cmu_motion, CMU_UNIT_TO_METRES)
    offset = cmu_clip.positions - raw
    np.testing.assert_allclose(offset, np.broadcast_to(offset[0, 0], offset.shape), atol=1e-9)
    kept = mocap_clip_from_bvh(cmu_motion, floor=False, recentre=False)
    np.testing.assert_allclose(kept.positions, raw)


LIMB_BONES = [
    (J.ShoulderLeft, J.ElbowLeft),
    (J.ElbowLeft, J.WristLeft),
    (J.WristLeft, J.HandLeft),
    (J.HandLeft, J.HandTipLeft),
    (J.WristLeft, J.ThumbLeft),
    (J.HipLeft, J.KneeLeft),
    (J.KneeLeft, J.AnkleLeft),
    (J.AnkleLeft, J.FootLeft),
]
LIMB_BONES += [
    (J[a.name.replace("Left", "Right")], J[b.name.replace("Left", "Right")]) for a, b in LIMB_BONES
]


def test_retarget_limb_bones_constant(cmu_clip):
    lengths = bone_lengths(cmu_clip.positions)  # (F, 24) in BONES order
    for parent, child in LIMB_BONES:
        length = lengths[:, BONES.index((int(parent), int(child)))]
        cv = length.std() / length.mean()
        assert cv < 0.01, f"{parent.name}->{child.name}: coefficient of variation {cv:.4f}"


def test_retarget_kinect_hierarchy(cmu_clip):
    p = cmu_clip.positions
    lengths = bone_lengths(p)
    assert np.all(lengths > 0.02), "no Kinect bone may collapse onto its parent"
    assert np.all(lengths < 0.5)
    np.testing.assert_allclose(to_absolute(to_relative(p)), p, atol=1e-12)
    # Upper arm 0.28-0.30 m, thigh and shank ~0.40-0.42 m for this subject (ASF units * 0.0564).
    mean = lengths.mean(0)
    assert 0.25 < mean[BONES.index((J.ShoulderLeft, J.ElbowLeft))] < 0.35
    assert 0.35 < mean[BONES.index((J.KneeLeft, J.AnkleLeft))] < 0.5


def test_retarget_left_is_persons_left(cmu_clip):
    """Facing from the feet (ankle -> foot), label-free: left = up x facing, Y up right-handed."""
    p = cmu_clip.positions
    facing = p[:, J.FootLeft] - p[:, J.AnkleLeft] + p[:, J.FootRight] - p[:, J.AnkleRight]
    facing[:, 1] = 0.0
    facing /= np.linalg.norm(facing, axis=1, keepdims=True)
    left = np.cross(UP, facing)
    heading = np.degrees(np.arctan2(facing[:, 0], facing[:, 2]))
    assert np.ptp(np.unwrap(heading, period=360)) > 150, "01_01 turns around: both headings seen"
    for a, b in [(J.HipLeft, J.HipRight), (J.ShoulderLeft, J.ShoulderRight)]:
        side = np.einsum("fi,fi->f", p[:, a] - p[:, b], left)
        assert np.all(side > 0), f"{a.name} is right of {b.name} in {np.sum(side <= 0)} frames"


def test_retarget_missing_joint_raises(cmu_motion):
    renamed = dataclasses.replace(
        cmu_motion, names=tuple("Skull" if n == "Head" else n for n in cmu_motion.names)
    )
    with pytest.raises(ValueError, match="'Head'"):
        retarget_to_kinect(renamed, CMU_UNIT_TO_METRES)


def test_resample(cmu_clip):
    half = resample(cmu_clip, 60.0)
    assert half.frame_time_s == pytest.approx(1 / 60)
    assert half.n_frames == 1376  # frames 0, 2, ..., 2750
    np.testing.assert_allclose(half.positions[10], cmu_clip.positions[20], atol=1e-6)
    assert half.source == cmu_clip.source and half.credit == cmu_clip.credit
    # 240 Hz: every odd frame is the midpoint of its neighbours (120 Hz clip frame time .0083333).
    double = resample(cmu_clip, 1 / (cmu_clip.frame_time_s / 2))
    np.testing.assert_allclose(
        double.positions[7], (cmu_clip.positions[3] + cmu_clip.positions[4]) / 2, atol=1e-9
    )
    assert double.times_s[-1] == pytest.approx(cmu_clip.times_s[-1])
    with pytest.raises(ValueError):
        resample(cmu_clip, 0.0)


def test_resample_hand_made():
    pos = np.zeros((3, JOINT_COUNT, 3))
    pos[:, :, 0] = np.array([0.0, 1.0, 3.0])[:, None]  # x = 0, 1, 3 at t = 0, 0.1, 0.2 s
    clip = MocapClip(pos, 0.1, "hand", "")
    out = resample(clip, 40.0)  # t = 0, .025, ..., .2
    np.testing.assert_allclose(out.times_s, np.arange(9) * 0.025)
    np.testing.assert_allclose(out.positions[:, 0, 0], [0, 0.25, 0.5, 0.75, 1, 1.5, 2, 2.5, 3])
    single = resample(MocapClip(pos[:1], 0.1, "one"), 30.0)
    assert single.n_frames == 1
