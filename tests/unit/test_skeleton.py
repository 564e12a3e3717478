"""The Kinect v2 skeleton: joint ids, the kinematic tree, mirroring, absolute/relative views."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.skeleton import (
    BONES,
    JOINT_COUNT,
    JOINT_NAMES,
    LEFT_JOINTS,
    MIRROR,
    PARENTS,
    RIGHT_JOINTS,
    ROOT,
    TOPOLOGICAL_ORDER,
    JointType,
    bone_lengths,
    mirror_labels,
    to_absolute,
    to_relative,
)

J = JointType
MIDLINE = {"SpineBase", "SpineMid", "SpineShoulder", "Neck", "Head"}


def _random_skeletons(rng: np.random.Generator, shape=(7, 3)) -> np.ndarray:
    """Random absolute skeletons (*shape, 25, 3), metres, around a room-sized volume."""
    return rng.uniform(-3.0, 3.0, (*shape, JOINT_COUNT, 3))


# --- joint ids -------------------------------------------------------------------------------


def test_joint_ids_follow_the_sdk_enumeration():
    """Joint ids are the Kinect SDK 2.0 JointType values (0 = SpineBase ... 24 = ThumbRight)."""
    assert JOINT_COUNT == 25 == len(JOINT_NAMES)
    assert [int(j) for j in JointType] == list(range(25))
    expected = {
        "SpineBase": 0,
        "Neck": 2,
        "Head": 3,
        "WristLeft": 6,
        "HandRight": 11,
        "FootRight": 19,
        "SpineShoulder": 20,
        "HandTipLeft": 21,
        "ThumbRight": 24,
    }
    for name, idx in expected.items():
        assert JOINT_NAMES[idx] == name
        assert int(JointType[name]) == idx
    assert ROOT == int(J.SpineBase) == 0


# --- kinematic tree --------------------------------------------------------------------------


def test_parents_form_a_tree_rooted_at_spine_base_with_24_bones():
    """Exactly one root (SpineBase); every other joint reaches it without a cycle; 24 bones."""
    assert PARENTS.shape == (JOINT_COUNT,)
    assert np.flatnonzero(PARENTS < 0).tolist() == [int(J.SpineBase)]
    assert np.all((PARENTS >= -1) & (PARENTS < JOINT_COUNT))
    for j in range(JOINT_COUNT):
        seen, k = set(), j
        while k != ROOT:
            assert k not in seen, f"cycle through {JOINT_NAMES[k]}"
            seen.add(k)
            k = int(PARENTS[k])
        assert len(seen) < JOINT_COUNT
    assert len(BONES) == 24
    assert len({c for _, c in BONES}) == 24  # every non-root joint is a child exactly once
    assert all(int(PARENTS[c]) == p for p, c in BONES)
    assert [c for _, c in BONES] == sorted(c for _, c in BONES)  # ordered by child id


def test_parents_match_the_sdk_hierarchy():
    """Some links of the SDK's tree: the neck hangs off SpineShoulder, thumbs off the wrists,
    hand tips off the hands, hips off SpineBase."""
    links = {
        J.SpineMid: J.SpineBase,
        J.SpineShoulder: J.SpineMid,
        J.Neck: J.SpineShoulder,
        J.Head: J.Neck,
        J.ShoulderLeft: J.SpineShoulder,
        J.ThumbRight: J.WristRight,
        J.HandTipLeft: J.HandLeft,
        J.HipRight: J.SpineBase,
        J.FootLeft: J.AnkleLeft,
    }
    for child, parent in links.items():
        assert PARENTS[child] == parent, JOINT_NAMES[child]


def test_topological_order_puts_parents_before_children():
    """TOPOLOGICAL_ORDER is a permutation of all joints, root first, every parent before child."""
    order = list(TOPOLOGICAL_ORDER)
    assert sorted(order) == list(range(JOINT_COUNT))
    assert order[0] == ROOT
    position = {j: i for i, j in enumerate(order)}
    for p, c in BONES:
        assert position[p] < position[c], f"{JOINT_NAMES[p]} after {JOINT_NAMES[c]}"


def test_tables_are_read_only():
    """PARENTS and MIRROR are shared module constants: writing to them must fail."""
    with pytest.raises(ValueError):
        PARENTS[3] = 0
    with pytest.raises(ValueError):
        MIRROR[4] = 4


# --- mirroring -------------------------------------------------------------------------------


def test_mirror_is_an_involution_mapping_left_to_right_by_name():
    """MIRROR swaps every *Left joint with the *Right joint of the same name, fixes the midline,
    and applying it twice is the identity."""
    np.testing.assert_array_equal(MIRROR[MIRROR], np.arange(JOINT_COUNT))
    assert len(LEFT_JOINTS) == len(RIGHT_JOINTS) == 10
    for left in LEFT_JOINTS:
        name = JOINT_NAMES[left]
        right = int(JointType[name.replace("Left", "Right")])
        assert MIRROR[left] == right, name
        assert MIRROR[right] == left, name
    fixed = {JOINT_NAMES[j] for j in range(JOINT_COUNT) if MIRROR[j] == j}
    assert fixed == MIDLINE


def test_mirror_preserves_the_tree():
    """Mirroring a joint and taking its parent commutes: left and right limbs are symmetric."""
    for j in range(JOINT_COUNT):
        if j == ROOT:
            continue
        assert PARENTS[MIRROR[j]] == MIRROR[PARENTS[j]], JOINT_NAMES[j]


def test_mirror_labels_swaps_data_between_sides():
    """mirror_labels moves each side's data to the other side's label; values are unchanged."""
    rng = np.random.default_rng(11)
    X = _random_skeletons(rng, (4,))
    M = mirror_labels(X)
    assert M.shape == X.shape
    np.testing.assert_array_equal(M[:, J.WristLeft], X[:, J.WristRight])
    np.testing.assert_array_equal(M[:, J.FootRight], X[:, J.FootLeft])
    np.testing.assert_array_equal(M[:, J.Head], X[:, J.Head])
    np.testing.assert_array_equal(mirror_labels(M), X)
    # Works on per-joint scalars laid out as (..., 25, 1) too.
    states = np.arange(JOINT_COUNT)[:, None]
    assert mirror_labels(states)[J.ThumbLeft, 0] == J.ThumbRight


def test_mirror_labels_rejects_a_wrong_joint_count():
    """Data with a joint axis other than 25 is an error, like the other skeleton functions."""
    with pytest.raises(ValueError, match="joints"):
        mirror_labels(np.zeros((32, 3)))


# --- absolute and relative views -------------------------------------------------------------


def test_absolute_relative_round_trip_is_exact():
    """absolute -> relative -> absolute (and the reverse) reproduce (F, P, 25, 3) arrays."""
    rng = np.random.default_rng(1)
    for shape in [(), (5,), (6, 4)]:
        X = _random_skeletons(rng, shape)
        np.testing.assert_allclose(to_absolute(to_relative(X)), X, rtol=0, atol=1e-12)
        R = _random_skeletons(rng, shape)
        np.testing.assert_allclose(to_relative(to_absolute(R)), R, rtol=0, atol=1e-12)


def test_relative_root_is_the_absolute_root_and_others_are_bone_vectors():
    """In the relative view SpineBase keeps its absolute position; joint j holds P_j - P_parent."""
    rng = np.random.default_rng(2)
    X = _random_skeletons(rng, (9, 2))
    R = to_relative(X)
    np.testing.assert_array_equal(R[..., ROOT, :], X[..., ROOT, :])
    for p, c in BONES:
        np.testing.assert_allclose(R[..., c, :], X[..., c, :] - X[..., p, :], atol=1e-15)
    # e.g. the hand tip's entry is its offset from the hand, not from the root
    np.testing.assert_allclose(
        R[..., J.HandTipLeft, :], X[..., J.HandTipLeft, :] - X[..., J.HandLeft, :], atol=1e-15
    )


def test_conversions_do_not_modify_their_input():
    """to_relative and to_absolute return new arrays and leave the argument untouched."""
    rng = np.random.default_rng(3)
    X = _random_skeletons(rng, (3,))
    before = X.copy()
    to_relative(X)
    to_absolute(X)
    np.testing.assert_array_equal(X, before)


def test_bone_lengths_of_known_bone_vectors():
    """Bone vectors of known lengths and random directions, chained by to_absolute, give those
    lengths back from bone_lengths (in BONES order), independent of the root position."""
    rng = np.random.default_rng(4)
    F = 6
    lengths = rng.uniform(0.03, 0.5, (F, 24))
    directions = rng.standard_normal((F, 24, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    rel = np.zeros((F, JOINT_COUNT, 3))
    rel[:, ROOT] = rng.uniform(-2, 2, (F, 3))
    children = [c for _, c in BONES]
    rel[:, children] = lengths[..., None] * directions
    got = bone_lengths(to_absolute(rel))
    assert got.shape == (F, 24)
    np.testing.assert_allclose(got, lengths, rtol=0, atol=1e-12)


def test_bone_lengths_are_invariant_under_rigid_motion():
    """Rotating and translating a skeleton does not change its bone lengths."""
    rng = np.random.default_rng(5)
    X = _random_skeletons(rng, (4,))
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.linalg.det(q))
    Y = X @ q.T + rng.uniform(-1, 1, 3)
    np.testing.assert_allclose(bone_lengths(Y), bone_lengths(X), atol=1e-12)


@pytest.mark.parametrize(
    ("func", "argname"),
    [(to_relative, "absolute"), (to_absolute, "relative"), (bone_lengths, "absolute")],
)
@pytest.mark.parametrize("shape", [(25,), (24, 3), (25, 2), (10, 3, 25), (2, 25, 4)])
def test_shape_errors_name_the_argument(func, argname, shape):
    """A wrong shape raises ValueError whose message names the argument and the bad shape."""
    with pytest.raises(ValueError, match=rf"^{argname}: ") as excinfo:
        func(np.zeros(shape))
    assert str(tuple(shape)) in str(excinfo.value)
