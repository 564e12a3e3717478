"""The error-influencing heuristics: constructed geometry, simulated bodies and the tracker's state.

Bodies are built with the simulator's forward kinematics (exact bone lengths), either directly
in camera space (the "world" of forward_kinematics taken as the camera: +Y up, +Z away from the
sensor) or in a simulated rig's world and mapped into a tilted sensor with its cam2world.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.frames import Body, BodyFrame
from fusionkit.heuristics import (
    FEATURE_COUNT,
    FEATURES,
    KINECT_V2_HALF_FOV_DEG,
    HeuristicsTracker,
    RunningMedian,
    bone_vectors,
    bone_view_angle_deg,
    distance_m,
    fov_position,
    lagrange_weights,
    predict_next,
    user_rotation_deg,
)
from fusionkit.sim.body import DEFAULT_BUILDS
from fusionkit.sim.clock import SIM_EPOCH_NS
from fusionkit.sim.intrinsics import DEFAULT_SERIALS
from fusionkit.sim.rig import RigSimulator, SensorSpec, default_rig
from fusionkit.skeleton import JOINT_COUNT, MIRROR, PARENTS, JointType, TrackingState
from tests.bodyutil import standing

J = JointType
TRACKED, INFERRED, NOT_TRACKED = (
    int(TrackingState.Tracked),
    int(TrackingState.Inferred),
    int(TrackingState.NotTracked),
)
COL = {name: i for i, name in enumerate(FEATURES)}
FRAME_NS = 33_333_333


# --- helpers ---------------------------------------------------------------------------------


def heading_towards(xz, target_xz) -> float:
    d = np.asarray(target_xz, float) - np.asarray(xz, float)
    return float(np.arctan2(d[0], d[1]))


def in_camera(xz=(0.0, 2.5), turn_deg: float = 0.0) -> np.ndarray:
    """A person in camera space (sensor at the origin, 1 m above the floor), turned ``turn_deg``
    away from facing the sensor (positive: turning to their left)."""
    p = standing(xz, heading_towards(xz, (0.0, 0.0)) + np.radians(turn_deg))
    return p - np.array([0.0, 1.0, 0.0])


def body(tracking_id: int, positions, states=None) -> Body:
    states = np.full(JOINT_COUNT, TRACKED) if states is None else states
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    return Body(tracking_id, positions, states, quats)


def frame(t_ns: int, *bodies: Body, sensor: str = "k0", seq: int = 0) -> BodyFrame:
    return BodyFrame(sensor, seq, int(t_ns), tuple(bodies))


def column(rows: np.ndarray, name: str, n_bodies: int = 1) -> np.ndarray:
    """(n_bodies, 25) of one feature column."""
    return rows[:, COL[name]].reshape(n_bodies, JOINT_COUNT)


def rotate_y(p: np.ndarray, angle: float, about) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return (p - about) @ R.T + about


def irregular_times(n: int, seed: int = 0) -> np.ndarray:
    """n frame times (ns) near 30 fps with a few ms of jitter, from the simulator's epoch."""
    rng = np.random.default_rng(seed)
    return SIM_EPOCH_NS + np.cumsum(FRAME_NS + rng.integers(-4_000_000, 4_000_000, n))


def stretch(p: np.ndarray, joint: int, by_m: float, children=()) -> np.ndarray:
    """Lengthen the bone ending at ``joint`` by moving it (and ``children``) along the bone."""
    p = p.copy()
    d = p[joint] - p[PARENTS[joint]]
    shift = by_m * d / np.linalg.norm(d)
    p[[joint, *children]] += shift
    return p


WRIST_L_CHILDREN = (J.HandLeft, J.HandTipLeft, J.ThumbLeft)


# --- the feature matrix ----------------------------------------------------------------------


def test_features_are_named_in_the_contract_order():
    assert FEATURES == (
        "joint",
        "state",
        "distance_m",
        "fov_x",
        "fov_y",
        "rotation_deg",
        "jitter_cm",
        "bone_length_dev_cm",
        "bone_view_angle_deg",
        "partner_distance_cm",
    )
    assert FEATURE_COUNT == 10
    assert KINECT_V2_HALF_FOV_DEG == (35.3, 30.0)


def test_feature_matrix_is_float32_body_major_then_joint_order():
    a, b = in_camera((-0.5, 2.0)), in_camera((0.7, 3.5), turn_deg=120)
    rows = HeuristicsTracker().features(frame(SIM_EPOCH_NS, body(7, a), body(9, b)))
    assert rows.shape == (2 * JOINT_COUNT, FEATURE_COUNT)
    assert rows.dtype == np.float32
    np.testing.assert_array_equal(rows[:, COL["joint"]], np.tile(np.arange(JOINT_COUNT), 2))
    np.testing.assert_allclose(column(rows, "distance_m", 2)[0], np.linalg.norm(a, axis=1), 1e-6)
    np.testing.assert_allclose(column(rows, "distance_m", 2)[1], np.linalg.norm(b, axis=1), 1e-6)
    # rotation is one value per body, the same on all its joints
    rot = column(rows, "rotation_deg", 2)
    assert np.all(rot == rot[:, :1])
    assert rot[0, 0] == pytest.approx(0.0, abs=0.5) and rot[1, 0] == pytest.approx(120, abs=0.5)


def test_a_frame_without_bodies_gives_no_rows():
    rows = HeuristicsTracker().features(frame(SIM_EPOCH_NS))
    assert rows.shape == (0, FEATURE_COUNT) and rows.dtype == np.float32


def test_state_passes_through():
    states = np.random.default_rng(1).integers(0, 3, JOINT_COUNT).astype(np.int8)
    rows = HeuristicsTracker().features(frame(SIM_EPOCH_NS, body(1, in_camera(), states)))
    np.testing.assert_array_equal(column(rows, "state")[0], states)


# --- rotation --------------------------------------------------------------------------------


def test_a_user_facing_the_sensor_has_their_left_on_the_cameras_minus_x():
    """The sign convention the rotation rests on (docs/conventions.md): the sensor's +X is its
    own left, so a user facing it has their left shoulder at smaller x than their right."""
    p = in_camera()
    assert p[J.ShoulderLeft, 0] < p[J.ShoulderRight, 0]
    assert p[J.HipLeft, 0] < p[J.HipRight, 0]


def test_rotation_of_a_constructed_torso():
    """Hand-made shoulders and hips 2.5 m in front of the sensor, turned about the vertical."""
    centre = np.array([0.0, 0.2, 2.5])
    p0 = np.tile(centre, (JOINT_COUNT, 1))
    # facing the sensor: the user's left is the camera's -X
    for j, x in ((J.ShoulderLeft, -0.2), (J.ShoulderRight, 0.2), (J.HipLeft, -0.1)):
        p0[j] = centre + [x, 0.0, 0.0]
    p0[J.HipRight] = centre + [0.1, 0.0, 0.0]
    for turn, expected in ((0, 0.0), (90, 90.0), (-90, 90.0), (180, 180.0), (45, 45.0)):
        p = rotate_y(p0, np.radians(turn), centre)
        assert user_rotation_deg(p) == pytest.approx(expected, abs=1e-9), turn


@pytest.mark.parametrize("build", DEFAULT_BUILDS, ids=lambda b: b.name)
def test_rotation_of_simulated_people_seen_by_a_tilted_simulated_sensor(build):
    """A person facing a simulated Kinect (1 m high, tilted 8 degrees down) comes out near 0,
    their back to it near 180, side on near 90, wherever they stand in its view."""
    sensor = SensorSpec("k", DEFAULT_SERIALS[0], (0.0, 1.0, 0.0), yaw_deg=20.0, pitch_deg=-8.0)
    world2cam = sensor.cam2world.inverse()
    yaw = np.radians(20.0)
    for dist, off in ((1.5, 0.0), (2.5, 0.6), (3.8, -1.2)):
        xz = (
            np.array([np.sin(yaw), np.cos(yaw)]) * dist
            + np.array([np.cos(yaw), -np.sin(yaw)]) * off
        )
        face = heading_towards(xz, (0.0, 0.0))
        for turn, expected in ((0, 0), (180, 180), (90, 90), (-90, 90), (30, 30)):
            C = world2cam.apply(standing(xz, face + np.radians(turn), build))
            assert user_rotation_deg(C) == pytest.approx(expected, abs=1.0), (dist, off, turn)
            # SpineMid sits 1 cm behind the heading's line: < 0.4 degrees off with the true up
            true_up = world2cam.apply_vectors([0.0, 1.0, 0.0])
            assert user_rotation_deg(C, up=true_up) == pytest.approx(expected, abs=0.4)


def test_rotation_is_vectorised_and_90_when_undefined():
    P = np.stack([in_camera(turn_deg=t) for t in (0, 60, 150)])
    # (SpineMid sits 1 cm behind SpineBase, the point the turn is about: a few tenths off)
    np.testing.assert_allclose(user_rotation_deg(P), [0, 60, 150], atol=0.3)
    assert user_rotation_deg(np.zeros((JOINT_COUNT, 3))) == 90.0
    with pytest.raises(ValueError, match="up"):
        user_rotation_deg(P, up=(0.0, 0.0, 0.0))


# --- field of view, distance, bone view angle ------------------------------------------------


def test_field_of_view_position_is_0_on_the_axis_and_1_on_the_edge():
    z = 2.0
    hx, hy = np.radians(KINECT_V2_HALF_FOV_DEG)
    points = np.array(
        [
            [0.0, 0.0, z],  # on the axis
            [z * np.tan(hx), 0.0, z],  # horizontal edge, sensor's left
            [-z * np.tan(hx), 0.0, z],  # horizontal edge, sensor's right
            [0.0, -z * np.tan(hy), z],  # vertical edge, below
            [z * np.tan(hx / 2), z * np.tan(hy / 2), z],
            [z * np.tan(1.2 * hx), 0.0, z],  # outside
        ]
    )
    np.testing.assert_allclose(
        fov_position(points),
        [[0, 0], [1, 0], [1, 0], [0, 1], [0.5, 0.5], [1.2, 0]],
        atol=1e-12,
    )
    np.testing.assert_allclose(fov_position(points[1], half_fov_deg=(17.65, 15.0)), [2.0, 0.0])
    with pytest.raises(ValueError, match="half_fov_deg"):
        fov_position(points, half_fov_deg=(0.0, 30.0))


def test_tracker_fov_columns_match_the_pure_function():
    p = in_camera((1.2, 2.0))
    rows = HeuristicsTracker().features(frame(SIM_EPOCH_NS, body(1, p)))
    fov = fov_position(p)
    np.testing.assert_allclose(column(rows, "fov_x")[0], fov[:, 0], rtol=1e-6)
    np.testing.assert_allclose(column(rows, "fov_y")[0], fov[:, 1], rtol=1e-6)
    assert column(rows, "fov_x")[0].max() > 0.4


def test_distance_is_the_norm_of_the_camera_space_position():
    p = np.random.default_rng(2).uniform(-3, 3, (4, JOINT_COUNT, 3))
    np.testing.assert_allclose(distance_m(p), np.linalg.norm(p, axis=-1), rtol=1e-12)


def test_bone_view_angle_is_90_across_the_ray_and_0_along_it():
    p = np.tile([0.0, 0.0, 2.0], (JOINT_COUNT, 1))
    elbow, wrist = int(J.ElbowLeft), int(J.WristLeft)
    for parent_at, expected in (
        ([0.3, 0.0, 2.0], 90.0),  # across the ray
        ([0.0, -0.3, 2.0], 90.0),
        ([0.0, 0.0, 1.7], 0.0),  # pointing away from the sensor along the ray
        ([0.0, 0.0, 2.3], 0.0),  # pointing at the sensor
        ([0.2, 0.0, 1.8], 45.0),
    ):
        q = p.copy()
        q[elbow] = parent_at
        assert bone_view_angle_deg(q)[wrist] == pytest.approx(expected, abs=1e-6), parent_at
    # the root uses its bone to SpineMid; a zero-length bone has no direction: 90
    q = p.copy()
    q[J.SpineMid] = [0.0, 0.0, 2.4]
    angles = bone_view_angle_deg(q)
    assert angles[J.SpineBase] == pytest.approx(0.0, abs=1e-6)
    assert angles[J.HandLeft] == 90.0
    np.testing.assert_allclose(bone_vectors(q)[J.SpineBase], [0.0, 0.0, -0.4])


def test_bone_view_angle_of_a_standing_person_facing_the_sensor():
    angles = bone_view_angle_deg(in_camera())
    assert np.all((angles >= 0) & (angles <= 90))
    # spine and shins stand across the ray; feet point at the sensor
    assert angles[J.SpineShoulder] > 70 and angles[J.KneeLeft] > 70
    assert angles[J.FootLeft] < 45


# --- jitter ----------------------------------------------------------------------------------


def test_predict_next_continues_velocity_and_acceleration_at_real_times():
    rng = np.random.default_rng(3)
    p, v, a = rng.normal(size=(3, 5, 3))
    t = np.array([0.0, 0.031, 0.07, 0.095])

    def at(s):
        return p + v * s + 0.5 * a * s * s

    np.testing.assert_allclose(predict_next(*(at(s) for s in t[:3]), *t), at(t[3]), atol=1e-12)
    np.testing.assert_allclose(lagrange_weights([3.0, 2.0, 1.0]), [1.0, -3.0, 3.0])
    np.testing.assert_allclose(lagrange_weights([1.0, 3.0, 2.0]), [3.0, 1.0, -3.0])
    with pytest.raises(ValueError, match="strictly increase"):
        predict_next(p, p, p, 0.0, 0.1, 0.1, 0.2)


def _run(tracker: HeuristicsTracker, frames) -> list[np.ndarray]:
    return [tracker.features(f) for f in frames]


def test_jitter_is_zero_for_constant_velocity_and_constant_acceleration():
    times = irregular_times(12)
    s = (times - times[0]) * 1e-9
    p0 = in_camera()
    v = np.random.default_rng(4).normal(0, 0.5, (JOINT_COUNT, 3))
    a = np.random.default_rng(5).normal(0, 2.0, (JOINT_COUNT, 3))
    for accel in (0.0, 1.0):
        frames = [
            frame(t, body(1, p0 + v * si + 0.5 * accel * a * si * si))
            for t, si in zip(times, s, strict=True)
        ]
        jit = np.array([column(r, "jitter_cm")[0] for r in _run(HeuristicsTracker(), frames)])
        assert np.all(jit[:3] == 0.0)  # no history yet
        assert np.abs(jit).max() < 1e-5, accel


def test_jitter_measures_a_jump():
    times = irregular_times(8)
    p0, v = in_camera(), np.array([0.3, 0.0, -0.2])
    poses = [p0 + v * (t - times[0]) * 1e-9 for t in times]
    poses[6] = poses[6].copy()
    poses[6][J.HandLeft] += [0.0, 0.05, 0.0]
    rows = _run(
        HeuristicsTracker(), [frame(t, body(1, p)) for t, p in zip(times, poses, strict=True)]
    )
    jit = column(rows[6], "jitter_cm")[0]
    assert jit[J.HandLeft] == pytest.approx(5.0, abs=1e-4)
    assert np.abs(np.delete(jit, J.HandLeft)).max() < 1e-5


def test_jitter_history_restarts_after_a_gap_and_after_an_untracked_joint():
    p = in_camera()
    t = SIM_EPOCH_NS + FRAME_NS * np.array([0, 1, 2, 3, 4, 5, 6, 20, 21, 22, 23])
    states = [np.full(JOINT_COUNT, TRACKED) for _ in t]
    states[4] = states[4].copy()
    states[4][J.KneeLeft] = NOT_TRACKED
    jumpy = [p + [0.0, 0.0, 0.01 * (k % 2)] for k in range(len(t))]  # alternating 1 cm
    rows = _run(
        HeuristicsTracker(),
        [
            frame(*a)
            for a in zip(
                t, [body(1, q, s) for q, s in zip(jumpy, states, strict=True)], strict=True
            )
        ],
    )
    jit = np.array([column(r, "jitter_cm")[0] for r in rows])
    assert np.all(jit[3] > 0.5)  # history exists: the alternation shows
    assert jit[4, J.KneeLeft] == 0.0 and np.all(jit[5:7, J.KneeLeft] == 0.0)  # re-observed
    assert jit[7:10].max() == 0.0  # the 0.47 s gap restarts every joint
    assert np.all(jit[10] > 0.5)


# --- bone lengths ----------------------------------------------------------------------------


def test_running_median_is_bounded_robust_and_waits_for_samples():
    m = RunningMedian(rows=2, series=3, window=90, min_samples=5)
    rows, mask = np.array([0]), np.ones((1, 3), bool)
    for k in range(4):
        m.push(rows, np.full((1, 3), 1.0), mask)
        assert np.isnan(m.median(rows)).all(), k
    for _ in range(86):
        m.push(rows, np.full((1, 3), 1.0), mask)
    for _ in range(20):  # outliers below half the window do not move it
        m.push(rows, np.full((1, 3), 7.0), mask)
    np.testing.assert_allclose(m.median(rows), 1.0)
    for _ in range(26):  # now 44 ones and 46 sevens are in the window of 90
        m.push(rows, np.full((1, 3), 7.0), mask)
    np.testing.assert_allclose(m.median(rows), 7.0)
    np.testing.assert_array_equal(m.count(rows), 90)
    assert np.isnan(m.median([1])).all()  # the other row never received anything
    m.push(np.array([1, 0]), np.full((2, 3), 3.0), np.array([[True, False, True], [False] * 3]))
    np.testing.assert_array_equal(m.count([1]), [[1, 0, 1]])
    m.clear(0)
    assert np.isnan(m.median(rows)).all() and m.count(rows).sum() == 0


def test_running_median_refreshes_every_n_pushes():
    m = RunningMedian(rows=1, series=1, window=10, min_samples=2, refresh_every=4)
    rows, mask = np.array([0]), np.ones((1, 1), bool)
    seen = []
    for v in (1.0, 1.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0):
        m.push(rows, np.array([[v]]), mask)
        seen.append(float(m.median(rows)[0, 0]))
    # first median after min_samples pushes, then one every refresh_every pushes
    np.testing.assert_allclose(seen, [np.nan, 1.0, 1.0, 1.0, 1.0, 5.0, 5.0, 5.0])


def _rigid_frames(p0, n: int, tracking_id=1) -> list[Body]:
    """n poses of a body walking and turning rigidly: exact bone lengths, moving every frame."""
    return [
        body(tracking_id, rotate_y(p0, 0.02 * k, p0[J.SpineBase]) + [0.01 * k, 0.0, -0.015 * k])
        for k in range(n)
    ]


def test_bone_length_deviation_is_zero_for_a_rigid_body_and_shows_a_stretched_bone():
    times = irregular_times(30)
    bodies = _rigid_frames(in_camera(), len(times))
    tracker = HeuristicsTracker()
    dev = np.array(
        [
            column(tracker.features(frame(t, b)), "bone_length_dev_cm")[0]
            for t, b in zip(times, bodies, strict=True)
        ]
    )
    assert np.abs(dev).max() < 1e-4
    stretched = stretch(bodies[-1].positions, J.WristLeft, 0.04, WRIST_L_CHILDREN)
    rows = tracker.features(frame(times[-1] + FRAME_NS, body(1, stretched)))
    dev = column(rows, "bone_length_dev_cm")[0]
    assert dev[J.WristLeft] == pytest.approx(4.0, abs=1e-3)
    assert np.abs(np.delete(dev, J.WristLeft)).max() < 1e-4
    assert dev[J.SpineBase] == 0.0


def test_bone_length_deviation_is_zero_until_there_is_an_estimate():
    """The estimate needs 5 samples; until then even a bone that changes every frame gives 0."""
    times = irregular_times(6)
    p = in_camera()
    tracker = HeuristicsTracker()
    dev = [
        column(
            tracker.features(
                frame(t, body(1, stretch(p, J.WristLeft, 0.01 * k, WRIST_L_CHILDREN)))
            ),
            "bone_length_dev_cm",
        )[0]
        for k, t in enumerate(times)
    ]
    assert all(np.all(d == 0.0) for d in dev[:5])
    assert dev[5][J.WristLeft] == pytest.approx(3.0, abs=1e-3)  # 5 cm against the median 2 cm


def test_a_stretched_bone_of_another_body_leaves_a_body_alone():
    times = irregular_times(20)
    a_frames = _rigid_frames(in_camera((-0.6, 2.2)), len(times), tracking_id=1)
    b_frames = _rigid_frames(in_camera((0.6, 3.0)), len(times), tracking_id=2)
    tracker = HeuristicsTracker()
    for t, a, b in zip(times, a_frames, b_frames, strict=True):
        tracker.features(frame(t, a, b))
    b_stretched = body(
        2, stretch(b_frames[-1].positions, J.KneeRight, 0.06, (J.AnkleRight, J.FootRight))
    )
    rows = tracker.features(frame(times[-1] + FRAME_NS, a_frames[-1], b_stretched))
    dev = column(rows, "bone_length_dev_cm", 2)
    assert np.abs(dev[0]).max() < 1e-4
    assert dev[1, J.KneeRight] == pytest.approx(6.0, abs=1e-3)


def test_only_bones_with_both_ends_tracked_update_the_running_length():
    times = irregular_times(100)
    p = in_camera()
    long = stretch(p, J.WristLeft, 0.04, WRIST_L_CHILDREN)
    inferred = np.full(JOINT_COUNT, TRACKED)
    inferred[J.WristLeft] = INFERRED
    tracker = HeuristicsTracker()
    for t in times[:10]:
        tracker.features(frame(t, body(1, p)))
    # 60 frames stretched but the wrist only inferred: the estimate stays the true length
    devs = [
        column(tracker.features(frame(t, body(1, long, inferred))), "bone_length_dev_cm")[0]
        for t in times[10:70]
    ]
    assert all(d[J.WristLeft] == pytest.approx(4.0, abs=1e-3) for d in devs)
    # stretched and tracked: the median follows once most of its samples have the new length
    devs = [
        column(tracker.features(frame(t, body(1, long))), "bone_length_dev_cm")[0]
        for t in times[70:]
    ]
    assert devs[0][J.WristLeft] == pytest.approx(4.0, abs=1e-3)
    assert devs[-1][J.WristLeft] < 1e-3


# --- the tracker's state ---------------------------------------------------------------------


def test_a_new_tracking_id_starts_a_fresh_state():
    times = irregular_times(12)
    tracker = HeuristicsTracker()
    for t, b in zip(times[:10], _rigid_frames(in_camera(), 10), strict=True):
        tracker.features(frame(t, b))
    moved = stretch(in_camera((1.0, 3.0)), J.ElbowRight, 0.05, (J.WristRight,))
    rows = tracker.features(frame(times[10], body(2, moved)))
    assert np.all(column(rows, "jitter_cm") == 0.0)
    assert np.all(column(rows, "bone_length_dev_cm") == 0.0)
    assert (("k0", 1) in tracker) and (("k0", 2) in tracker)


def test_bodies_are_forgotten_after_forget_after_s_on_their_own_sensors_clock():
    p = in_camera()
    tracker = HeuristicsTracker(forget_after_s=2.0)
    t0 = SIM_EPOCH_NS
    tracker.features(frame(t0, body(1, p)))
    tracker.features(frame(t0 + 1_900_000_000, body(2, p)))
    assert ("k0", 1) in tracker and len(tracker) == 2
    # another sensor's clock is far ahead: it does not age this sensor's bodies
    tracker.features(frame(t0 + 3600 * 10**9, body(1, p), sensor="k1"))
    assert ("k0", 1) in tracker and ("k1", 1) in tracker
    tracker.features(frame(t0 + 2_100_000_000, body(2, p)))
    assert ("k0", 1) not in tracker and ("k0", 2) in tracker
    # the sensor's next frame without bodies still forgets
    tracker.features(frame(t0 + 4_200_000_000))
    assert ("k0", 2) not in tracker and len(tracker) == 1


def test_a_forgotten_body_seen_again_starts_fresh():
    times = irregular_times(10)
    tracker = HeuristicsTracker(forget_after_s=1.0)
    for t, b in zip(times, _rigid_frames(in_camera(), len(times)), strict=True):
        tracker.features(frame(t, b))
    later = times[-1] + 1_500_000_000
    stretched = stretch(in_camera(), J.WristLeft, 0.04, WRIST_L_CHILDREN)
    rows = tracker.features(frame(later, body(1, stretched)))
    assert np.all(column(rows, "bone_length_dev_cm") == 0.0)
    assert np.all(column(rows, "jitter_cm") == 0.0)


def test_state_is_bounded_by_max_bodies_evicting_the_least_recently_seen():
    p = in_camera()
    tracker = HeuristicsTracker(max_bodies=3)
    t = SIM_EPOCH_NS
    for k, tid in enumerate((1, 2, 3, 1, 4, 5)):
        tracker.features(frame(t + k * FRAME_NS, body(tid, p)))
        assert len(tracker) <= 3
    # 1 was seen again before 4 and 5 came: 2 and 3, seen longer ago, went first
    assert [("k0", i) in tracker for i in (1, 2, 3, 4, 5)] == [True, False, False, True, True]
    with pytest.raises(ValueError, match="max_bodies"):
        tracker.features(frame(t, *(body(i, p) for i in range(10, 14))))
    with pytest.raises(ValueError, match="repeated tracking ids"):
        tracker.features(frame(t, body(1, p), body(1, p)))


def test_reset_forgets_everything():
    tracker = HeuristicsTracker()
    tracker.features(frame(SIM_EPOCH_NS, body(1, in_camera()), body(2, in_camera((1.0, 3.0)))))
    tracker.reset()
    assert len(tracker) == 0 and ("k0", 1) not in tracker


# --- robustness ------------------------------------------------------------------------------


def test_non_finite_and_absurd_input_gives_finite_features():
    times = irregular_times(8)
    clean = [b.positions for b in _rigid_frames(in_camera(), len(times))]
    tracker, reference = HeuristicsTracker(), HeuristicsTracker()
    for k, (t, p) in enumerate(zip(times, clean, strict=True)):
        bad = p.copy()
        if k >= 4:
            bad[J.HandLeft] = np.nan
            bad[J.FootRight, 2] = np.inf
            bad[J.Head] = [1e300, -1e300, 1e300]
        rows = tracker.features(frame(t, body(1, bad)))
        ref = reference.features(frame(t, body(1, p)))
        assert np.isfinite(rows).all(), k
    state = column(rows, "state")[0]
    assert state[J.HandLeft] == NOT_TRACKED and state[J.FootRight] == NOT_TRACKED
    assert state[J.Head] == TRACKED
    assert column(rows, "distance_m")[0, J.Head] == pytest.approx(100 * np.sqrt(3), rel=1e-6)
    ok = [j for j in range(JOINT_COUNT) if j not in (J.HandLeft, J.FootRight, J.Head)]
    np.testing.assert_allclose(
        column(rows, "distance_m")[0, ok], column(ref, "distance_m")[0, ok], rtol=1e-6
    )


def test_features_of_simulated_frames_are_finite_and_in_range():
    sim = RigSimulator(default_rig(n_sensors=2, n_people=2, motion="natural", seed=11))
    chunk = sim.step(3.0)
    tracker = HeuristicsTracker()
    all_rows = []
    for sensor_chunk in chunk.sensors.values():
        for f in sensor_chunk.body_frames():
            rows = tracker.features(f)
            assert rows.shape == (len(f.bodies) * JOINT_COUNT, FEATURE_COUNT)
            all_rows.append(rows)
    X = np.concatenate(all_rows)
    assert len(X) > 2 * 60 * JOINT_COUNT  # most frames have bodies
    assert np.isfinite(X).all() and X.dtype == np.float32
    assert set(np.unique(X[:, COL["state"]])) <= {0.0, 1.0, 2.0}
    assert np.all((X[:, COL["rotation_deg"]] >= 0) & (X[:, COL["rotation_deg"]] <= 180))
    assert np.all(
        (X[:, COL["bone_view_angle_deg"]] >= 0) & (X[:, COL["bone_view_angle_deg"]] <= 90)
    )
    assert np.all(X[:, [COL["fov_x"], COL["fov_y"], COL["jitter_cm"]]] >= 0)
    assert np.all((X[:, COL["distance_m"]] > 0.3) & (X[:, COL["distance_m"]] < 8))
    # the simulated tracker's noise and varying bone lengths show up
    assert np.median(X[:, COL["jitter_cm"]][X[:, COL["jitter_cm"]] > 0]) > 0.1
    assert np.median(X[:, COL["bone_length_dev_cm"]][X[:, COL["joint"]] > 0]) > 0.1


def test_rotation_from_reported_simulated_bodies_follows_the_truth():
    """Where the simulated SDK does not mirror the body, the rotation read from its reported
    joints is close to the rotation of the true joints in the same camera."""
    spec = default_rig(n_sensors=1, n_people=1, motion="circle", seed=5)
    chunk = RigSimulator(spec).step(8.0)
    sc = chunk.sensors["kinect-0"]
    out = sc.output
    ok = out.tracked[:, 0] & ~out.mirrored[:, 0]
    truth_cam = spec.sensors[0].cam2world.inverse().apply(sc.truth_world[ok, 0])
    reported = user_rotation_deg(out.positions[ok, 0])
    true = user_rotation_deg(truth_cam)
    assert ok.sum() > 60
    assert np.ptp(true) > 90  # walking a circle turns the user through a wide range
    assert np.median(np.abs(reported - true)) < 8.0


def test_rotation_of_a_mirrored_body_is_read_from_the_feet():
    """The SDK mirrors a user seen from behind (left and right labels swap, the torso normal
    points at the sensor), but the feet still point away: the rotation reads ~180, not ~0."""
    p = in_camera(turn_deg=180.0)
    mirrored = p[MIRROR]
    assert user_rotation_deg(mirrored) == pytest.approx(180.0, abs=3.0)
    # a frontal body stays frontal: its feet agree with its torso
    assert user_rotation_deg(in_camera(turn_deg=0.0)[MIRROR][MIRROR]) == pytest.approx(0, abs=3)
    # on the simulator: mirrored frames' rotation follows the true rotation
    spec = default_rig(n_sensors=1, n_people=1, motion="circle", seed=5)
    chunk = RigSimulator(spec).step(12.0)
    sc = chunk.sensors["kinect-0"]
    out = sc.output
    m = out.tracked[:, 0] & out.mirrored[:, 0]
    assert m.sum() > 20
    truth_cam = spec.sensors[0].cam2world.inverse().apply(sc.truth_world[m, 0])
    err = np.abs(user_rotation_deg(out.positions[m, 0]) - user_rotation_deg(truth_cam))
    assert np.median(err) < 15.0


def test_partner_distance_is_the_size_of_a_left_right_swap():
    from fusionkit.heuristics import partner_distance_cm

    p = in_camera(turn_deg=0.0)
    d = partner_distance_cm(p)
    J_ = JointType
    expected = 100 * np.linalg.norm(p[J_.ShoulderLeft] - p[J_.ShoulderRight])
    assert d[J_.ShoulderLeft] == pytest.approx(expected) == d[J_.ShoulderRight]
    assert d[J_.SpineMid] == 0.0 and d[J_.Head] == 0.0
    # a mirrored skeleton (labels swapped) has the same distances
    np.testing.assert_allclose(partner_distance_cm(p[MIRROR]), d)
    # it is the tracker's column too
    rows = HeuristicsTracker().features(frame(0, body(1, p)))
    np.testing.assert_allclose(column(rows, "partner_distance_cm")[0], d, rtol=1e-6)
