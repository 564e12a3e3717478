"""The simulated rig: bodies, motion, the Kinect tracker's error causes, clocks, the rig, report.

Controlled-geometry tests build true poses with :func:`forward_kinematics` from hand-made
:class:`PoseControls` and feed them to :class:`KinectTrackerSim` directly; rig-level tests use
short :func:`simulate` runs. Every random source is seeded.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusionkit.evaluation.sim_report import calibration_report
from fusionkit.geometry import RigidTransform
from fusionkit.sim.body import DEFAULT_BUILDS, BodyBuild, PoseControls, forward_kinematics
from fusionkit.sim.clock import SIM_EPOCH_NS, NodeClock
from fusionkit.sim.intrinsics import DEFAULT_SERIALS
from fusionkit.sim.kinect import KinectTrackerSim, TrackerOutput, TrackerParams
from fusionkit.sim.motion import (
    MOTION_TYPES,
    CaptureArea,
    MotionGenerator,
    _rest_hand,
    _Scripter,
    rest_state,
)
from fusionkit.sim.rig import (
    GRID_HZ,
    PersonSpec,
    RigSimulator,
    RigSpec,
    SensorSpec,
    default_rig,
    simulate,
)
from fusionkit.skeleton import (
    BONES,
    JOINT_COUNT,
    JOINT_NAMES,
    MIRROR,
    JointType,
    TrackingState,
    bone_lengths,
)

J = JointType
BUILD = DEFAULT_BUILDS[2]  # average-m, 1.78 m
FPS = 30.0
SENSOR_POS = (0.0, 1.0, 0.0)
TRACKED, INFERRED = int(TrackingState.Tracked), int(TrackingState.Inferred)


# --- helpers ---------------------------------------------------------------------------------


def sensor(position=SENSOR_POS, yaw_deg: float = 0.0, pitch_deg: float = 0.0, **kw) -> SensorSpec:
    """A Kinect at ``position``; yaw 0 looks along world +z."""
    return SensorSpec("kinect-t", DEFAULT_SERIALS[0], position, yaw_deg, pitch_deg, **kw)


CAM = sensor().cam2world


def heading_towards(xz, target_xz) -> float:
    """Heading (rad) of a person at floor point xz facing floor point target_xz."""
    d = np.asarray(target_xz, float) - np.asarray(xz, float)
    return float(np.arctan2(d[0], d[1]))


def standing(
    xz, heading: float, n: int, build: BodyBuild = BUILD, hand_l=None, hand_r=None
) -> np.ndarray:
    """(n, 25, 3) world joints of a person standing still at floor point xz."""
    rest = rest_state(build)
    hand_l = rest.hand_l if hand_l is None else np.asarray(hand_l, float)
    hand_r = rest.hand_r if hand_r is None else np.asarray(hand_r, float)
    ankle = np.array([0.0, -0.999 * build.leg_reach, 0.02])
    zero = np.zeros(n)
    controls = PoseControls(
        root=np.tile([xz[0], build.pelvis_height, xz[1]], (n, 1)),
        heading=np.full(n, heading),
        lean_fwd=zero,
        lean_side=zero,
        twist=zero,
        hand_l=np.tile(hand_l, (n, 1)),
        hand_r=np.tile(hand_r, (n, 1)),
        ankle_l=np.tile(ankle, (n, 1)),
        ankle_r=np.tile(ankle, (n, 1)),
        head_pitch=zero,
    )
    return forward_kinematics(build, controls)


def observe(
    W: np.ndarray, seed: int, params: TrackerParams | None = None, cam: RigidTransform = CAM
) -> TrackerOutput:
    """Run a fresh tracker on world joints (K, P, 25, 3)."""
    tracker = KinectTrackerSim(cam, W.shape[1], np.random.default_rng(seed), params, FPS)
    return tracker.observe(W)


def tracked_errors(
    out: TrackerOutput, W: np.ndarray, person: int = 0, cam: RigidTransform = CAM
) -> np.ndarray:
    """(frames tracked, 25) world-frame distance (m) between reported and true joints."""
    ok = out.tracked[:, person]
    reported = cam.apply(out.positions[ok, person])
    return np.linalg.norm(reported - W[ok, person], axis=-1)


def still_person_error(xz, heading: float, seeds=(1, 2, 3), seconds: float = 4.0) -> float:
    """Mean joint error (m) of a person standing still, pooled over independent tracker seeds."""
    n = int(seconds * FPS)
    W = standing(xz, heading, n)[:, None]
    errs = []
    for seed in seeds:
        e = tracked_errors(observe(W, seed), W)
        assert len(e) > 0.8 * n, "the person should be tracked almost all the time"
        errs.append(e)
    return float(np.concatenate(errs).mean())


@pytest.fixture(scope="module")
def natural_run():
    """30 s of natural movement on the default 4-sensor rig (shared by several tests)."""
    spec = default_rig(seed=0, motion="natural")
    return spec, simulate(spec, 30.0)


# --- error causes, controlled geometry -------------------------------------------------------


def test_error_larger_facing_away_than_facing_the_sensor():
    """Same spot (2.5 m, centre of view): a user with their back to the sensor is reported much
    worse than one facing it (labels swap), and even with the swap undone the noise is larger."""
    xz, sensor_xz = (0.0, 2.5), (0.0, 0.0)
    facing = heading_towards(xz, sensor_xz)
    e_facing = still_person_error(xz, facing)
    e_away = still_person_error(xz, facing + np.pi)
    assert e_away > 2.0 * e_facing

    n = int(4 * FPS)
    W = standing(xz, facing + np.pi, n)[:, None]
    unswapped = []
    for seed in (1, 2, 3):
        out = observe(W, seed)
        ok = out.tracked[:, 0]
        reported = CAM.apply(out.positions[ok, 0][:, MIRROR])
        unswapped.append(np.linalg.norm(reported - W[ok, 0], axis=-1))
    assert np.concatenate(unswapped).mean() > 1.15 * e_facing


def test_error_larger_far_than_at_the_sweet_spot():
    """Facing the sensor in the centre of view: mean joint error at 4.2 m exceeds that at 2.5 m."""
    e_near = still_person_error((0.0, 2.5), np.pi)
    e_far = still_person_error((0.0, 4.2), np.pi)
    assert e_far > 1.4 * e_near


def test_error_larger_at_the_field_of_view_edge_than_at_the_centre():
    """Same distance (2.5 m from the sensor), facing it: 28 degrees off-axis, with every joint
    still inside the 70.6 x 60 degree field of view, is reported worse than on the optical
    axis."""
    a = np.radians(28.0)
    edge = (2.5 * np.sin(a), 2.5 * np.cos(a))
    heading = heading_towards(edge, (0.0, 0.0))
    C = CAM.inverse().apply(standing(edge, heading, 1)[0])
    assert np.all(np.degrees(np.abs(np.arctan2(C[:, 0], C[:, 2]))) < 70.6 / 2)
    assert np.all(np.degrees(np.abs(np.arctan2(C[:, 1], C[:, 2]))) < 60.0 / 2)
    assert np.degrees(np.arctan2(C[:, 0], C[:, 2])).max() > 33.0  # near the border
    e_centre = still_person_error((0.0, 2.5), np.pi)
    e_edge = still_person_error(edge, heading)
    assert e_edge > 1.4 * e_centre


def test_facing_away_reports_a_mirrored_body():
    """Right arm raised overhead, left arm down. Facing the sensor the reported left wrist is at
    the true left wrist; with the back to the sensor the SDK fits a frontal body to the back, so
    the reported left wrist is at the true (raised) right wrist and the output is flagged
    mirrored."""
    n = int(3 * FPS)
    raised = np.array([-0.05, 0.97 * BUILD.arm_reach, 0.05])
    xz = (0.0, 2.5)
    facing = heading_towards(xz, (0.0, 0.0))
    for heading, mirrored in ((facing, False), (facing + np.pi, True)):
        W = standing(xz, heading, n, hand_r=raised)[:, None]
        assert W[0, 0, J.WristRight, 1] - W[0, 0, J.WristLeft, 1] > 0.9  # unambiguous pose
        out = observe(W, seed=7)
        ok = out.tracked[:, 0]
        assert ok.sum() > 0.8 * n
        assert np.all(out.mirrored[ok, 0] == mirrored)
        rep = CAM.apply(out.positions[ok, 0])
        to_left = np.median(np.linalg.norm(rep[:, J.WristLeft] - W[ok, 0, J.WristLeft], axis=-1))
        to_right = np.median(np.linalg.norm(rep[:, J.WristLeft] - W[ok, 0, J.WristRight], axis=-1))
        near, far = (to_right, to_left) if mirrored else (to_left, to_right)
        assert near < 0.2, f"mirrored={mirrored}: reported left wrist {near:.2f} m off"
        assert far > 0.8
        # the mirrored joints stay in the Tracked state most of the time
        assert np.mean(out.states[ok, 0, J.WristLeft] == TRACKED) > 0.8


def _swaying(seconds: float = 4.0):
    """A person swaying sideways (x = 0.6 sin(2 pi t / 1.5 s), up to 2.5 m/s) at 2.5 m, facing
    the sensor: world joints (n, 1, 25, 3) and the true sideways velocity (n,)."""
    n = int(seconds * FPS)
    t = np.arange(n) / FPS
    w = 2 * np.pi / 1.5
    x, v = 0.6 * np.sin(w * t), 0.6 * w * np.cos(w * t)
    W = np.stack([standing((xi, 2.5), np.pi, 1)[0] for xi in x])[:, None]
    return W, v


def _lag_slope(positions: np.ndarray, tracked: np.ndarray, W: np.ndarray, v: np.ndarray) -> float:
    """Regression slope (s) of the mean sideways error of the joints on the true velocity."""
    err_x = (CAM.apply(positions[tracked]) - W[tracked, 0])[..., 0].mean(axis=-1)
    return float(np.polyfit(v[tracked], err_x, 1)[0])


def test_fast_motion_trails_behind_with_whole_chunks():
    """A person swaying sideways: the reported joints trail the truth by lag_s * velocity
    (the tracker's temporal smoothing), so the sideways error regresses on velocity with slope
    -lag_s."""
    W, v = _swaying()
    for lag in (0.025, 0.045):
        out = observe(W, seed=3, params=TrackerParams(lag_s=(lag, lag)))
        slope = _lag_slope(out.positions[:, 0], out.tracked[:, 0], W, v)
        assert slope == pytest.approx(-lag, abs=0.008)


def test_fast_motion_trails_behind_when_observed_frame_by_frame():
    """The same sway observed one frame per observe() call must lag just as much: the error
    model must not depend on how frames are batched."""
    W, v = _swaying()
    tracker = KinectTrackerSim(CAM, 1, np.random.default_rng(3), TrackerParams(), FPS)
    assert 0.02 <= tracker.lag_s <= 0.045  # drawn for this sensor from the default range
    outs = [tracker.observe(W[k : k + 1]) for k in range(len(W))]
    tracked = np.concatenate([o.tracked[:, 0] for o in outs])
    positions = np.concatenate([o.positions[:, 0] for o in outs])
    assert _lag_slope(positions, tracked, W, v) == pytest.approx(-tracker.lag_s, abs=0.008)


# --- tracking: loss, re-acquisition, body limit ----------------------------------------------


@pytest.mark.parametrize(
    "away_xz",
    [(0.0, 5.0), (3.2, 2.5)],
    ids=["beyond-4.5m", "outside-field-of-view"],
)
def test_body_out_of_range_or_view_is_lost_and_reacquired_with_a_new_id(away_xz):
    """A person at 3 m is tracked; at 5 m (beyond 4.5 m) or 52 degrees off-axis (outside the
    70.6 degree view) the body is not tracked; back at 3 m it is re-acquired with a new id."""
    tracker = KinectTrackerSim(CAM, 1, np.random.default_rng(21), None, FPS)
    home = (0.0, 3.0)
    first = tracker.observe(standing(home, np.pi, 60)[:, None])
    away = tracker.observe(standing(away_xz, heading_towards(away_xz, (0, 0)), 30)[:, None])
    back = tracker.observe(standing(home, np.pi, 60)[:, None])

    assert not first.tracked[0, 0]  # acquisition takes a few frames
    assert first.tracked[-30:, 0].all()
    id_before = set(first.tracking_ids[first.tracked[:, 0], 0].tolist())
    assert len(id_before) == 1 and 0 not in id_before

    assert not away.tracked[:, 0].any()
    assert np.all(away.tracking_ids[:, 0] == 0)
    assert all(away.bodies(k) == () for k in range(len(away.tracked)))

    assert not back.tracked[0, 0]
    assert back.tracked[-30:, 0].all()
    id_after = set(back.tracking_ids[back.tracked[:, 0], 0].tolist())
    assert len(id_after) == 1 and 0 not in id_after
    assert id_after != id_before


def test_at_most_six_bodies_per_sensor():
    """Seven people spread across the view at 2-3.9 m: the sensor tracks six, dropping the
    farthest; with the limit raised to seven (control) all seven are trackable."""
    n = 90
    angles = np.radians(np.linspace(-25, 25, 7))
    depths = np.array([2.0, 3.6, 2.6, 3.0, 3.3, 2.3, 3.9])
    people = [
        standing((z * np.tan(a), z), heading_towards((z * np.tan(a), z), (0, 0)), n, b)
        for a, z, b in zip(angles, depths, DEFAULT_BUILDS * 2, strict=False)
    ]
    W = np.stack(people, axis=1)

    control = observe(W, seed=4, params=TrackerParams(max_bodies=7))
    assert control.tracked[-30:].sum(axis=1).min() == 7

    out = observe(W, seed=4)
    assert out.tracked.sum(axis=1).max() <= 6
    assert np.all(out.tracked[-30:].sum(axis=1) == 6)
    assert not out.tracked[:, int(np.argmax(depths))].any()
    for k in range(n):
        assert len(out.bodies(k)) == out.tracked[k].sum() <= 6


# --- tracking states, bone lengths (natural movement) ----------------------------------------


def test_tracking_states_correlate_only_loosely_with_error(natural_run):
    """Natural movement, 4 sensors: inferred joints are worse on average than tracked ones, yet a
    real share of *tracked* joints are off by more than 15 cm, mostly in mirrored frames."""
    spec, chunks = natural_run
    err, states, mirrored = [], [], []
    for s in spec.sensors:
        for c in chunks:
            sc = c.sensors[s.sensor_id]
            ok = sc.output.tracked[:, 0]
            rep = s.cam2world.apply(sc.output.positions[ok, 0])
            err.append(np.linalg.norm(rep - sc.truth_world[ok, 0], axis=-1))
            states.append(sc.output.states[ok, 0])
            mirrored.append(np.repeat(sc.output.mirrored[ok, 0][:, None], JOINT_COUNT, 1))
    err, states, mirrored = map(np.concatenate, (err, states, mirrored))
    tracked, inferred = states == TRACKED, states == INFERRED
    assert inferred.sum() > 100 and tracked.sum() > 10_000
    assert err[inferred].mean() > 1.5 * err[tracked].mean()
    big = err > 0.15
    assert big[tracked].mean() > 0.05
    assert big[tracked & mirrored].mean() > 2 * big[tracked & ~mirrored].mean()
    assert set(np.unique(states)) <= {INFERRED, TRACKED}


def test_reported_bone_lengths_vary_while_truth_is_constant():
    """A person standing still for 10 s: every true bone keeps its length exactly, while every
    reported bone's length varies over time by more than 0.5 cm (std over frames)."""
    n = int(10 * FPS)
    W = standing((0.0, 2.5), np.pi, n)[:, None]
    truth = bone_lengths(W[:, 0])
    np.testing.assert_allclose(truth.std(axis=0), 0.0, atol=1e-12)
    out = observe(W, seed=8)
    ok = out.tracked[:, 0]
    reported = bone_lengths(out.positions[ok, 0])
    std = reported.std(axis=0)
    for (p, c), s in zip(BONES, std, strict=True):
        assert s > 0.005, f"{JOINT_NAMES[p]}->{JOINT_NAMES[c]}: std {s * 100:.2f} cm"
    # on average the reported skeleton keeps roughly the true proportions
    np.testing.assert_allclose(np.median(reported, axis=0), truth[0], atol=0.06)


def test_bone_length_process_is_its_own_cause():
    """The tracker's bone-length process is a cause of its own, beyond per-joint drift: with a
    strong process (bone_sigma 0.15) the long limb bones vary clearly more than without one.
    (At the default 0.035 the per-joint drift dominates a limb bone's variation.)"""
    n = int(20 * FPS)
    W = standing((0.0, 2.5), np.pi, n)[:, None]
    limbs = [
        BONES.index((int(p), int(c)))
        for p, c in (
            (J.HipLeft, J.KneeLeft),
            (J.KneeLeft, J.AnkleLeft),
            (J.HipRight, J.KneeRight),
            (J.KneeRight, J.AnkleRight),
            (J.ShoulderLeft, J.ElbowLeft),
            (J.ShoulderRight, J.ElbowRight),
        )
    ]

    def limb_std(params: TrackerParams | None) -> float:
        out = observe(W, seed=21, params=params)
        return float(bone_lengths(out.positions[out.tracked[:, 0], 0])[:, limbs].std(axis=0).mean())

    with_process = limb_std(TrackerParams(bone_sigma=0.15))
    without = limb_std(TrackerParams(bone_sigma=0.0))
    assert with_process > 1.3 * without, (with_process, without)


def test_truth_keeps_limb_and_trunk_bone_lengths_in_natural_motion(natural_run):
    """In natural movement the IK keeps every true bone (except the thumbs, see below) at the
    build's length: trunk, arms, legs, feet, hands."""
    spec, chunks = natural_run
    X = np.concatenate([c.truth_positions[:, 0] for c in chunks])
    L = bone_lengths(X)
    thumbs = [i for i, (_, c) in enumerate(BONES) if c in (J.ThumbLeft, J.ThumbRight)]
    others = [i for i in range(len(BONES)) if i not in thumbs]
    np.testing.assert_allclose(L[:, others].std(axis=0), 0.0, atol=1e-9)
    b = spec.people[0].build
    i_thigh = BONES.index((int(J.HipLeft), int(J.KneeLeft)))
    i_forearm = BONES.index((int(J.ElbowRight), int(J.WristRight)))
    assert L[0, i_thigh] == pytest.approx(b.thigh, abs=1e-9)
    assert L[0, i_forearm] == pytest.approx(b.forearm, abs=1e-9)


def test_truth_keeps_thumb_bone_length(natural_run):
    """The thumb is a rigid bone too: its true length must not change with the pose."""
    _, chunks = natural_run
    X = np.concatenate([c.truth_positions[:, 0] for c in chunks])
    L = bone_lengths(X)
    for side in (J.ThumbLeft, J.ThumbRight):
        i = [c for _, c in BONES].index(int(side))
        assert L[:, i].std() < 1e-6, f"{side.name}: {L[:, i].min():.4f}-{L[:, i].max():.4f} m"


# --- people and motion -----------------------------------------------------------------------


def _standing_head_height(b: BodyBuild) -> float:
    return float(standing((0, 0), 0.0, 1, b)[0, J.Head, 1])


def test_default_builds_span_heights():
    """DEFAULT_BUILDS: at least five distinct heights spanning about 1.55-1.95 m, varied
    proportions, and each stands with its Head joint between 85 % and 100 % of its height."""
    heights = sorted({b.height_m for b in DEFAULT_BUILDS})
    assert len(heights) >= 5
    assert 1.50 <= heights[0] <= 1.60
    assert 1.90 <= heights[-1] <= 2.00
    assert len({b.name for b in DEFAULT_BUILDS}) == len(DEFAULT_BUILDS)
    assert len({(b.leg_ratio, b.arm_ratio, b.shoulder_ratio) for b in DEFAULT_BUILDS}) >= 4
    for b in DEFAULT_BUILDS:
        assert 0.85 * b.height_m < _standing_head_height(b) < b.height_m, b.name


def test_build_rejects_a_non_human_height():
    """A build outside 1.2-2.2 m is refused with a message naming height_m."""
    with pytest.raises(ValueError, match="height_m"):
        BodyBuild("giant", 2.6)


def test_taller_builds_stand_taller():
    """Ordered by height_m, the builds' standing Head joints are ordered the same way."""
    builds = sorted(DEFAULT_BUILDS, key=lambda b: b.height_m)
    heads = [_standing_head_height(b) for b in builds]
    assert np.all(np.diff(heads) > 0), dict(zip([b.name for b in builds], heads, strict=True))


def test_standing_head_joint_is_a_half_head_below_the_crown():
    """The Head joint (centre of the head) is at least ~5 % of the height below the top of the
    head, which is at height_m for a person standing upright."""
    for b in DEFAULT_BUILDS:
        head_y = _standing_head_height(b)
        assert head_y <= 0.95 * b.height_m, f"{b.name}: head joint {head_y:.3f} m"


@pytest.mark.parametrize("motion", MOTION_TYPES)
def test_every_motion_type_runs_and_stays_in_the_capture_area(motion):
    """20 s of each motion type: the pelvis stays within (or within 30 cm of) the 4 x 4 m area,
    no joint leaves it by more than an arm, the feet stay on the floor (one foot within a few cm
    of it nearly always, never below it), and the person actually moves."""
    spec = default_rig(n_sensors=1, motion=motion, seed=3)
    chunks = simulate(spec, 20.0, chunk_s=7.0)
    X = np.concatenate([c.truth_positions[:, 0] for c in chunks])
    assert X.shape == (20 * spec.truth_hz, JOINT_COUNT, 3)
    assert np.all(np.isfinite(X))
    area = spec.area
    pelvis = X[:, J.SpineBase]
    assert np.all(np.abs(pelvis[:, 0]) <= area.half_x + 0.3)
    assert np.all(np.abs(pelvis[:, 2]) <= area.half_z + 0.3)
    assert np.all(np.abs(X[..., 0]) <= area.half_x + 1.0)
    assert np.all(np.abs(X[..., 2]) <= area.half_z + 1.0)
    feet_y = X[:, [J.AnkleLeft, J.FootLeft, J.AnkleRight, J.FootRight], 1]
    lowest = feet_y.min(axis=1)
    assert lowest.min() > -0.01  # never through the floor
    assert np.mean(lowest < 0.08) > 0.95  # standing on it (jumps excepted)
    assert lowest.max() < 0.4
    assert np.all(X[:, J.Head, 1] > 0.9)  # upright or squatting, not lying down
    moved = np.linalg.norm(X - X[0], axis=-1).max()
    assert moved > 0.3
    out = np.concatenate([c.sensors["kinect-0"].output.tracked[:, 0] for c in chunks])
    assert out.mean() > 0.5


def test_motion_types_follow_their_scripts():
    """frontal walks towards/away from sensor 0 facing it; lateral moves sideways about 2.5 m in
    front of it; circle walks a ~1.3 m circle around the centre."""
    spec = default_rig(n_sensors=4, seed=5)
    s0 = np.array([spec.sensors[0].position[0], spec.sensors[0].position[2]])

    def pelvis_and_heading(motion):
        gen = MotionGenerator(
            motion, BUILD, np.random.default_rng(9), fs=GRID_HZ, area=spec.area, sensor_xz=s0
        )
        c = gen.take(30 * GRID_HZ)
        return c.root[:, [0, 2]], c.heading

    xz, heading = pelvis_and_heading("frontal")
    dist = np.linalg.norm(xz - s0, axis=1)
    assert dist.max() - dist.min() > 1.5
    to_sensor = np.arctan2(s0[0] - xz[:, 0], s0[1] - xz[:, 1])
    off = np.abs((heading - to_sensor + np.pi) % (2 * np.pi) - np.pi)
    assert np.median(off) < np.radians(10)

    xz, _ = pelvis_and_heading("lateral")
    toward = s0 / np.linalg.norm(s0)
    depth = (s0 - xz) @ toward
    side = xz @ np.array([toward[1], -toward[0]])
    assert np.all(np.abs(depth[10 * GRID_HZ :] - 2.5) < 0.3)
    assert side.max() - side.min() > 1.0

    xz, _ = pelvis_and_heading("circle")
    r = np.linalg.norm(xz, axis=1)[10 * GRID_HZ :]
    assert np.all(np.abs(r - 1.3) < 0.35)
    angle = np.unwrap(np.arctan2(xz[:, 0], xz[:, 1]))
    assert abs(angle[-1] - angle[0]) > np.pi  # it goes round


def test_motion_generator_is_seamless_across_takes():
    """take(a) then take(b) gives exactly the controls of one take(a + b)."""
    one = MotionGenerator("natural", BUILD, np.random.default_rng(12)).take(2000)
    gen = MotionGenerator("natural", BUILD, np.random.default_rng(12))
    parts = [gen.take(700), gen.take(1300)]
    for f in dataclasses.fields(PoseControls):
        np.testing.assert_array_equal(
            np.concatenate([getattr(p, f.name) for p in parts]), getattr(one, f.name)
        )
    with pytest.raises(ValueError, match="motion"):
        MotionGenerator("moonwalk", BUILD, np.random.default_rng(0))


def test_pointing_aims_mostly_towards_the_arms_own_side():
    """A pointing arm is aimed 'mostly forward, towards the arm's side': the held target of the
    pointing hand lies on that arm's side of its shoulder in most gestures."""
    rng = np.random.default_rng(13)
    own_side = []
    for _ in range(150):
        sc = _Scripter(BUILD, CaptureArea(), rng, 240.0, rest_state(BUILD))
        sc.point()
        c = sc.controls()
        dl = np.linalg.norm(c.hand_l - _rest_hand(BUILD, +1), axis=1)
        dr = np.linalg.norm(c.hand_r - _rest_hand(BUILD, -1), axis=1)
        side, hand, d = (-1.0, c.hand_r, dr) if dr.max() > dl.max() else (1.0, c.hand_l, dl)
        own_side.append(side * hand[np.argmax(d), 0] > 0)
    assert np.mean(own_side) > 0.6


# --- rig: determinism, clocks, frame timing --------------------------------------------------


def _all_arrays(chunks):
    out = []
    for c in chunks:
        out += [c.truth_t_ns, c.truth_positions, c.person_ids]
        for sid in sorted(c.sensors):
            s = c.sensors[sid]
            o = s.output
            out += [s.seq, s.t_true_ns, s.t_capture_ns, s.t_arrival_ns, s.truth_world]
            out += [o.positions, o.states, o.tracked, o.tracking_ids, o.mirrored, o.orientations]
    return out


def test_same_seed_gives_identical_output_and_different_seed_differs():
    """Simulating the same spec twice gives bit-identical output; changing only the seed changes
    the motion, the tracker output and the delivery times."""
    spec = default_rig(n_sensors=2, n_people=2, seed=4)
    first = simulate(spec, 3.0, chunk_s=1.5)
    a, b = _all_arrays(first), _all_arrays(simulate(spec, 3.0, chunk_s=1.5))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)

    c0 = first[0]
    o0 = simulate(dataclasses.replace(spec, seed=5), 3.0, chunk_s=1.5)[0]
    assert not np.allclose(c0.truth_positions, o0.truth_positions)
    s, t = c0.sensors["kinect-0"], o0.sensors["kinect-0"]
    assert not np.allclose(s.output.positions, t.output.positions)
    assert not np.array_equal(s.t_arrival_ns, t.t_arrival_ns)
    np.testing.assert_array_equal(s.t_true_ns, t.t_true_ns)  # the rig itself is the same


def test_adding_a_sensor_does_not_change_the_motion_or_the_other_sensors():
    """Random streams are spawned per person and per sensor: a rig with one more sensor has the
    same true motion and the same output from the sensors it shares."""
    spec = default_rig(n_sensors=3, n_people=2, seed=10)
    fewer = dataclasses.replace(spec, sensors=spec.sensors[:2])
    a, b = simulate(spec, 2.0)[0], simulate(fewer, 2.0)[0]
    np.testing.assert_array_equal(a.truth_positions, b.truth_positions)
    for sid in b.sensors:
        np.testing.assert_array_equal(
            a.sensors[sid].output.positions, b.sensors[sid].output.positions
        )
        np.testing.assert_array_equal(a.sensors[sid].output.states, b.sensors[sid].output.states)


def test_truth_and_frame_times_do_not_depend_on_chunking():
    """The motion and the sensors' frame times are the same whether 4 s are simulated in one
    chunk or in uneven pieces."""
    spec = default_rig(n_sensors=2, seed=6)
    whole = simulate(spec, 4.0, chunk_s=4.0)
    pieces = simulate(spec, 4.0, chunk_s=1.3)
    cat = np.concatenate
    np.testing.assert_array_equal(
        cat([c.truth_t_ns for c in pieces]), cat([c.truth_t_ns for c in whole])
    )
    np.testing.assert_allclose(
        cat([c.truth_positions for c in pieces]),
        cat([c.truth_positions for c in whole]),
        atol=1e-12,
    )
    for sid in whole[0].sensors:
        for f in ("seq", "t_true_ns", "t_capture_ns"):
            np.testing.assert_array_equal(
                cat([getattr(c.sensors[sid], f) for c in pieces]),
                cat([getattr(c.sensors[sid], f) for c in whole]),
            )
        np.testing.assert_allclose(
            cat([c.sensors[sid].truth_world for c in pieces]),
            cat([c.sensors[sid].truth_world for c in whole]),
            atol=1e-9,
        )


def test_clock_offsets_and_drift_appear_in_capture_timestamps():
    """t_capture_ns - t_true_ns is each sensor's clock offset plus its drift times the elapsed
    time; the offset shows at the start, the drift as the slope; on the sensor's own clock the
    frame period is exactly 1/30 s."""
    clocks = {
        "fast": NodeClock(offset_ns=40_000_000, drift_ppm=30.0),
        "slow": NodeClock(offset_ns=-25_000_000, drift_ppm=-45.0),
        "exact": NodeClock(),
    }
    sensors = tuple(
        SensorSpec(
            sid, DEFAULT_SERIALS[i], (3.0 * i - 3.0, 1.0, 3.0), 180.0, clock=clk, phase_s=0.01 * i
        )
        for i, (sid, clk) in enumerate(clocks.items())
    )
    spec = RigSpec(sensors, (PersonSpec(0, BUILD, "bending"),), seed=2)
    sim = RigSimulator(spec)
    chunks = [sim.step(2.0), sim.step(2.0)]
    for sid, clk in clocks.items():
        t_true = np.concatenate([c.sensors[sid].t_true_ns for c in chunks])
        t_cap = np.concatenate([c.sensors[sid].t_capture_ns for c in chunks])
        elapsed = (t_true - SIM_EPOCH_NS).astype(np.float64)
        expected = clk.offset_ns + elapsed * clk.drift_ppm * 1e-6
        np.testing.assert_allclose(t_cap - t_true, expected, rtol=0, atol=1.0)
        assert abs((t_cap[0] - t_true[0]) - clk.offset_ns) < 2_000  # offset dominates at start
        slope = np.polyfit(elapsed * 1e-9, (t_cap - t_true).astype(np.float64), 1)[0]
        assert slope == pytest.approx(clk.drift_ppm * 1e3, abs=1.0)  # ns per s = ppm * 1e3
        period = np.diff(t_cap)
        assert np.all(np.abs(period - 1e9 / 30) <= 2.0)  # three integer roundings
        np.testing.assert_allclose(clk.true_ns(t_cap), t_true, rtol=0, atol=1)


def test_node_clock_round_trip():
    """NodeClock.true_ns inverts local_ns to the nanosecond over an hour."""
    rng = np.random.default_rng(30)
    clk = NodeClock(int(rng.uniform(-5e7, 5e7)), float(rng.uniform(-50, 50)))
    t = SIM_EPOCH_NS + rng.integers(0, 3600 * 10**9, 1000)
    assert np.all(np.abs(clk.true_ns(clk.local_ns(t)) - t) <= 1)
    assert isinstance(clk.local_ns(SIM_EPOCH_NS), int)
    assert clk.local_ns(SIM_EPOCH_NS) == SIM_EPOCH_NS + clk.offset_ns


def test_frames_at_30_fps_with_random_phases_gap_free_seq_and_truth_at_120_hz():
    """Two consecutive steps: each sensor delivers ~30 frames/s starting at its own random phase
    (within one frame period), seq numbers run on without a gap across the chunk boundary,
    capture times increase by one period, and truth comes at 120 Hz; the truth a sensor frame
    carries matches the 120 Hz truth at that instant."""
    spec = default_rig(n_sensors=4, seed=8)
    sim = RigSimulator(spec)
    chunks = [sim.step(1.7), sim.step(1.3)]
    duration = 3.0
    phases = []
    for s in spec.sensors:
        sc = [c.sensors[s.sensor_id] for c in chunks]
        seq = np.concatenate([x.seq for x in sc])
        t_true = np.concatenate([x.t_true_ns for x in sc])
        np.testing.assert_array_equal(seq, np.arange(len(seq)))
        assert len(sc[0].seq) > 0 and sc[1].seq[0] == sc[0].seq[-1] + 1
        assert abs(len(seq) - FPS * duration) <= 1
        period = 1e9 / s.fps / (1 + s.clock.drift_ppm * 1e-6)
        assert np.all(np.abs(np.diff(t_true) - period) <= 1.0)
        phase = t_true[0] - spec.epoch_ns
        assert 0 <= phase < 1e9 / 30
        assert phase == round(s.phase_s * 1e9)
        phases.append(phase)
        arrival = np.concatenate([x.t_arrival_ns for x in sc])
        assert np.all(arrival > t_true)
    assert len(set(phases)) == len(phases)  # each sensor has its own phase

    truth_t = np.concatenate([c.truth_t_ns for c in chunks])
    truth_x = np.concatenate([c.truth_positions for c in chunks])
    assert len(truth_t) == round(duration * spec.truth_hz) == 360
    assert np.all(np.abs(np.diff(truth_t) - 1e9 / 120) <= 1.0)
    assert truth_t[0] == spec.epoch_ns
    for s in spec.sensors:
        sc = [c.sensors[s.sensor_id] for c in chunks]
        t = np.concatenate([x.t_true_ns for x in sc])
        tw = np.concatenate([x.truth_world for x in sc])
        inside = t <= truth_t[-1]
        interp = np.stack(
            [
                np.interp(t[inside], truth_t, truth_x[:, 0, j, a])
                for j in range(JOINT_COUNT)
                for a in range(3)
            ],
            -1,
        ).reshape(-1, JOINT_COUNT, 3)
        np.testing.assert_allclose(tw[inside, 0], interp, atol=0.003)


def test_body_frames_and_truth_frames_expose_what_the_sdk_and_truth_hold():
    """SensorChunk.body_frames: one BodyFrame per capture with the node-clock timestamp and only
    the tracked bodies; SimChunk.truth_frames: one TruthFrame per 120 Hz sample."""
    spec = default_rig(n_sensors=1, n_people=2, seed=9)
    chunk = simulate(spec, 2.0)[0]
    sc = chunk.sensors["kinect-0"]
    frames = sc.body_frames()
    assert len(frames) == len(sc.seq)
    for k, f in enumerate(frames):
        assert f.sensor_id == "kinect-0" and f.seq == sc.seq[k]
        assert f.t_capture_ns == sc.t_capture_ns[k]
        assert len(f.bodies) == sc.output.tracked[k].sum()
        for body in f.bodies:
            assert body.tracking_id != 0
            np.testing.assert_allclose(np.linalg.norm(body.orientations, axis=1), 1.0, atol=1e-9)
    assert any(f.bodies for f in frames)
    truth = chunk.truth_frames()
    assert len(truth) == len(chunk.truth_t_ns) == 2 * spec.truth_hz
    assert truth[0].positions.shape == (2, JOINT_COUNT, 3)
    np.testing.assert_array_equal(truth[0].person_ids, [0, 1])


def test_rig_spec_validation():
    """RigSpec refuses no sensors, duplicate sensor ids, unknown motions and bad truth rates."""
    s = sensor()
    person = PersonSpec(0, BUILD)
    with pytest.raises(ValueError, match="sensor"):
        RigSpec((), (person,))
    with pytest.raises(ValueError, match="unique"):
        RigSpec((s, s), (person,))
    with pytest.raises(ValueError, match="motion"):
        RigSpec((s,), (PersonSpec(0, BUILD, "moonwalk"),))
    with pytest.raises(ValueError, match="truth_hz"):
        RigSpec((s,), (person,), truth_hz=100)
    with pytest.raises(ValueError, match="duration_s"):
        simulate(RigSpec((s,), (person,)), 0.0)


# --- calibration report ----------------------------------------------------------------------


def test_calibration_report_on_a_short_run():
    """60 s of natural movement on the default rig: the report has the paper's figures, one entry
    per joint, and the paper's shape: the right wrist is far worse than the spine, the mean of
    tracked joints over 4 sensors is better than a single Kinect."""
    r = calibration_report(default_rig(seed=0), duration_s=60.0)
    for key in ("single_kinect_mean_cm", "tracked_mean_cm", "per_joint_cm", "spine_cm"):
        assert key in r
    assert list(r["per_joint_cm"]) == list(JOINT_NAMES)
    assert all(np.isfinite(v) and v > 0 for v in r["per_joint_cm"].values())
    pj = r["per_joint_cm"]
    assert pj["WristRight"] > 2 * pj["SpineMid"]
    assert r["right_wrist_cm"] == pj["WristRight"]
    assert r["right_wrist_cm"] > 2 * r["spine_cm"]
    assert 0 < r["tracked_mean_cm"] < r["single_kinect_mean_cm"]
    assert r["rig"]["duration_s"] == pytest.approx(60.0)
    assert r["tracked_coverage"] > 0.9
    assert sum(v["frames"] for v in r["per_sensor"].values()) > 0.5 * 4 * 60 * 30


def test_a_skipped_stretch_leaves_the_people_and_the_frame_numbers_where_a_full_run_has_them():
    """RigSimulator.skip (a capture process restarted mid-scene): after skipping 30 s the
    people are where an uninterrupted run has them, and each sensor's next frame number and
    time are the same; only the trackers' noise differs."""
    spec = default_rig(seed=4)
    full, skipped = RigSimulator(spec), RigSimulator(spec)
    for _ in range(30):
        full.step(1.0)
    skipped.skip(30.0)
    a, b = full.step(0.5), skipped.step(0.5)
    np.testing.assert_array_equal(a.truth_t_ns, b.truth_t_ns)
    np.testing.assert_allclose(a.truth_positions, b.truth_positions, atol=1e-9)
    for sid, sa in a.sensors.items():
        sb = b.sensors[sid]
        np.testing.assert_array_equal(sa.seq, sb.seq)
        np.testing.assert_array_equal(sa.t_true_ns, sb.t_true_ns)
        np.testing.assert_allclose(sa.truth_world, sb.truth_world, atol=1e-9)
    assert skipped.time_s == full.time_s == 30.5
    skipped.skip(0.0)  # nothing to skip: nothing changes
    assert skipped.time_s == 30.5


@pytest.mark.parametrize("chunk", [1, 3, 300])
def test_tracker_noise_keeps_its_correlation_time_whatever_the_chunks(chunk):
    """The tracker's Ornstein-Uhlenbeck noise has lag-1 autocorrelation a = exp(-dt / tau) and
    unit variance however it is stepped: the live capture steps 3 frames at a time, the
    evaluations 300 (a filter state carried wrongly across chunks decayed it once more per
    chunk, a^2 at every frame for chunks of 1)."""
    from fusionkit.sim.kinect import _OU

    ou = _OU((64,), tau_s=0.5, dt_s=1 / 30, rng=np.random.default_rng(7))
    y = np.concatenate([ou.step(chunk) for _ in range(6000 // chunk)])  # (6000, 64)
    lag1 = np.mean(y[1:] * y[:-1]) / np.mean(y * y)
    assert lag1 == pytest.approx(ou.a, abs=0.01), (lag1, ou.a, ou.a**2)
    assert np.var(y) == pytest.approx(1.0, abs=0.1)
    assert ou.step(0).shape == (0, 64)
