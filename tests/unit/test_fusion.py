"""The fusion core on constructed data: sync, users, filters, data models and approaches."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.fusion.filters import BoneLengths, ConstantVelocityKalman, limit_velocity
from fusionkit.fusion.fuse import fuse_bone_model, fuse_joint_model, fuse_vectors
from fusionkit.fusion.fuser import Fuser, quat_multiply
from fusionkit.fusion.settings import FuserSettings
from fusionkit.fusion.sync import SensorBuffer
from fusionkit.fusion.users import MERGE_TICKS
from fusionkit.geometry import RigidTransform, look_at, matrix_to_quat
from fusionkit.skeleton import JOINT_COUNT, MIRROR, bone_lengths
from fusionkit.skeleton import JointType as J
from tests.bodyutil import standing

MS = 1_000_000
FRAME_NS = 33_333_333


def _skeleton(x: float = 0.0, z: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """A true standing skeleton (25, 3) of the average build at (x, z), world y up."""
    return standing((x, z), heading)


def _cams(n: int = 4, radius: float = 3.0) -> list[RigidTransform]:
    """n sensors on a circle facing the centre: camera -> world."""
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        pos = np.array([radius * np.sin(a), 1.0, radius * np.cos(a)])
        out.append(RigidTransform(look_at(pos, np.array([0.0, 1.0, 0.0])), pos, f"k{i}", "world"))
    return out


def _frame(cam: RigidTransform, worlds, ids, noise=0.0, rng=None, errors=5.0):
    """A frame of bodies (world skeletons seen by cam), arrays as the fuser takes them."""
    inv = cam.inverse()
    P = np.array([w @ inv.rotation.T + inv.translation for w in worlds]).reshape(-1, JOINT_COUNT, 3)
    if noise and rng is not None:
        P = P + rng.normal(0, noise, P.shape)
    B = len(P)
    Q = np.tile([1.0, 0, 0, 0], (B, JOINT_COUNT, 1))
    return (
        np.array(ids, dtype=np.int64),
        P,
        np.full((B, JOINT_COUNT), 2, np.int8),
        Q,
        np.full((B, JOINT_COUNT), errors, float),
    )


def _plain(**kw) -> FuserSettings:
    """Settings with every filter off and no sensor lag or depth bias (constructed data)."""
    off = {
        k: False
        for k in (
            "drop_back_facing",
            "unmirror",
            "kalman_input",
            "kalman_errors",
            "kalman_output",
            "bone_lengths",
            "shoulders",
            "velocity_limit",
            "lag_estimate",
        )
    }
    d = {"sensor_lag_s": 0.0, "depth_bias_m": [0.0, 0.0, 0.0], "filters": off}
    d.update(kw)
    return FuserSettings.from_dict(d)


# -- settings ---------------------------------------------------------------------------------


def test_settings_refuse_bad_values_naming_the_field():
    with pytest.raises(ValueError, match="rate_hz"):
        FuserSettings.from_dict({"rate_hz": 0})
    with pytest.raises(ValueError, match="unknown field 'rate'"):
        FuserSettings.from_dict({"rate": 30})
    with pytest.raises(ValueError, match="filters.kalman_output"):
        FuserSettings.from_dict({"filters": {"kalman_output": "yes"}})
    with pytest.raises(ValueError, match="approach"):
        FuserSettings.from_dict({"approach": "mean"})
    s = FuserSettings().updated({"rate_hz": 120, "filters": {"kalman_output": False}})
    assert s.rate_hz == 120.0 and not s.filters.kalman_output and s.filters.unmirror
    assert FuserSettings.from_dict(s.to_dict()) == s


# -- synchronisation --------------------------------------------------------------------------


def _hand_buffer(speed: float = 3.0, period_s: float = 0.4):
    """A hand waved left-right at ``speed`` m/s peak, sampled at 30 fps with a random phase."""
    buf = SensorBuffer("k0")
    amp = speed * period_s / (2 * np.pi)

    def hand(t_s):
        return amp * np.sin(2 * np.pi * t_s / period_s)

    for k in range(40):
        t = int(k * FRAME_NS + 7 * MS)
        P = np.zeros((1, JOINT_COUNT, 3))
        P[0, :, 0] = hand(t / 1e9)
        buf.add(
            t,
            [1],
            P,
            np.full((1, JOINT_COUNT), 2),
            np.tile([1.0, 0, 0, 0], (1, JOINT_COUNT, 1)),
            np.full((1, JOINT_COUNT), 3.0),
        )
    return buf, hand


def test_interpolation_beats_the_nearest_frame_for_a_hand_waved_at_3_m_s():
    buf, hand = _hand_buffer()
    ts = np.arange(850, 1290, 7) * MS  # within the buffer's last 16 frames
    interp, nearest = [], []
    frames = np.array([int(k * FRAME_NS + 7 * MS) for k in range(40)])
    for t in ts:
        s = buf.sample(int(t), 100 * MS)
        interp.append(abs(s.positions[0, 0, 0] - hand(t / 1e9)))
        near = frames[np.argmin(abs(frames - t))]
        nearest.append(abs(hand(near / 1e9) - hand(t / 1e9)))
    assert np.mean(interp) < 0.5 * np.mean(nearest)
    assert np.mean(nearest) > 0.015  # the nearest frame is off by centimetres at this speed


def test_extrapolation_is_bounded_and_raises_the_predicted_error():
    buf, _ = _hand_buffer()
    newest = buf.newest_ns
    near = buf.sample(newest + 20 * MS, 100 * MS)
    far = buf.sample(newest + 2000 * MS, 100 * MS)
    capped = buf.sample(newest + 100 * MS, 100 * MS)
    assert far.extrapolated_s == pytest.approx(0.1)
    np.testing.assert_allclose(far.positions, capped.positions)  # no further than the cap
    assert near.extrapolated_s == pytest.approx(0.02)
    assert far.errors_cm.mean() > near.errors_cm.mean() >= 3.0


def test_input_timing_counts_reads_past_the_newest_frame_and_past_the_cap():
    """A sensor read before its next frame arrived is extrapolated: counted with how far
    ahead (what shows a pipeline later than the delay), and beyond the cap separately."""
    fuser = Fuser(_plain(max_extrapolation_s=0.1, sensor_timeout_s=1.0))
    cam = _cams(1)[0]
    fuser.set_registration("k0", cam)
    for k in range(3):
        fuser.add_frame("k0", k * FRAME_NS, *_frame(cam, [_skeleton()], [1]))
    newest = 2 * FRAME_NS
    fuser.fuse(FRAME_NS)  # between two frames: on time
    t = fuser.input_timing.copy()
    assert (t.samples, t.extrapolated, t.extrapolated_us, t.past_cap) == (1, 0, 0, 0)
    fuser.fuse(newest + 20 * MS)  # 20 ms past the newest frame
    fuser.fuse(newest + 300 * MS)  # 300 ms past it: held at the 100 ms cap
    d = fuser.input_timing.since(t)
    assert (d.samples, d.extrapolated, d.past_cap) == (2, 2, 1)
    assert d.extrapolated_us == 320_000
    assert d.mean_ahead_ms() == pytest.approx(160.0)


def test_a_silent_sensor_drops_out_and_returns_by_itself():
    fuser = Fuser(_plain(sensor_timeout_s=0.5))
    cam = _cams(1)[0]
    fuser.set_registration("k0", cam)
    fuser.add_frame("k0", 0, *_frame(cam, [_skeleton()], [1]))
    assert fuser.sensors_active(400 * MS) == ("k0",)
    assert fuser.sensors_active(600 * MS) == ()
    assert fuser.fuse(600 * MS).users == ()
    fuser.add_frame("k0", 700 * MS, *_frame(cam, [_skeleton()], [1]))
    assert len(fuser.fuse(710 * MS).users) == 1


# -- users ------------------------------------------------------------------------------------


def test_two_people_walking_past_each_other_keep_their_ids():
    cams = _cams(2)
    fuser = Fuser(_plain(user_timeout_s=1.0))
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    rng = np.random.default_rng(1)
    ids_seen = {}
    for k in range(90):  # 3 s: A walks +x, B walks -x, 0.35 m apart in z, crossing at t = 1.5 s
        t = k * FRAME_NS
        xa, xb = -1.5 + k / 30, 1.5 - k / 30
        worlds = [_skeleton(xa, -0.175), _skeleton(xb, 0.175)]
        for i, c in enumerate(cams):
            fuser.add_frame(f"k{i}", t, *_frame(c, worlds, [10 * i + 1, 10 * i + 2], 0.01, rng))
        frame = fuser.fuse(t)
        assert len(frame.users) == 2
        for u in frame.users:
            who = "A" if u.positions[J.SpineBase, 2] < 0 else "B"
            ids_seen.setdefault(who, set()).add(u.user_id)
    assert ids_seen["A"] != ids_seen["B"]
    assert len(ids_seen["A"]) == 1 and len(ids_seen["B"]) == 1


def test_one_person_seen_as_two_users_is_merged_into_the_older_id():
    """A sensor whose skeleton started a user of its own (here: its registration 45 cm off,
    then settling) keeps it by continuity once it agrees with the other sensor: one person,
    two ids, until one is lost. After MERGE_TICKS ticks in agreement the younger user is
    merged into the older; two people never come that close (the test above crosses two
    people 0.35 m apart without a merge)."""
    cams = _cams(2)
    fuser = Fuser(_plain(user_timeout_s=1.0))
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    person = _skeleton(0.0, 0.0)
    offsets = [0.45] * 10 + list(np.linspace(0.45, 0.02, 10)) + [0.02] * 10
    frames = []
    for k, dx in enumerate(offsets):
        t = k * FRAME_NS
        fuser.add_frame("k0", t, *_frame(cams[0], [person], [1]))
        fuser.add_frame("k1", t, *_frame(cams[1], [person + [dx, 0.0, 0.0]], [7]))
        frames.append(fuser.fuse(t))
    first = frames[9]
    assert len(first.users) == 2, "45 cm apart: two users (the setting of the test)"
    older = min(u.user_id for u in first.users)
    assert len(frames[-1].users) == 1 and frames[-1].users[0].user_id == older
    assert frames[-1].users[0].sensors == ("k0", "k1")
    assert fuser.users_merged == 1
    together = next(k for k, dx in enumerate(offsets) if dx < 0.1)
    merged_at = next(k for k, f in enumerate(frames) if len(f.users) == 1)
    assert merged_at - together + 1 >= MERGE_TICKS  # not at the first tick they agree


def test_users_seen_by_different_numbers_of_sensors_are_fused_apart():
    """One user seen by four sensors, another far away by one: the second is padded in the
    batched arrays and must come out whole, in one user whose id stays."""
    cams = _cams(4)
    fuser = Fuser(_plain())
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    near, far = _skeleton(0.0, 0.0), _skeleton(1.2, 1.2)
    ids = set()
    for k in range(5):
        for i, c in enumerate(cams):
            fuser.add_frame(
                f"k{i}",
                k * FRAME_NS,
                *_frame(c, [near, far] if i == 0 else [near], [1, 2][: 2 if i == 0 else 1]),
            )
        frame = fuser.fuse(k * FRAME_NS)
        assert len(frame.users) == 2
        lone = next(u for u in frame.users if u.sensors == ("k0",))
        np.testing.assert_allclose(lone.positions, far, atol=1e-6)
        ids.add(lone.user_id)
    assert len(ids) == 1


def test_a_ghost_body_one_sensor_sees_with_half_its_joints_inferred_starts_no_user():
    """The SDK's ghost (a body far off with half its joints inferred, seen by one camera in
    every frame) is not made a second user (counted per sensor); the rule's setting at 0, or
    a second sensor seeing it, makes it one."""
    cams = _cams(4)
    near, ghost = _skeleton(0.0, 0.0), _skeleton(1.2, 1.2)

    def users_per_frame(settings: FuserSettings, ghost_seen_by: int) -> tuple[set, Fuser]:
        fuser = Fuser(settings)
        for i, c in enumerate(cams):
            fuser.set_registration(f"k{i}", c)
        counts = set()
        for k in range(30):
            for i, c in enumerate(cams):
                both = i < ghost_seen_by
                ids, P, states, Q, E = _frame(
                    c, [near, ghost] if both else [near], [1, 2][: 1 + both]
                )
                if both:
                    states[1, 12:] = 1  # the ghost: 12 joints tracked, 13 inferred
                fuser.add_frame(f"k{i}", k * FRAME_NS, ids, P, states, Q, E)
            counts.add(len(fuser.fuse(k * FRAME_NS).users))
        return counts, fuser

    counts, fuser = users_per_frame(_plain(), ghost_seen_by=1)
    assert counts == {1} and fuser.new_users_refused == {"k0": 30}
    assert users_per_frame(_plain(new_user_min_tracked=0), ghost_seen_by=1)[0] == {2}
    assert users_per_frame(_plain(), ghost_seen_by=2)[0] == {2}  # two sensors agree: a user
    with pytest.raises(ValueError, match="new_user_min_tracked"):
        FuserSettings(new_user_min_tracked=26)


def _one_person_stepper(cams, fuser: Fuser):
    """Register ``cams`` as k0, k1, ...; returns step(t, tid): one person seen by every
    sensor at ``t`` (SDK ids tid, tid + 1, ...), then fused."""
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)

    def step(t, tid):
        for i, c in enumerate(cams):
            fuser.add_frame(f"k{i}", t, *_frame(c, [_skeleton()], [tid + i]))
        return fuser.fuse(t)

    return step


def test_a_user_keeps_its_id_through_a_short_occlusion_and_loses_it_after_the_timeout():
    cams = _cams(2)
    fuser = Fuser(_plain(user_timeout_s=1.0))
    step = _one_person_stepper(cams, fuser)

    first = step(0, 100).users[0].user_id
    for i, c in enumerate(cams):  # nobody for 0.5 s
        fuser.add_frame(f"k{i}", 500 * MS, *_frame(c, [], []))
    assert fuser.fuse(500 * MS).users == ()
    assert step(600 * MS, 200).users[0].user_id == first  # re-acquired with new SDK ids
    for i, c in enumerate(cams):
        fuser.add_frame(f"k{i}", 2000 * MS, *_frame(c, [], []))
    fuser.fuse(2000 * MS)
    assert step(2100 * MS, 300).users[0].user_id != first


def test_ids_begin_where_the_fuser_is_told_and_skipped_ticks_show_in_the_seq():
    """A restarted fuser begins past its earlier run's ids (services/fuser/identity.py keeps
    them); a tick it could not make leaves a gap in ``seq``."""
    fuser = Fuser(_plain(user_timeout_s=0.1), first_user_id=129)
    step = _one_person_stepper(_cams(2), fuser)

    first = step(0, 100)
    assert [u.user_id for u in first.users] == [129] and fuser.next_user_id == 130
    fuser.skip_ticks(2)
    assert step(FRAME_NS, 100).seq == first.seq + 3
    assert step(20 * FRAME_NS, 300).users[0].user_id == 130  # the first one timed out
    with pytest.raises(ValueError, match="first_user_id"):
        Fuser(_plain(), first_user_id=-1)
    with pytest.raises(ValueError, match="n must be >= 0"):
        fuser.skip_ticks(-1)


def test_a_standby_takes_the_active_fusers_ids_and_numbers_new_users_past_them():
    """Two users; the active fuser calls them 7 and 3, this one 1 and 2: after adopt_ids its
    tracks carry 7 and 3 (by position, not order), and a third user gets 8."""
    cams = _cams(2)
    fuser = Fuser(_plain())
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    near, far = _skeleton(0.0, 0.0), _skeleton(1.5, 0.5)

    def step(t, people):
        for i, c in enumerate(cams):
            fuser.add_frame(
                f"k{i}", t, *_frame(c, people, [10 * i + k for k in range(len(people))])
            )
        return fuser.fuse(t)

    mine = {tuple(np.round(u.positions[0], 3)): u.user_id for u in step(0, [near, far]).users}
    assert sorted(mine.values()) == [1, 2]
    assert fuser.adopt_ids(0, [(3, far), (7, near)]) == 2
    frame = step(FRAME_NS, [near, far])
    by_place = {u.user_id: u.positions for u in frame.users}
    np.testing.assert_allclose(by_place[7], near, atol=1e-6)
    np.testing.assert_allclose(by_place[3], far, atol=1e-6)
    assert fuser.adopt_ids(FRAME_NS, [(3, far), (7, near)]) == 0  # already theirs
    third = _skeleton(-1.5, 0.5)
    ids = {u.user_id for u in step(2 * FRAME_NS, [near, far, third]).users}
    assert ids == {3, 7, 8}
    # a user the active fuser does not see keeps its id unless the active one uses it
    assert fuser.adopt_ids(2 * FRAME_NS, [(8, near)]) == 2  # 7 -> 8, and 8 (the third) -> 9
    ids = {u.user_id for u in step(3 * FRAME_NS, [near, far, third]).users}
    assert ids == {3, 8, 9}


def test_single_user_mode_while_unregistered_ignores_a_sensor_with_two_bodies():
    cam = _cams(1)[0]
    fuser = Fuser(_plain())
    fuser.set_registration("k0", cam)  # only the main sensor: not registered
    fuser.add_frame("k0", 0, *_frame(cam, [_skeleton(-0.5), _skeleton(0.5)], [1, 2]))
    frame = fuser.fuse(0)
    assert not frame.registered and frame.users == ()
    fuser.add_frame("k0", FRAME_NS, *_frame(cam, [_skeleton(-0.5)], [1]))
    frame = fuser.fuse(FRAME_NS)
    assert len(frame.users) == 1 and frame.users[0].sensors == ("k0",)


def test_before_any_registration_the_first_sensor_is_the_world_in_single_user_mode():
    cams = _cams(2)
    fuser = Fuser(_plain())
    truth = _skeleton()
    for i, c in enumerate(cams):
        fuser.add_frame(f"k{i}", 0, *_frame(c, [truth], [i + 1]))
    frame = fuser.fuse(0)
    assert not frame.registered and len(frame.users) == 1
    assert frame.users[0].sensors == ("k0",)  # k1 cannot be placed yet
    k0_view = truth @ cams[0].inverse().rotation.T + cams[0].inverse().translation
    np.testing.assert_allclose(frame.users[0].positions, k0_view, atol=1e-6)


def test_a_registration_update_takes_effect_at_the_next_frame():
    cams = _cams(2)
    fuser = Fuser(_plain())
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    truth = _skeleton()
    for k in range(3):
        for i, c in enumerate(cams):
            fuser.add_frame(f"k{i}", k * FRAME_NS, *_frame(c, [truth], [i + 1]))
    before = fuser.fuse(2 * FRAME_NS).users[0]
    shifted = RigidTransform(cams[1].rotation, cams[1].translation + [0.1, 0, 0], "k1", "world")
    fuser.set_registration("k1", shifted)
    after = fuser.fuse(2 * FRAME_NS + MS).users[0]
    assert before.user_id == after.user_id
    np.testing.assert_allclose(before.positions, truth, atol=1e-6)
    shift = (after.positions - before.positions)[:, 0]
    assert 0.04 < np.mean(shift) < 0.06  # half of k1's 10 cm: both weigh the same


def test_malformed_frames_are_refused_naming_the_field():
    fuser = Fuser()
    ids, P, S, Q, E = _frame(_cams(1)[0], [_skeleton()], [1])
    with pytest.raises(ValueError, match="positions"):
        fuser.add_frame("k0", 0, ids, P[:, :20], S, Q, E)
    P2 = P.copy()
    P2[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="positions: non-finite"):
        fuser.add_frame("k0", 0, ids, P2, S, Q, E)
    with pytest.raises(ValueError, match="errors_cm"):
        fuser.add_frame("k0", 0, ids, P, S, Q, -E)


# -- fusion approaches and data models ----------------------------------------------------------


def test_weighted_middle_is_equation_2_with_normalised_inverted_errors():
    V = np.array([[[0.0, 0, 0]], [[1.0, 0, 0]]])
    e = np.array([[1.0], [3.0]])
    valid = np.ones((2, 1), bool)
    F, fe, n = fuse_vectors(V, e, valid, "weighted", power=1.0)
    assert F[0, 0] == pytest.approx(0.25)  # w = (1/4)^-1 : (3/4)^-1 = 3 : 1
    F2, fe2, _ = fuse_vectors(V, e, valid, "weighted", power=2.0)
    assert F2[0, 0] == pytest.approx(0.1)  # inverse variance 9 : 1
    assert fe2[0] == pytest.approx(1 / np.sqrt(1 + 1 / 9)) and n[0] == 2
    Fb, feb, nb = fuse_vectors(V, e, valid, "best")
    assert Fb[0, 0] == 0.0 and feb[0] == 1.0 and nb[0] == 1


def test_outlier_leaves_out_bad_predictions_then_far_positions():
    V = np.array([[[0.0, 0, 0]], [[0.01, 0, 0]], [[0.005, 0, 0]], [[0.5, 0, 0]], [[0.2, 0, 0]]])
    e = np.array([[2.0], [2.0], [2.0], [2.5], [20.0]])  # the last is predicted bad
    F, _, n = fuse_vectors(V, e, np.ones((5, 1), bool), "outlier", min_distance_m=0.03)
    assert n[0] == 3 and F[0, 0] == pytest.approx(0.005, abs=1e-6)
    Fw, _, _ = fuse_vectors(V, e, np.ones((5, 1), bool), "weighted")
    assert Fw[0, 0] > 0.05  # the weighted middle is dragged by the 0.5 m outlier


def test_bone_model_ignores_a_sensor_offset_that_moves_the_joint_model():
    truth = _skeleton()
    rng = np.random.default_rng(0)
    P = np.stack([truth + rng.normal(0, 0.005, truth.shape) for _ in range(3)])
    P[2, [J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft]] += [
        0.0,
        0.0,
        0.12,
    ]  # one bad limb end
    e = np.full((3, JOINT_COUNT), 3.0)
    valid = np.ones((3, JOINT_COUNT), bool)
    lengths = np.zeros(JOINT_COUNT)
    lengths[1:] = np.nan
    from fusionkit.skeleton import PARENTS

    lengths = np.where(
        PARENTS >= 0, np.linalg.norm(truth - truth[np.maximum(PARENTS, 0)], axis=-1), np.nan
    )
    Xj, _, _ = fuse_joint_model(P, e, valid, "weighted")
    Xb, _, _ = fuse_bone_model(P, e, valid, "weighted", bone_lengths_m=lengths)
    err_j = np.linalg.norm(Xj - truth, axis=-1)[J.WristLeft]
    err_b = np.linalg.norm(Xb - truth, axis=-1)[J.WristLeft]
    assert err_b < err_j
    np.testing.assert_allclose(bone_lengths(Xb[None])[0], bone_lengths(truth[None])[0], atol=0.03)


def test_root_anchored_bone_model_rebuilds_the_chain_from_the_fused_root():
    truth = _skeleton()
    P = np.stack([truth, truth + [0.02, 0, 0]])
    X, _, n = fuse_bone_model(
        P,
        np.full((2, JOINT_COUNT), 2.0),
        np.ones((2, JOINT_COUNT), bool),
        "weighted",
        anchor="root",
    )
    np.testing.assert_allclose(X, truth + [0.01, 0, 0], atol=1e-9)
    assert np.all(n[1:] == 2)


# -- filters ----------------------------------------------------------------------------------


def test_unmirror_swaps_back_a_skeleton_seen_from_behind():
    cams = _cams(4)
    truth = _skeleton(heading=0.0)
    settings = _plain(filters={"unmirror": True})
    fuser = Fuser(settings)
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    for k in range(3):
        for i, c in enumerate(cams):
            w = truth[MIRROR] if i == 2 else truth  # k2 reports left and right swapped
            fuser.add_frame(f"k{i}", k * FRAME_NS, *_frame(c, [w], [i + 1]))
        u = fuser.fuse(k * FRAME_NS).users[0]
        np.testing.assert_allclose(u.positions, truth, atol=1e-6)
    plain = Fuser(_plain())
    for i, c in enumerate(cams):
        plain.set_registration(f"k{i}", c)
        plain.add_frame(f"k{i}", 0, *_frame(c, [truth[MIRROR] if i == 2 else truth], [i + 1]))
    assert np.abs(plain.fuse(0).users[0].positions - truth).max() > 0.03


def test_a_mirrored_skeleton_stays_unmirrored_through_an_unclear_frame():
    # k2 alone sees the user from behind; the SDK mirrors its skeleton for the whole episode.
    # One frame in it is unclear (the limbs part way between the two labellings, as in a turn:
    # neither fits the prediction clearly better): the skeleton keeps its state, so the user
    # does not switch to the mirrored labelling when the clear frames come back (a per-frame
    # vote falls back to "plain" there and the track then follows the mirrored skeleton, 20 cm
    # off for as long as the episode lasts; seen on seed 0 at 81-85 s).
    cams = _cams(4)
    truth = _skeleton(heading=0.0)
    unclear = 0.6 * truth[MIRROR] + 0.4 * truth  # 0.4 of the way back from the mirrored
    fuser = Fuser(_plain(filters={"unmirror": True}))
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    k = 0
    for _ in range(3):  # every sensor sees the user: the track is the truth
        for i, c in enumerate(cams):
            w = truth[MIRROR] if i == 2 else truth
            fuser.add_frame(f"k{i}", k * FRAME_NS, *_frame(c, [w], [i + 1]))
        fuser.fuse(k * FRAME_NS)
        k += 1
    errors = []
    for w in [truth[MIRROR]] * 3 + [unclear] + [truth[MIRROR]] * 5:  # k2 alone
        for i, c in enumerate(cams):  # the others see no one
            fuser.add_frame(f"k{i}", k * FRAME_NS, *_frame(c, [w] if i == 2 else [], [3][: i == 2]))
        u = fuser.fuse(k * FRAME_NS).users[0]
        errors.append(np.abs(u.positions - truth).max())
        k += 1
    mirrored_off = np.abs(truth[MIRROR] - truth).max()  # the error of the wrong labelling
    assert max(errors[:3]) < 1e-6, errors
    assert max(errors[3:]) < 0.5 * mirrored_off, errors
    assert max(errors[5:]) < 0.01, errors


def _seen(fuser, cams, k, views):
    """One frame at k * FRAME_NS: views {sensor index: world skeleton}; the others see no one."""
    for i, c in enumerate(cams):
        w = views.get(i)
        fuser.add_frame(
            f"k{i}", k * FRAME_NS, *_frame(c, [] if w is None else [w], [i + 1][: w is not None])
        )
    return fuser.fuse(k * FRAME_NS).users[0]


def test_a_track_that_began_mirrored_is_turned_round_when_side_views_contradict_it():
    # k2 alone first sees the user, from behind: its skeleton is mirrored and no one disagrees,
    # so the track begins mirrored. Then every sensor sees them: left as it is, the track makes
    # the front and side views follow it (seen under load as one user 20 cm off for good). The
    # side views face 90 degrees from their sensors, which a mirrored skeleton never does, so
    # the track is turned round within a fraction of a second.
    cams = _cams(4)
    truth = _skeleton(heading=0.0)  # faces k0; k1, k3 at the sides, k2 behind
    fuser = Fuser(_plain(filters={"unmirror": True, "velocity_limit": True}))
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    for k in range(5):
        u = _seen(fuser, cams, k, {2: truth[MIRROR]})
    mirrored_off = np.abs(truth[MIRROR] - truth).max()
    assert np.abs(u.positions - truth).max() > 0.9 * mirrored_off  # begun the wrong way round
    errors = [
        np.abs(
            _seen(fuser, cams, k, {0: truth, 1: truth, 2: truth[MIRROR], 3: truth}).positions
            - truth
        ).max()
        for k in range(5, 35)
    ]
    assert errors[0] > 0.9 * mirrored_off, errors
    assert max(errors[15:]) < 1e-6, errors  # turned round within 0.5 s, limbs and all


def test_a_user_seen_only_from_behind_and_the_side_keeps_its_labelling():
    # The other way: a track with the right labelling, seen by the sensor behind (mirrored,
    # facing it) and the two at the sides (plain, facing away from them): nothing breaks the
    # SDK's rule, so the track is never turned round.
    cams = _cams(4)
    truth = _skeleton(heading=0.0)
    fuser = Fuser(_plain(filters={"unmirror": True}))
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    for k in range(3):
        assert (
            np.abs(
                _seen(fuser, cams, k, {0: truth, 1: truth, 2: truth[MIRROR]}).positions - truth
            ).max()
            < 1e-6
        )
    errors = [
        np.abs(
            _seen(fuser, cams, k, {1: truth, 2: truth[MIRROR], 3: truth}).positions - truth
        ).max()
        for k in range(3, 40)
    ]
    assert max(errors) < 1e-6, errors


def test_a_sensor_that_lags_the_others_is_found_and_read_at_its_own_lag():
    # Four sensors see a user swaying sideways (up to 2.6 m/s); k2's skeletons trail the truth
    # by 60 ms, the others' by 30 ms (the prior). The estimator finds k2 30 ms later than the
    # others within 10 ms, and the fused error falls once k2 is read at its own lag.
    cams = _cams(4)
    base = _skeleton(heading=0.0)
    lag = {"k0": 0.03, "k1": 0.03, "k2": 0.06, "k3": 0.03}

    def at(t):
        return base + [0.5 * np.sin(2 * np.pi * t / 1.2), 0.0, 0.0]

    def run(estimate):
        fuser = Fuser(_plain(sensor_lag_s=0.03, filters={"lag_estimate": estimate}))
        for i, c in enumerate(cams):
            fuser.set_registration(f"k{i}", c)
        errors = []
        for k in range(360):  # 12 s at 30 fps
            t = k * FRAME_NS
            for i, c in enumerate(cams):
                sid = f"k{i}"
                fuser.add_frame(sid, t, *_frame(c, [at(t / 1e9 - lag[sid])], [i + 1]))
            if k > 3:
                u = fuser.fuse(t - 2 * FRAME_NS).users[0]  # the frames on both sides are in
                errors.append(
                    np.linalg.norm(u.positions - at((t - 2 * FRAME_NS) / 1e9), axis=-1).mean()
                )
        return fuser.lags.offsets(), np.mean(errors[-90:])

    offsets, err_on = run(True)
    _, err_off = run(False)
    others = [offsets.get(s, 0.0) for s in ("k0", "k1", "k3")]
    assert offsets["k2"] - np.median(others) == pytest.approx(0.03, abs=0.01), offsets
    assert max(abs(o) for o in others) < 0.005, offsets  # the median sensors stay put
    assert err_on < 0.5 * err_off, (err_on, err_off)


def test_kalman_smooths_noise_and_follows_constant_velocity():
    rng = np.random.default_rng(2)
    kf = ConstantVelocityKalman(q=0.5)
    err_raw, err_kf = [], []
    for k in range(300):
        t = k / 30
        x = np.array([[1.0 * t, 0, 0]])
        z = x + rng.normal(0, 0.02, x.shape)
        out = kf.update(z, np.array([0.02]), 1 / 30)
        if k > 30:
            err_raw.append(np.linalg.norm(z - x))
            err_kf.append(np.linalg.norm(out - x))
    assert np.mean(err_kf) < 0.7 * np.mean(err_raw)


def test_bone_lengths_are_a_robust_running_estimate():
    truth = _skeleton()
    bl = BoneLengths(window=100)
    rng = np.random.default_rng(3)
    for k in range(100):
        X = truth + rng.normal(0, 0.01, truth.shape)
        if k % 5 == 0:
            X[J.WristLeft] += 0.3  # gross outliers one frame in five
        bl.add(X, np.full(JOINT_COUNT, 3.0))
    L = bl.lengths()
    true_l = np.linalg.norm(truth[J.WristLeft] - truth[J.ElbowLeft])
    assert abs(L[J.WristLeft] - true_l) < 0.02


def test_velocity_limit_clamps_a_jump():
    a = np.zeros((JOINT_COUNT, 3))
    b = a.copy()
    b[5] = [1.0, 0, 0]
    out = limit_velocity(b, a, 1 / 30, 3.0)
    assert np.linalg.norm(out[5]) == pytest.approx(0.1) and np.all(out[:5] == 0)


def test_orientations_are_rotated_into_the_world():
    """A joint's fused orientation is the best-rated sensor's, turned by its sensor2main."""
    cams = _cams(4)[:2]  # k1 looks along another axis than k0: a 90 degree turn
    fuser = Fuser(_plain(approach="best"))
    for i, c in enumerate(cams):
        fuser.set_registration(f"k{i}", c)
    a = np.deg2rad(30.0)
    q_local = np.array([np.cos(a / 2), np.sin(a / 2), 0.0, 0.0])  # 30 degrees about camera x
    for i, c in enumerate(cams):
        ids, P, S, Q, E = _frame(c, [_skeleton()], [1], errors=2.0 if i == 1 else 8.0)
        Q[:] = q_local
        fuser.add_frame(f"k{i}", 100 * MS, ids, P, S, Q, E)
    (user,) = fuser.fuse(100 * MS).users
    expected = quat_multiply(matrix_to_quat(cams[1].rotation), q_local)  # k1's: rated best
    sign = np.sign(np.sum(user.orientations * expected, axis=-1, keepdims=True))
    np.testing.assert_allclose(user.orientations * sign, np.tile(expected, (JOINT_COUNT, 1)))
    # the camera's own orientation is not the world's: the turn is really applied
    assert np.min(np.abs(user.orientations @ q_local)) < 0.9


def test_the_spine_slack_of_all_observations_at_once_is_each_ones_median():
    """spine_errors_m: twice the median of each observation's rated spine joints (m), 0
    without one; the one-pass version agrees with the definition, NaNs or not."""
    from types import SimpleNamespace

    from fusionkit.fusion.users import _SPINE, spine_errors_m

    rng = np.random.default_rng(3)
    observations = []
    for i in range(40):
        e = rng.uniform(2.0, 12.0, JOINT_COUNT)
        if i % 3 == 0:  # one to four spine joints unrated
            e[rng.choice(_SPINE, rng.integers(1, 5), replace=False)] = np.nan
        observations.append(SimpleNamespace(errors_cm=e))

    def definition(o) -> float:
        e = o.errors_cm[_SPINE]
        e = e[np.isfinite(e)]
        return 2.0 * float(np.median(e)) / 100.0 if len(e) else 0.0

    for subset in (observations, observations[1:3], observations[:1]):  # with and without NaN
        expected = [definition(o) for o in subset]
        np.testing.assert_allclose(spine_errors_m(subset), expected, rtol=0, atol=1e-15)
    assert spine_errors_m([]).shape == (0,)
    assert any(definition(o) == 0.0 for o in observations)  # the all-unrated case was drawn


def test_facing_is_the_normal_of_the_shoulder_and_hip_line_as_the_cross_product_gives_it():
    """filters.facing: lr x up, horizontal, unit (zero when undefined), NaN handled as the cross
    product handles it; ``nan_as_zero`` as facing(np.nan_to_num(X))."""
    from fusionkit.fusion.filters import facing

    def by_cross(X):
        lr = (X[..., J.ShoulderLeft, :] - X[..., J.ShoulderRight, :]) + (
            X[..., J.HipLeft, :] - X[..., J.HipRight, :]
        )
        f = np.cross(lr, [0.0, 1.0, 0.0])
        f[..., 1] = 0.0
        n = np.linalg.norm(f, axis=-1, keepdims=True)
        return np.where(n > 1e-9, f / np.maximum(n, 1e-9), 0.0)

    rng = np.random.default_rng(8)
    X = rng.normal(size=(6, 4, JOINT_COUNT, 3))
    X[rng.random(X.shape) < 0.1] = np.nan
    X[0, 0, J.HipLeft, 1] = np.inf
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(facing(X), by_cross(X))
        np.testing.assert_array_equal(facing(X, nan_as_zero=True), by_cross(np.nan_to_num(X)))
    for heading in (0.0, 1.0, -2.5):  # a person facing (sin h, 0, cos h): that direction
        f = facing(standing((0.5, 2.0), heading))
        np.testing.assert_allclose(f, [np.sin(heading), 0.0, np.cos(heading)], atol=0.02)
