"""The registration core on constructed data: filter, cloud, solve, chaining, commands, state."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.geometry import RigidTransform, look_at, rotation_angle_deg
from fusionkit.registration.cloud import PairCloud, _cell_keys
from fusionkit.registration.registrar import (
    CommandError,
    Registrar,
    RegistrarSettings,
)
from fusionkit.registration.relative import relative_skeleton_filter
from fusionkit.registration.solve import correct_depth, diversity, solve_pair
from fusionkit.registration.store import StateFileError, load_state, save_state
from fusionkit.sim.rig import RigSimulator, default_rig
from fusionkit.skeleton import JOINT_COUNT, MIRROR, JointType

J = JointType
TRACKED = np.full(JOINT_COUNT, 2, dtype=np.int8)


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    """(N, 25, 3) true world skeletons of one person walking about (120 Hz, 40 s)."""
    sim = RigSimulator(default_rig(seed=3))
    return sim.step(40.0).truth_positions[:, 0]


def _cam(position, target) -> RigidTransform:
    return RigidTransform(
        look_at(np.array(position, float), np.array(target, float)),
        np.array(position, float),
        "cam",
        "world",
    )


def _random_transform(rng) -> RigidTransform:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(axis * rng.uniform(0.3, 2.5)).as_matrix()
    return RigidTransform(R, rng.uniform(-3, 3, 3), "b", "a")


# -- relative-skeleton filter ---------------------------------------------------------------


def test_filter_passes_the_same_pose_and_recovers_the_rotation(poses):
    rng = np.random.default_rng(0)
    T = _random_transform(rng)
    dst = poses[100]
    src = T.inverse().apply(dst)
    res = relative_skeleton_filter(src, dst, np.ones(JOINT_COUNT, bool))
    assert res.passed and res.translation_m < 1e-9 and res.dropped == 0
    assert res.joints.all()  # the root too: all its bones survived
    assert rotation_angle_deg(res.rotation, T.rotation) < 1e-6


def test_filter_drops_bones_until_the_translation_passes(poses):
    dst = poses[200].copy()
    src = dst.copy()
    # Four limbs tracked badly from their base on: each shifts one bone (the base's) by
    # 20 cm, and together they move the bones' centroid by ~3 cm.
    chains = {
        J.ElbowRight: (J.ElbowRight, J.WristRight, J.HandRight, J.HandTipRight, J.ThumbRight),
        J.KneeLeft: (J.KneeLeft, J.AnkleLeft, J.FootLeft),
        J.Head: (J.Head,),
        J.WristLeft: (J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft),
    }
    for chain in chains.values():
        src[list(chain)] += np.array([0.12, -0.1, 0.12])
    usable = np.ones(JOINT_COUNT, bool)
    first = relative_skeleton_filter(
        src, dst, usable, max_translation_m=1.0, max_bone_residual_m=None
    )
    res = relative_skeleton_filter(src, dst, usable, max_bone_residual_m=None)
    assert first.translation_m > 0.02 and first.dropped == 0
    assert res.passed and res.translation_m <= 0.02 and res.dropped >= 1
    dropped = [int(j) for j in np.flatnonzero(~res.joints) if j != 0]
    assert set(dropped) <= {int(j) for j in chains}  # only wrong bones went
    assert res.joints[[J.SpineMid, J.SpineShoulder, J.ElbowLeft, J.KneeRight]].all()


def test_one_wrong_bone_needs_the_residual_test(poses):
    """A single bone 30 cm off moves the centroid of 24 bones by ~1.3 cm: the paper's
    translation test alone lets it through, the per-bone residual test does not."""
    dst = poses[300].copy()
    src = dst.copy()
    for j in (J.ElbowRight, J.WristRight, J.HandRight, J.HandTipRight, J.ThumbRight):
        src[j] += np.array([0.25, -0.1, 0.15])  # only the upper-arm bone changes
    usable = np.ones(JOINT_COUNT, bool)
    paper = relative_skeleton_filter(src, dst, usable, max_bone_residual_m=None)
    ours = relative_skeleton_filter(src, dst, usable)
    assert paper.passed and paper.joints[J.ElbowRight]
    assert ours.passed and not ours.joints[J.ElbowRight] and ours.joints[J.WristRight]


def test_filter_rejects_two_different_people():
    sim = RigSimulator(default_rig(seed=2, n_people=2))
    truth = sim.step(3.0).truth_positions[-1]
    a, b = truth[0], truth[1]  # different builds and poses
    res = relative_skeleton_filter(a, b + 0.0, np.ones(JOINT_COUNT, bool), max_bone_residual_m=0.05)
    same = relative_skeleton_filter(a, a, np.ones(JOINT_COUNT, bool))
    assert same.passed
    assert not res.passed or res.dropped >= 6


def test_filter_refuses_when_too_few_bones_are_usable(poses):
    usable = np.zeros(JOINT_COUNT, bool)
    usable[[J.SpineBase, J.SpineMid, J.SpineShoulder, J.Neck]] = True
    res = relative_skeleton_filter(poses[0], poses[0], usable, min_bones=6)
    assert not res.passed and not res.joints.any()


# -- point cloud ------------------------------------------------------------------------------


def test_cloud_keeps_a_bounded_sample_per_cell():
    cloud = PairCloud(capacity=1000, cell_m=0.2, per_cell=5)
    p = np.zeros((1, 3))
    for k in range(400):  # a user standing still: the same cell over and over
        cloud.add(p, p + 0.01, np.ones(1), np.array([3]), k)
    assert len(cloud) == 5
    times = cloud.times()
    assert times.max() - times.min() > 100  # a sample over the whole stay, not the last 5
    for k in range(3000):  # a moving user fills new cells until capacity
        q = np.array([[k * 0.25, 0.0, 0.0]])
        cloud.add(q, q, np.ones(1), np.array([3]), 1000 + k)
    assert len(cloud) == 1000


def test_cloud_index_is_bounded_by_its_capacity_however_many_cells_were_visited():
    """A user walking through ever new places for a long time (issue 17: the registrar grew
    8 MB a minute with 3 people): the cells whose pairs were all replaced are forgotten, so
    the index holds at most ``capacity`` cells; the pairs and cells stay consistent while
    slots are reused, also when a reused slot was its own cell's last."""
    rng = np.random.default_rng(1)
    cloud = PairCloud(capacity=200, cell_m=0.2, per_cell=3)
    for k in range(5000):
        q = rng.uniform(-50.0, 50.0, (4, 3))  # 4 pairs in (mostly) new cells every frame
        cloud.add(q, q, np.ones(4), rng.integers(0, 25, 4), k)
        if k % 500 == 0:
            assert cloud.cell_count <= len(cloud) <= 200
    assert len(cloud) == 200 and cloud.cell_count <= 200
    # a few cells visited again and again while the rest is replaced: still consistent
    for k in range(3000):
        q = np.array([[0.05, 0.05, 0.05]]) + (k % 2) * 0.3
        cloud.add(q, q, np.ones(1), np.array([k % 3]), 10_000 + k)
    assert cloud.cell_count <= 200 and len(cloud) == 200


def _check_index(cloud: PairCloud) -> None:
    """Every used slot is in exactly its cell's row, every row's slots point back at it, and
    every pair lies in its row's cell."""
    rows = set(cloud._row_of.values())
    assert len(rows) == len(cloud._row_of) == cloud._rows_used
    k = cloud._stride  # a row's width in the slot table: per_cell, at most the capacity
    held = []
    for key, row in cloud._row_of.items():
        n = cloud._row_len[row]
        assert 1 <= n <= min(k, cloud.per_cell) and cloud._row_key[row] == key
        slots = list(cloud._row_slots[row * k : row * k + n])
        held += slots
        for slot in slots:
            assert cloud._slot_row[slot] == row
            q, joint = cloud._q[slot : slot + 1], cloud._joint[slot : slot + 1]
            assert int(_cell_keys(joint, q, cloud.cell_m)[0]) == key
    assert sorted(held) == list(range(len(cloud)))  # each used slot once, no other


def test_cloud_index_stays_consistent_while_its_slots_are_reused():
    rng = np.random.default_rng(4)
    cloud = PairCloud(capacity=300, cell_m=0.2, per_cell=4)
    for k in range(3000):
        # a few busy cells (reservoir replacements) among many passing ones (slot reuse)
        q = np.where(
            rng.random((6, 1)) < 0.5, rng.uniform(0, 0.35, (6, 3)), rng.uniform(-9, 9, (6, 3))
        )
        cloud.add(q, q + 1, np.ones(6), rng.integers(0, 3, 6), k)
        if k % 250 == 0:
            _check_index(cloud)
    _check_index(cloud)
    P, Q, w, joints = cloud.arrays()
    np.testing.assert_allclose(Q, P + 1)  # each slot's data written together


def test_a_full_cloud_of_the_registrars_size_takes_under_11_mb():
    """The registrar keeps one cloud per sensor pair (6 for 4 sensors); its index took 16 MB
    per full cloud with tuple keys, lists and a second dict of counts (issue 17's soak: the
    registrar grew 56 MB in 6 minutes with 3 people), about 9.8 MB now."""
    import tracemalloc

    rng = np.random.default_rng(0)
    tracemalloc.start()
    try:
        cloud = PairCloud()  # the registrar's: 40,000 pairs
        for k in range(1700):
            q = rng.uniform([-3, -1, 0], [3, 1.5, 6], (25, 3))
            cloud.add(q, q, np.ones(25), np.arange(25), k)
        used, _peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(cloud) == 40_000 and cloud.cell_count > 35_000
    assert used < 11e6, f"{used / 1e6:.1f} MB"


def test_a_solve_fits_a_uniform_sample_of_a_fuller_cloud():
    """solve_samples: a cloud fuller than it is solved on a sample of it without repeats
    (issue 17: the full 40,000 pairs' copies grew the registrar 60 MB and took 2.7 x the
    time); a cloud that holds no more is solved whole."""
    rng = np.random.default_rng(3)
    cloud = PairCloud(capacity=5000, per_cell=10**6)
    p = rng.normal(size=(5000, 3))
    cloud.add(p, p + 1.0, np.ones(5000), rng.integers(0, 25, 5000), 7)
    (P, Q, w, joints), t = cloud.sample(1200)
    assert len(P) == len(Q) == len(w) == len(joints) == len(t) == 1200
    rows = [int(np.flatnonzero((p == x).all(axis=1))[0]) for x in P]
    assert len(set(rows)) == 1200 and rows == sorted(rows)  # distinct, in slot order
    np.testing.assert_array_equal(Q, P + 1.0)  # pairs kept together
    # uniform: the sample's mean slot is the cloud's (sd of the mean ~ 42 slots)
    assert abs(np.mean(rows) - 2499.5) < 200
    (Pall, *_), _ = cloud.sample(5000)
    np.testing.assert_array_equal(Pall, cloud.arrays()[0])
    with pytest.raises(ValueError, match="solve_samples"):
        RegistrarSettings(solve_samples=1000)  # fewer than registered_samples (1500)


def test_cloud_refuses_bad_sizes():
    with pytest.raises(ValueError, match="capacity"):
        PairCloud(capacity=0)


# -- solve ------------------------------------------------------------------------------------


def test_solve_recovers_a_transform_despite_outliers():
    rng = np.random.default_rng(1)
    T = _random_transform(rng)
    Q = rng.uniform([-2, -1, 1], [2, 1, 5], (3000, 3))
    P = T.inverse().apply(Q) + rng.normal(0, 0.01, Q.shape)
    bad = rng.random(len(P)) < 0.15
    P[bad] += rng.uniform(-0.5, 0.5, (bad.sum(), 3))
    joints = rng.integers(0, JOINT_COUNT, len(P))
    sol = solve_pair(P, Q, np.ones(len(P)), joints, depth_bias="off")
    assert rotation_angle_deg(sol.transform.rotation, T.rotation) < 0.1
    assert np.linalg.norm(sol.transform.translation - T.translation) < 0.005
    assert sol.inliers < 0.9 * len(P)  # the outliers were left out
    assert sol.rms_m < 0.03


def _biased_views(poses, beta, cam_a, cam_b, rng, noise=0.005):
    """Both cameras' view of every 6th pose, each joint pulled toward its camera by beta."""
    from fusionkit.registration.solve import DEPTH_GROUPS

    X = poses[::6].reshape(-1, 3)
    joints = np.tile(np.arange(JOINT_COUNT), len(poses[::6]))
    out = []
    for cam in (cam_b, cam_a):
        C = cam.inverse().apply(X)
        ray = C / np.linalg.norm(C, axis=1, keepdims=True)
        out.append(
            C
            - np.asarray(beta)[DEPTH_GROUPS[joints]][:, None] * ray
            + rng.normal(0, noise, C.shape)
        )
    return out[0], out[1], joints


def test_depth_bias_is_estimated_for_sensors_at_an_angle(poses):
    rng = np.random.default_rng(2)
    cam_a, cam_b = _cam((0, 1, -3), (0, 0.8, 0)), _cam((3, 1, 0), (0, 0.8, 0))
    beta = (0.025, 0.02, 0.015)
    P, Q, joints = _biased_views(poses, beta, cam_a, cam_b, rng)
    truth = cam_a.inverse().compose(cam_b)
    t_ns = np.repeat(np.arange(len(P) // JOINT_COUNT), JOINT_COUNT) * 50_000_000
    off = solve_pair(P, Q, np.ones(len(P)), joints, depth_bias="off")
    est = solve_pair(P, Q, np.ones(len(P)), joints, depth_bias="estimate", t_ns=t_ns)
    err = lambda s: np.linalg.norm(s.transform.translation - truth.translation)  # noqa: E731
    np.testing.assert_allclose(est.depth_bias_m, beta, atol=0.004)
    assert err(est) < 0.01 < err(off)
    assert all(np.isfinite(est.depth_bias_var))


def test_depth_bias_of_facing_sensors_is_poorly_determined(poses):
    """Opposite sensors cannot tell a bias from a translation: a far larger variance."""
    rng = np.random.default_rng(3)
    beta = (0.025, 0.02, 0.015)
    a = _cam((0, 1, -3), (0, 0.8, 0))
    t_ns = None
    side = solve_pair(
        *_biased_views(poses, beta, a, _cam((3, 1, 0), (0, 0.8, 0)), rng)[:2],
        np.ones(len(poses[::6]) * JOINT_COUNT),
        np.tile(np.arange(JOINT_COUNT), len(poses[::6])),
        t_ns=t_ns,
    )
    P, Q, joints = _biased_views(poses, beta, a, _cam((0, 1, 3), (0, 0.8, 0)), rng)
    facing = solve_pair(P, Q, np.ones(len(P)), joints, t_ns=t_ns)
    assert facing.depth_bias_var[0] > 4 * side.depth_bias_var[0]


def test_correct_depth_moves_joints_away_from_the_camera_but_not_markers():
    P = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])
    out = correct_depth(P, np.array([J.SpineMid, JOINT_COUNT]), (0.02, 0.0, 0.0))
    np.testing.assert_allclose(out, [[0, 0, 2.02], [0, 0, 3.0]])


def test_diversity_flags_a_user_who_stood_still(poses):
    still = np.repeat(poses[500:501], 300, axis=0) + np.random.default_rng(4).normal(
        0, 0.01, (300, JOINT_COUNT, 3)
    )
    joints = np.tile(np.arange(JOINT_COUNT), 300)
    assert diversity(still.reshape(-1, 3), joints).poor
    assert not diversity(poses.reshape(-1, 3), np.tile(np.arange(JOINT_COUNT), len(poses))).poor


# -- the registrar on clean synthetic views ---------------------------------------------------


def _feed(reg: Registrar, poses, cams: dict, *, t0_ns=0, people=None, drop=None, step=4, mirror=()):
    """Frames of every camera at 30 Hz out of phase, from the 120 Hz poses (no tracker);
    the sensors in ``mirror`` report every skeleton left-right mirrored (a back view)."""
    rng = np.random.default_rng(5)
    for k in range(0, len(poses), step):
        for i, (sid, cam) in enumerate(cams.items()):
            t = t0_ns + int((k + i) * 1e9 / 120)
            kk = min(k + i, len(poses) - 1)
            bodies = [poses[kk]] if people is None else [p[kk] for p in people]
            if drop is not None and drop(sid, bodies[0]):
                bodies = []
            if sid in mirror:
                bodies = [b[MIRROR] for b in bodies]
            pos = np.array([cam.inverse().apply(b) + rng.normal(0, 0.004, (25, 3)) for b in bodies])
            n = len(bodies)
            reg.add_frame(
                sid,
                t,
                np.arange(1, n + 1),
                pos.reshape(n, 25, 3),
                np.tile(TRACKED, (n, 1)),
                np.full((n, 25), 3.0),
            )
        reg.solve_if_due(t)
    return t


CAMS = {
    "k0": _cam((0, 1, -3), (0, 0.8, 0)),
    "k1": _cam((3, 1, 0), (0, 0.8, 0)),
    "k2": _cam((0, 1, 3), (0, 0.8, 0)),
}


def _fast(**kw) -> RegistrarSettings:
    base = dict(main_sensor="k0", depth_bias="off", min_samples=200, registered_samples=600)
    base.update(kw)
    return RegistrarSettings(**base)


def _truth(sid: str) -> RigidTransform:
    return CAMS["k0"].inverse().compose(CAMS[sid])


def _err(reg: Registrar, sid: str) -> tuple[float, float]:
    T = reg.registration(sid).transform
    return (
        rotation_angle_deg(T.rotation, _truth(sid).rotation),
        float(np.linalg.norm(T.translation - _truth(sid).translation)),
    )


def test_registrar_registers_every_sensor(poses):
    reg = Registrar(_fast())
    _feed(reg, poses, CAMS)
    for sid in ("k1", "k2"):
        r = reg.registration(sid)
        assert r.status == "registered", r
        rot, trans = _err(reg, sid)
        assert rot < 0.3 and trans < 0.01
        assert r.path[0] == sid and r.path[-1] == "k0"
    assert reg.registration("k0").source == "main"


def test_a_solve_split_across_threads_is_the_solve_and_drops_pairs_reset_meanwhile(poses):
    one, split = Registrar(_fast()), Registrar(_fast())
    for reg in (one, split):
        _feed(reg, poses[:2400], CAMS)
    t = 10**12
    one.solve(t)
    job = split.begin_solve(t)
    assert not split.solve_due(t + 1)  # the schedule counts it as done at the snapshot
    split.finish_solve(job.compute())
    for sid in CAMS:
        a, b = one.registration(sid), split.registration(sid)
        assert (a.status, a.revision, a.rms_cm, a.path) == (b.status, b.revision, b.rms_cm, b.path)
        assert np.array_equal(a.transform.matrix, b.transform.matrix), sid  # exactly the same
    # A pair reset while its solve ran keeps what the reset left (its data are gone).
    job = split.begin_solve(t + 1)
    split.reset("k2", t + 1)
    split.finish_solve(job.compute())
    assert split.registration("k2").status == "unregistered"
    assert split.pair_solution("k0", "k2") is None


def test_the_registrar_solves_on_its_own_schedule():
    reg = Registrar(_fast(solve_interval_s=1.0))
    assert reg.solve_if_due(10**12) is None  # no frame yet
    frame = (np.zeros(0), np.zeros((0, JOINT_COUNT, 3)), np.zeros((0, JOINT_COUNT)))
    reg.add_frame("k1", 5 * 10**9, *frame, np.zeros((0, JOINT_COUNT)))
    assert reg.solve_if_due(5_900_000_000) is None
    assert reg.solve_if_due(6 * 10**9) is not None  # an interval after the first frame
    assert reg.solve_if_due(9 * 10**9) is None  # nothing new came in
    assert reg.schedule.next_due_ns == 7 * 10**9


def test_single_user_mode_ignores_frames_with_two_people(poses):
    sim = RigSimulator(default_rig(seed=4, n_people=2))
    two = sim.step(20.0).truth_positions
    reg = Registrar(_fast(user_mode="single"))
    _feed(reg, two[:, 0], CAMS, people=[two[:, 0], two[:, 1]])
    assert reg.pair_stats("k0", "k1").ignored_multi_user > 0
    assert reg.pair_stats("k0", "k1").compared == 0
    assert all(r.transform is None for s, r in reg.registrations().items() if s != "k0")


def test_single_user_mode_takes_the_performer_beside_a_ghost_and_registers(poses):
    """A ghost (a body far off with half its joints inferred) that k1 sees in every frame beside
    the performer no longer costs k1 its registration in single-user mode: the skeleton
    tracked clearly best is used (counted in ghosts_skipped); two people tracked alike are
    still ignored (the test above)."""
    reg = Registrar(_fast(user_mode="single"))
    rng = np.random.default_rng(9)
    ghost = poses[0] + np.array([2.5, 0.0, 2.5])  # standing still, far off
    half = TRACKED.copy()
    half[12:] = 1  # 12 joints tracked, 13 inferred
    for k in range(0, len(poses), 4):
        for i, (sid, cam) in enumerate(CAMS.items()):
            t = int((k + i) * 1e9 / 120)
            body = poses[min(k + i, len(poses) - 1)]
            bodies = [body, ghost] if sid == "k1" else [body]
            pos = np.array([cam.inverse().apply(b) + rng.normal(0, 0.004, (25, 3)) for b in bodies])
            states = np.stack([TRACKED, half][: len(bodies)])
            n = len(bodies)
            reg.add_frame(sid, t, np.arange(1, n + 1), pos, states, np.full((n, 25), 3.0))
        reg.solve_if_due(t)
    stats = reg.pair_stats("k0", "k1")
    assert stats.ghosts_skipped > 100 and stats.ignored_multi_user == 0
    rot, trans = _err(reg, "k1")
    assert rot < 0.5 and trans < 0.02


def test_auto_mode_matches_one_user_singly_and_a_crowd_by_pose(poses):
    # the default: the one-user rule while each sensor sees one skeleton, pose matching when
    # either sees several, so two people register without a flag
    assert RegistrarSettings().user_mode == "auto"
    sim = RigSimulator(default_rig(seed=4, n_people=2))
    two = sim.step(40.0).truth_positions
    reg = Registrar(_fast())
    _feed(reg, two[:, 0], CAMS, people=[two[:, 0], two[:, 1]])
    stats = reg.pair_stats("k0", "k1")
    assert stats.ignored_multi_user == 0 and stats.pose_matched > 0
    for sid in ("k1", "k2"):
        rot, trans = _err(reg, sid)
        assert rot < 0.5 and trans < 0.02
    alone = Registrar(_fast())
    _feed(alone, two[:, 0], CAMS)
    assert alone.pair_stats("k0", "k1").pose_matched == 0
    assert alone.pair_stats("k0", "k1").compared > 0


def test_pose_mode_registers_with_two_people(poses):
    sim = RigSimulator(default_rig(seed=4, n_people=2))
    two = sim.step(40.0).truth_positions
    reg = Registrar(_fast(user_mode="pose"))
    _feed(reg, two[:, 0], CAMS, people=[two[:, 0], two[:, 1]])
    for sid in ("k1", "k2"):
        assert reg.registration(sid).transform is not None
        rot, trans = _err(reg, sid)
        assert rot < 0.5 and trans < 0.02


def test_a_sensor_behind_a_crowd_registers_from_its_mirrored_skeletons(poses):
    # k2 sees both people from behind: the SDK reports them mirrored (left for right). Pose
    # matching tries src's labels swapped too, so k2 registers from its back views.
    sim = RigSimulator(default_rig(seed=4, n_people=2))
    two = sim.step(40.0).truth_positions
    reg = Registrar(_fast(user_mode="pose"))
    _feed(reg, two[:, 0], CAMS, people=[two[:, 0], two[:, 1]], mirror=("k2",))
    assert reg.pair_stats("k0", "k2").mirrored > 0
    for sid in ("k1", "k2"):
        assert reg.registration(sid).transform is not None, sid
        rot, trans = _err(reg, sid)
        assert rot < 0.5 and trans < 0.02, (sid, rot, trans)


def test_one_user_mirrored_by_a_sensor_is_left_out_not_swapped(poses):
    # with one user each the rule stays: a mirrored frame is not used (counted)
    reg = Registrar(_fast())
    _feed(reg, poses[:2400], CAMS, mirror=("k2",))
    stats = reg.pair_stats("k0", "k2")
    assert stats.mirrored > 0 and stats.pose_matched == 0


def test_a_sensor_without_overlap_is_registered_through_a_neighbour(poses):
    # k2 and k0 never see the user at the same time: k0 only while x < 0, k2 only x > 0.
    reg = Registrar(_fast())
    _feed(
        reg,
        poses,
        CAMS,
        drop=lambda sid, body: (sid == "k0" and body[0, 0] > 0) or (sid == "k2" and body[0, 0] < 0),
    )
    assert reg.pair_stats("k0", "k2").accepted == 0
    r = reg.registration("k2")
    assert r.status == "registered" and r.path == ("k2", "k1", "k0")
    rot, trans = _err(reg, "k2")
    assert rot < 0.5 and trans < 0.015


def test_a_moved_sensor_goes_stale_and_registers_again(poses):
    reg = Registrar(_fast(stale_window_s=1.0))
    t = _feed(reg, poses[: len(poses) // 2], CAMS)
    assert reg.registration("k1").status == "registered"
    moved = dict(CAMS, k1=_cam((2.6, 1.1, 1.5), (0, 0.8, 0)))  # someone bumped k1
    statuses = []
    orig_solve = reg.solve

    def watch(t_ns):
        out = orig_solve(t_ns)
        statuses.append(reg.registration("k1").status)
        return out

    reg.solve = watch
    _feed(reg, poses[len(poses) // 2 :], moved, t0_ns=t + 10**9)
    assert "stale" in statuses or "converging" in statuses
    assert statuses[-1] == "registered"
    T = reg.registration("k1").transform
    truth = CAMS["k0"].inverse().compose(moved["k1"])
    assert np.linalg.norm(T.translation - truth.translation) < 0.02


def test_a_registered_pair_compares_one_frame_in_registered_every(poses):
    """Once registered, a pair compares a third of its frames (the comparisons are most of the
    registrar's work; 4.6-5.0 ms a frame before, 1.4-2.3 after on the simulated rig): the
    skipped ones are counted, none before registration, and the registration holds."""
    half = poses[: len(poses) // 2]
    every = {}
    for n in (1, 3):
        reg = Registrar(_fast(registered_every=n))
        t = _feed(reg, half, CAMS)
        assert reg.registration("k1").status == "registered"
        before = reg.pair_stats("k0", "k1")
        compared, thinned = before.compared, before.thinned
        _feed(reg, poses[len(poses) // 2 :], CAMS, t0_ns=t + 10**9)
        after = reg.pair_stats("k0", "k1")
        every[n] = (after.compared - compared, after.thinned - thinned)
        assert reg.registration("k1").status == "registered"
        rot, trans = _err(reg, "k1")
        assert rot < 0.5 and trans < 0.015
    assert every[1][1] == 0
    # a third of the comparisons, two of every three frames counted as thinned
    assert every[3][0] == pytest.approx(every[1][0] / 3, rel=0.15)
    assert every[3][1] == pytest.approx(2 * every[3][0], rel=0.15)
    with pytest.raises(ValueError, match="registered_every"):
        RegistrarSettings(registered_every=0)


def test_markers_register_a_pair_without_skeletons():
    rng = np.random.default_rng(6)
    reg = Registrar(_fast(min_samples=100, registered_samples=200))
    path = np.cumsum(rng.normal(0, 0.02, (3000, 3)), axis=0) * [1, 0.3, 1] + [0, 1.0, 0]
    path = np.clip(path, [-1.8, 0.3, -1.8], [1.8, 2.0, 1.8])
    for k in range(0, len(path), 2):
        for i, sid in enumerate(("k0", "k1")):
            t = int((k + i) * 1e9 / 60)
            reg.add_markers(
                sid,
                t,
                CAMS[sid].inverse().apply(path[k + i : k + i + 1]) + rng.normal(0, 0.002, (1, 3)),
            )
        reg.solve_if_due(t)
    r = reg.registration("k1")
    assert r.source == "marker" and r.transform is not None
    rot, trans = _err(reg, "k1")
    assert rot < 0.2 and trans < 0.005


# -- commands and persistence -----------------------------------------------------------------


def test_commands(poses, tmp_path):
    reg = Registrar(_fast())
    _feed(reg, poses[:2400], CAMS)
    T = RigidTransform.from_quat([1, 0, 0, 0], [1.0, 2.0, 3.0], "k2", "k0")
    reg.set_transform("k2", T, 1)
    r = reg.registration("k2")
    assert r.source == "manual" and r.frozen and np.allclose(r.transform.translation, [1, 2, 3])
    reg.solve(2)
    assert np.allclose(reg.registration("k2").transform.translation, [1, 2, 3])  # frozen
    reg.unfreeze("k2", 3)
    reg.freeze(None, 4)
    assert reg.frozen and reg.registration("k1").frozen
    reg.unfreeze(None, 5)
    reg.reset("k1", 6)
    assert reg.registration("k1").status == "unregistered"
    with pytest.raises(CommandError, match="unknown"):
        reg.reset("nope", 7)
    with pytest.raises(CommandError, match="main sensor"):
        reg.set_transform("k0", T, 8)


def test_set_main_re_expresses_the_registrations(poses):
    reg = Registrar(_fast())
    _feed(reg, poses, CAMS)
    reg.set_main("k1", 1)
    assert reg.main_sensor == "k1"
    T = reg.registration("k0").transform
    truth = CAMS["k1"].inverse().compose(CAMS["k0"])
    assert rotation_angle_deg(T.rotation, truth.rotation) < 0.3
    assert np.linalg.norm(T.translation - truth.translation) < 0.01
    assert reg.registration("k1").source == "main"


def test_snapshot_restores_at_once(poses, tmp_path):
    reg = Registrar(_fast())
    _feed(reg, poses, CAMS)
    path = save_state(tmp_path / "state" / "registration.json", reg.snapshot())
    fresh = Registrar(_fast())
    fresh.restore(load_state(path), 0)
    for sid in ("k1", "k2"):
        old, new = reg.registration(sid), fresh.registration(sid)
        assert new.status == "registered"
        np.testing.assert_allclose(new.transform.matrix, old.transform.matrix, atol=1e-9)
    # Restored registrations let users be matched by position at once (several people).
    assert fresh.pair_transform(fresh.pair("k0", "k1")[0]) is not None


def test_a_file_without_a_main_sensor_restores_under_the_first_saved_one(poses):
    reg = Registrar(_fast())
    _feed(reg, poses[:2400], CAMS)
    snap = reg.snapshot()
    assert reg.registration("k1").transform is not None
    snap["main_sensor"] = None
    fresh = Registrar(_fast(main_sensor=None))
    fresh.restore(snap, 0)
    assert fresh.main_sensor == "k0"
    for sid in fresh.sensors:
        assert fresh.registration(sid).main_sensor == "k0"


def test_a_saved_extent_of_other_than_three_numbers_is_refused(poses):
    reg = Registrar(_fast())
    _feed(reg, poses[:400], CAMS)
    snap = reg.snapshot()
    snap["sensors"]["k1"]["diversity"]["extent_m"] = [0.1, 0.2]
    with pytest.raises(ValueError, match="sensors.k1.*3 numbers"):
        Registrar(_fast()).restore(snap, 0)


def test_a_sensor_farther_than_a_mesh_can_be_is_refused_by_command_and_in_a_file(poses):
    """Issue 17: a state file with a 10^9 m translation was restored as registered; a command
    could set one too. Both are refused naming the translation, and nothing changes."""
    reg = Registrar(_fast())
    _feed(reg, poses[:400], CAMS)
    before = reg.registration("k2")
    far = RigidTransform(np.eye(3), [1e9, 0.0, 0.0], "k2", "k0")
    with pytest.raises(CommandError, match=r"translation: 1e\+09 m from the main sensor"):
        reg.set_transform("k2", far, 1)
    assert reg.registration("k2") == before
    reg.set_transform("k2", RigidTransform(np.eye(3), [60.0, 0.0, 0.0], "k2", "k0"), 2)  # fine
    snap = reg.snapshot()
    snap["sensors"]["k2"]["transform"]["translation"] = [0.0, 0.0, 1e9]
    fresh = Registrar(_fast())
    with pytest.raises(ValueError, match=r"sensors.k2: transform: translation 1e\+09 m"):
        fresh.restore(snap, 0)
    assert "k2" not in fresh.sensors  # a bad file changes nothing


def test_state_files_are_refused_with_a_reason(tmp_path):
    assert load_state(tmp_path / "missing.json") is None
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(StateFileError, match="bad.json.*not valid JSON"):
        load_state(bad)
    reg = Registrar(_fast())
    with pytest.raises(ValueError, match="not a fusionkit-registration"):
        reg.restore({"sensors": {}}, 0)
    with pytest.raises(ValueError, match="sensors.k1"):
        reg.restore(
            {
                "format": "fusionkit-registration",
                "version": 1,
                "main_sensor": "k0",
                "sensors": {"k1": {"status": "registered"}},
            },
            0,
        )


def test_settings_are_checked():
    with pytest.raises(ValueError, match="user_mode"):
        RegistrarSettings(user_mode="many")
    with pytest.raises(ValueError, match="depth_bias"):
        RegistrarSettings(depth_bias="guess")
