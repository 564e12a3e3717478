"""Rigid transforms, quaternions, look_at and the weighted Kabsch solve."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.geometry import (
    RigidTransform,
    kabsch,
    look_at,
    matrix_to_quat,
    quat_to_matrix,
    rotation_about_y,
    rotation_angle_deg,
)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def _random_transform(rng: np.random.Generator, source="a", target="b") -> RigidTransform:
    return RigidTransform(_random_rotation(rng), rng.uniform(-5, 5, 3), source, target)


def _assert_rotation(R: np.ndarray) -> None:
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


# --- kabsch ----------------------------------------------------------------------------------


def test_kabsch_recovers_random_rigid_transforms_from_noiseless_points():
    """20 random rotations and translations are recovered exactly from exact correspondences."""
    rng = np.random.default_rng(100)
    for _ in range(20):
        R, t = _random_rotation(rng), rng.uniform(-4, 4, 3)
        P = rng.uniform(-1, 1, (int(rng.integers(3, 30)), 3))
        Q = P @ R.T + t
        R_est, t_est = kabsch(P, Q)
        np.testing.assert_allclose(R_est, R, atol=1e-10)
        np.testing.assert_allclose(t_est, t, atol=1e-10)
        _assert_rotation(R_est)


def test_kabsch_with_positive_weights_is_still_exact_on_noiseless_points():
    """Non-uniform positive weights change nothing when every pair agrees with the transform."""
    rng = np.random.default_rng(101)
    for _ in range(20):
        R, t = _random_rotation(rng), rng.uniform(-4, 4, 3)
        P = rng.uniform(-1, 1, (12, 3))
        R_est, t_est = kabsch(P, P @ R.T + t, rng.uniform(0.1, 10.0, 12))
        np.testing.assert_allclose(R_est, R, atol=1e-10)
        np.testing.assert_allclose(t_est, t, atol=1e-10)


def test_kabsch_ignores_outliers_with_zero_weight():
    """Gross outliers given weight 0 do not affect the fit; with weight 1 they do (control)."""
    rng = np.random.default_rng(102)
    for _ in range(20):
        R, t = _random_rotation(rng), rng.uniform(-4, 4, 3)
        P = rng.uniform(-1, 1, (15, 3))
        Q = P @ R.T + t
        outliers = rng.choice(15, 5, replace=False)
        Q[outliers] += rng.uniform(-3, 3, (5, 3))
        w = np.ones(15)
        w[outliers] = 0.0
        R_est, t_est = kabsch(P, Q, w)
        np.testing.assert_allclose(R_est, R, atol=1e-10)
        np.testing.assert_allclose(t_est, t, atol=1e-10)
        R_bad, t_bad = kabsch(P, Q)
        assert rotation_angle_deg(R_bad, R) > 1.0 or np.linalg.norm(t_bad - t) > 0.05


def test_kabsch_never_returns_a_reflection():
    """For point sets related by a reflection the result is still a proper rotation (det +1),
    the best rotation, not the reflection that would fit exactly."""
    rng = np.random.default_rng(103)
    mirror = np.diag([1.0, 1.0, -1.0])
    for _ in range(20):
        P = rng.uniform(-1, 1, (10, 3))
        Q = P @ (_random_rotation(rng) @ mirror).T + rng.uniform(-2, 2, 3)
        R, t = kabsch(P, Q)
        _assert_rotation(R)
        assert np.linalg.norm(P @ R.T + t - Q) > 1e-3  # a rotation cannot fit a mirror image
    # A planar set is symmetric under its own plane's reflection: then the fit is exact.
    P = np.column_stack([rng.uniform(-1, 1, (8, 2)), np.zeros(8)])
    R, t = kabsch(P, P @ mirror.T)
    _assert_rotation(R)
    np.testing.assert_allclose(P @ R.T + t, P @ mirror.T, atol=1e-10)


def test_kabsch_least_squares_with_noise_is_close():
    """With small noise the estimate stays within a fraction of a degree and a millimetre."""
    rng = np.random.default_rng(104)
    R, t = _random_rotation(rng), rng.uniform(-2, 2, 3)
    P = rng.uniform(-1, 1, (200, 3))
    Q = P @ R.T + t + rng.normal(0, 0.002, (200, 3))
    R_est, t_est = kabsch(P, Q)
    assert rotation_angle_deg(R_est, R) < 0.2
    assert np.linalg.norm(t_est - t) < 1e-3


@pytest.mark.parametrize(
    ("P", "Q", "w", "match"),
    [
        (np.zeros((5, 3)), np.zeros((4, 3)), None, "must both be"),
        (np.zeros((5, 2)), np.zeros((5, 2)), None, "must both be"),
        (np.zeros((2, 3)), np.zeros((2, 3)), None, "at least 3"),
        (np.eye(3), np.eye(3), np.array([1.0, -1.0, 1.0]), "weights"),
        (np.eye(3), np.eye(3), np.zeros(3), "weights"),
        (np.eye(3), np.eye(3), np.ones(4), "weights"),
        (np.eye(3), np.eye(3), np.array([1.0, np.nan, 1.0]), "weights"),
    ],
)
def test_kabsch_rejects_bad_input_with_a_message(P, Q, w, match):
    """Bad shapes, too few pairs and invalid weights raise ValueError saying what is wrong."""
    with pytest.raises(ValueError, match=match):
        kabsch(P, Q, w)


# --- RigidTransform --------------------------------------------------------------------------


def test_apply_agrees_with_the_homogeneous_matrix():
    """apply(p) == (M @ [p, 1])[:3]; apply_vectors rotates without translating."""
    rng = np.random.default_rng(200)
    T = _random_transform(rng)
    p = rng.uniform(-3, 3, (4, 6, 3))
    homog = np.concatenate([p, np.ones((*p.shape[:-1], 1))], -1) @ T.matrix.T
    np.testing.assert_allclose(T.apply(p), homog[..., :3], atol=1e-12)
    np.testing.assert_allclose(homog[..., 3], 1.0)
    np.testing.assert_allclose(T.apply_vectors(p), p @ T.rotation.T, atol=1e-12)
    # the difference of two mapped points is the rotated difference
    np.testing.assert_allclose(
        T.apply(p[0]) - T.apply(p[1]), T.apply_vectors(p[0] - p[1]), atol=1e-12
    )
    assert T.matrix.shape == (4, 4)
    np.testing.assert_array_equal(T.matrix[3], [0, 0, 0, 1])


def test_compose_applies_first_then_self_and_names_the_frames():
    """b2c.compose(a2b) maps a to c exactly as applying a2b then b2c."""
    rng = np.random.default_rng(201)
    for _ in range(10):
        a2b = _random_transform(rng, "a", "b")
        b2c = _random_transform(rng, "b", "c")
        a2c = b2c.compose(a2b)
        assert (a2c.source, a2c.target) == ("a", "c")
        p = rng.uniform(-2, 2, (5, 3))
        np.testing.assert_allclose(a2c.apply(p), b2c.apply(a2b.apply(p)), atol=1e-12)
        np.testing.assert_allclose(a2c.matrix, b2c.matrix @ a2b.matrix, atol=1e-12)


def test_compose_refuses_mismatched_frames():
    """Composing a2b then c2d (b != c) is a frame error, with a message naming both."""
    rng = np.random.default_rng(202)
    with pytest.raises(ValueError, match="a2b.*c2d"):
        _random_transform(rng, "c", "d").compose(_random_transform(rng, "a", "b"))


def test_inverse_identities():
    """T^-1 maps back, swaps the frame names; T^-1 T = I; (T^-1)^-1 = T."""
    rng = np.random.default_rng(203)
    for _ in range(10):
        T = _random_transform(rng, "cam", "world")
        inv = T.inverse()
        assert (inv.source, inv.target) == ("world", "cam")
        p = rng.uniform(-3, 3, (7, 3))
        np.testing.assert_allclose(inv.apply(T.apply(p)), p, atol=1e-12)
        ident = inv.compose(T)
        assert (ident.source, ident.target) == ("cam", "cam")
        np.testing.assert_allclose(ident.matrix, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(T.compose(inv).matrix, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(inv.inverse().matrix, T.matrix, atol=1e-12)
        np.testing.assert_allclose(inv.matrix, np.linalg.inv(T.matrix), atol=1e-12)


def test_identity_is_neutral_for_compose():
    """identity ∘ T = T ∘ identity = T."""
    rng = np.random.default_rng(204)
    T = _random_transform(rng, "a", "b")
    np.testing.assert_allclose(
        RigidTransform.identity("b", "b").compose(T).matrix, T.matrix, atol=1e-15
    )
    np.testing.assert_allclose(
        T.compose(RigidTransform.identity("a", "a")).matrix, T.matrix, atol=1e-15
    )


def test_transform_is_immutable():
    """The stored matrix is read-only: a transform cannot be changed after validation."""
    T = _random_transform(np.random.default_rng(205))
    with pytest.raises(ValueError):
        T.matrix[0, 3] = 1.0
    with pytest.raises(ValueError):
        T.rotation[0, 0] = 2.0


def test_dict_round_trip_and_missing_field():
    """to_dict/from_dict keep rotation, translation and frames; a missing field is named."""
    T = _random_transform(np.random.default_rng(206), "kinect-0", "world")
    back = RigidTransform.from_dict(T.to_dict())
    np.testing.assert_allclose(back.matrix, T.matrix, atol=0)
    assert (back.source, back.target) == ("kinect-0", "world")
    d = T.to_dict()
    del d["translation"]
    with pytest.raises(ValueError, match="translation"):
        RigidTransform.from_dict(d)


@pytest.mark.parametrize(
    "R",
    [
        np.diag([1.0, 1.0, -1.0]),  # a reflection
        -np.eye(3),  # point inversion
        1.1 * np.eye(3),  # a scale
        np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # a shear
        np.zeros((3, 3)),
        np.full((3, 3), np.nan),
        np.eye(2),
    ],
)
def test_constructor_refuses_a_non_rotation_with_a_message(R):
    """Anything but a proper rotation is rejected with a ValueError that says 'rotation'."""
    with pytest.raises(ValueError, match="rotation"):
        RigidTransform(R, np.zeros(3))


def test_constructor_refuses_a_bad_translation_and_matrix():
    """Translations must be 3 finite values; from_matrix needs a homogeneous 4x4."""
    with pytest.raises(ValueError, match="translation"):
        RigidTransform(np.eye(3), [0.0, 1.0])
    with pytest.raises(ValueError, match="translation"):
        RigidTransform(np.eye(3), [0.0, np.inf, 1.0])
    M = np.eye(4)
    M[3, 0] = 0.5
    with pytest.raises(ValueError, match="matrix"):
        RigidTransform.from_matrix(M)
    with pytest.raises(ValueError, match="matrix"):
        RigidTransform.from_matrix(np.eye(3))


# --- quaternions -----------------------------------------------------------------------------


def test_quaternion_round_trip_with_w_non_negative():
    """quat -> matrix -> quat gives the same rotation as a scalar-first unit quaternion, w >= 0
    (q and -q are one rotation; the canonical one is returned)."""
    rng = np.random.default_rng(300)
    q = rng.standard_normal((200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_matrix(q)
    assert R.shape == (200, 3, 3)
    back = matrix_to_quat(R)
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(back, q * np.sign(q[:, :1]), atol=1e-10)
    np.testing.assert_allclose(quat_to_matrix(back), R, atol=1e-12)


def test_quaternion_is_scalar_first():
    """(w, x, y, z): a 90 degree turn about +Y is (cos 45, 0, sin 45, 0) and maps +Z to +X."""
    q = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R, rotation_about_y(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(np.eye(3)), [1, 0, 0, 0], atol=1e-15)


def test_quaternion_conversions_agree_with_scipy_near_every_singular_case():
    """The numpy conversions (geometry does not import scipy: its import was a third of a
    capture's start) give scipy.spatial.transform's rotations, unnormalised quaternions
    included, and matrix_to_quat stays exact near the 180 degree turns about each axis, where
    the w-first formula divides by almost zero (Shepperd's choice of the largest component)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(302)
    q = rng.standard_normal((500, 4)) * rng.uniform(0.1, 10, (500, 1))
    np.testing.assert_allclose(
        quat_to_matrix(q), Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=1e-12
    )
    near_pi = Rotation.from_rotvec(
        np.pi * (1 - 1e-9) * np.eye(3)[rng.integers(0, 3, 300)] + rng.normal(0, 1e-6, (300, 3))
    )
    for R in (Rotation.random(500, random_state=3).as_matrix(), near_pi.as_matrix()):
        expected = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
        expected *= np.where(expected[:, :1] < 0, -1, 1)
        np.testing.assert_allclose(matrix_to_quat(R), expected, atol=1e-9)
    with pytest.raises(ValueError, match="zero norm"):
        quat_to_matrix([0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        matrix_to_quat(np.eye(4))


def test_transform_quat_round_trip():
    """RigidTransform.from_quat(T.quat, t) reproduces T."""
    rng = np.random.default_rng(301)
    for _ in range(10):
        T = _random_transform(rng)
        assert T.quat[0] >= 0
        back = RigidTransform.from_quat(T.quat, T.translation)
        np.testing.assert_allclose(back.matrix, T.matrix, atol=1e-12)


def test_rotation_about_y_and_angle():
    """rotation_about_y is right-handed about +Y; rotation_angle_deg is the geodesic angle."""
    rng = np.random.default_rng(302)
    for a in rng.uniform(-np.pi, np.pi, 10):
        R = rotation_about_y(a)
        _assert_rotation(R)
        np.testing.assert_allclose(R @ [0, 0, 1], [np.sin(a), 0, np.cos(a)], atol=1e-12)
        assert rotation_angle_deg(np.eye(3), R) == pytest.approx(np.degrees(abs(a)), abs=1e-6)


# --- look_at ---------------------------------------------------------------------------------


def test_look_at_points_z_at_the_target_and_x_to_the_sensor_left():
    """Camera +Z is the unit direction to the target; +X = up x forward (the sensor's left in a
    right-handed, Y-up world); +Y completes a right-handed frame and leans towards up."""
    rng = np.random.default_rng(400)
    up = np.array([0.0, 1.0, 0.0])
    for _ in range(20):
        pos = rng.uniform(-4, 4, 3)
        target = pos + rng.uniform(-3, 3, 3)
        R = look_at(pos, target)
        _assert_rotation(R)
        fwd = (target - pos) / np.linalg.norm(target - pos)
        np.testing.assert_allclose(R[:, 2], fwd, atol=1e-12)
        left = np.cross(up, fwd)
        np.testing.assert_allclose(R[:, 0], left / np.linalg.norm(left), atol=1e-12)
        assert R[1, 0] == pytest.approx(0.0, abs=1e-12)  # no roll: camera x stays level
        assert R[:, 1] @ up > 0
        # A point 2 m along the optical axis lands 2 m in front of the sensor.
        T = RigidTransform(R, pos, "cam", "world")
        np.testing.assert_allclose(T.apply([0, 0, 2.0]), pos + 2 * fwd, atol=1e-12)


def test_look_at_concrete_directions():
    """Looking along world +Z: identity. A sensor at +X looking back at the origin (facing -X):
    its left is world +Z and a point at camera +X lies on that side."""
    np.testing.assert_allclose(look_at((0, 1, -3), (0, 1, 0)), np.eye(3), atol=1e-12)
    R = look_at((3, 1, 0), (0, 1, 0))
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 1, 0], atol=1e-12)
    # Tilted down 30 degrees: forward dips, camera up tilts forward, x stays horizontal.
    R = look_at((0, 2, 0), (0, 2 - np.tan(np.radians(30)), 1))
    assert R[1, 2] < 0 and R[2, 1] > 0
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)


def test_look_at_does_not_modify_its_arguments():
    """look_at normalises copies, not the caller's arrays."""
    pos, target = np.array([1.0, 2.0, 3.0]), np.array([4.0, 2.0, 8.0])
    look_at(pos, target)
    np.testing.assert_array_equal(pos, [1, 2, 3])
    np.testing.assert_array_equal(target, [4, 2, 8])
