"""Marker fusion (fusionkit.markers.fusion): sensors' candidates in, stable fused markers out.

A small rig: three sensors around a 1.5 m-radius area (their camera -> world transforms known,
the world is sensor 0's camera frame), each capturing at 30 fps with its own phase and
reporting every marker it sees in its camera frame with noise that grows with the distance,
and a predicted error that says so (roughly: a rating, not the truth).
"""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.geometry import RigidTransform, look_at
from fusionkit.markers.fusion import MarkerFuser, MarkerFusionSettings, check_candidates

PERIOD_NS = 33_333_333
CENTRE = np.array([0.0, 0.0, 2.5])


def _rig() -> list[RigidTransform]:
    """Three sensors on a circle around CENTRE facing it; sensor 0 at the origin."""
    out = []
    for k, a in enumerate(np.radians([0.0, 100.0, 230.0])):
        pos = CENTRE + 2.5 * np.array([np.sin(a), 0.0, -np.cos(a)])
        R = look_at(pos, CENTRE)
        if k == 0:
            R = np.eye(3)  # sensor 0's camera is the world
        out.append(RigidTransform(R, pos, f"kinect-{k}", "world"))
    return out


RIG = _rig()


def observe(rng, world: np.ndarray, sensor: int, sigma_per_m: float):
    """One sensor's candidates of the markers world (M, 3): (camera positions (M, 3),
    errors_cm (M,), the true world positions): noise sd = sigma_per_m x distance."""
    T = RIG[sensor]
    cam = (world - T.translation) @ T.rotation  # p_cam = R^T (p_world - t)
    dist = np.linalg.norm(cam, axis=1)
    sd = sigma_per_m * dist
    noisy = cam + rng.normal(0.0, 1.0, cam.shape) * sd[:, None]
    # the predicted error: the true sd (3-D) in cm, jittered by 20 %
    err_cm = np.sqrt(3) * sd * 100 * rng.uniform(0.8, 1.2, len(sd))
    return noisy, err_cm


def make_fuser(**kw) -> MarkerFuser:
    f = MarkerFuser(MarkerFusionSettings(**kw))
    for k, T in enumerate(RIG):
        f.set_registration(f"kinect-{k}", T)
    return f


def run(
    fuser,
    rng,
    markers_at,
    seconds,
    sensors=(0, 1, 2),
    sigma=(0.004, 0.004, 0.004),
    visible=lambda t_s, m: True,
):
    """Feed the rig's frames and fuse at 30 Hz (35 ms late); returns [(t_s, fused, truth)]."""
    out = []
    n = int(seconds * 30)
    for k in range(n):
        for s in sensors:
            t = k * PERIOD_NS + s * 11_000_000
            W = markers_at(t / 1e9)
            seen = [m for m in range(len(W)) if visible(t / 1e9, m)]
            cam, err = observe(rng, W[seen], s, sigma[s])
            fuser.add_frame(f"kinect-{s}", t, cam, err)
        t_fuse = k * PERIOD_NS + 20_000_000 - 35_000_000
        if t_fuse > 0:
            out.append((t_fuse / 1e9, fuser.fuse(t_fuse), markers_at(t_fuse / 1e9)))
    return out


def moving(t_s: float) -> np.ndarray:
    """Three markers 20-40 cm apart moving at up to 0.6 m/s around the centre."""
    base = CENTRE + np.array([[-0.2, 0.0, 0.0], [0.2, 0.1, 0.0], [0.0, -0.2, 0.3]])
    return base + 0.3 * np.array([np.sin(2 * t_s), 0.2 * np.cos(3 * t_s), np.cos(2 * t_s)])


def errors_against_truth(frames) -> list[float]:
    out = []
    for _, fused, truth in frames:
        for x in fused.positions:
            out.append(float(np.linalg.norm(truth - x, axis=1).min()))
    return out


@pytest.fixture(scope="module")
def fused_run():
    rng = np.random.default_rng(0)
    return run(make_fuser(), rng, moving, 4.0)


def test_every_marker_is_fused_once_with_its_id_kept(fused_run):
    frames = fused_run[10:]
    assert all(len(f) == 3 for _, f, _ in frames)
    assert {tuple(f.ids) for _, f, _ in frames} == {tuple(frames[0][1].ids)}
    assert all(f.sensors == ("kinect-0", "kinect-1", "kinect-2") for _, f, _ in frames)
    # every sensor in nearly every marker (a noisy candidate may fall outside the gate)
    assert np.mean([f.contributors.mean() for _, f, _ in frames]) > 2.95


def test_fused_markers_beat_every_single_sensor():
    """Same motion and noise; the fused error below the best sensor's alone."""

    def mean_error(sensors, approach):
        rng = np.random.default_rng(1)
        f = make_fuser(approach=approach)
        frames = run(f, rng, moving, 3.0, sensors=sensors, sigma=(0.003, 0.005, 0.008))
        return float(np.mean(errors_against_truth(frames[10:])))

    single = [mean_error((s,), "weighted") for s in range(3)]
    for approach in ("weighted", "outlier"):
        fused = mean_error((0, 1, 2), approach)
        assert fused < 0.9 * min(single), (approach, fused, single)
    # best takes one sensor per marker: no better than the best sensor, far from the worst
    assert mean_error((0, 1, 2), "best") < max(single)


def test_ids_are_kept_through_a_short_occlusion_and_renewed_after_a_long_one():
    rng = np.random.default_rng(2)
    f = make_fuser(timeout_s=0.5)

    # marker 1 hidden from every sensor for 0.25 s, then for 1 s
    def visible(t_s, m):
        return m != 1 or not (1.0 <= t_s < 1.25 or 2.0 <= t_s < 3.0)

    frames = run(f, rng, moving, 4.0, visible=visible)

    def id_near(frame, m):
        _, fused, truth = frame
        d = np.linalg.norm(fused.positions - truth[m], axis=1)
        return int(fused.ids[np.argmin(d)]) if len(d) and d.min() < 0.03 else None

    before = [id_near(fr, 1) for fr in frames if 0.5 < fr[0] < 1.0]
    between = [id_near(fr, 1) for fr in frames if 1.4 < fr[0] < 2.0]
    after = [id_near(fr, 1) for fr in frames if fr[0] > 3.2]
    assert len(set(before)) == 1 and None not in before
    assert set(between) == set(before)  # the short occlusion kept the id
    assert len(set(after)) == 1 and set(after).isdisjoint(before)  # a new marker
    # the others kept theirs all along
    for m in (0, 2):
        assert len({id_near(fr, m) for fr in frames[10:]}) == 1


def test_two_markers_close_together_stay_two():
    rng = np.random.default_rng(3)
    f = make_fuser()

    def pair(t_s):
        return CENTRE + np.array([[0.0, 0.0, 0.0], [0.06, 0.0, 0.0]]) + [0.2 * np.sin(t_s), 0, 0]

    frames = run(f, rng, pair, 2.0)
    assert all(len(fu) == 2 for _, fu, _ in frames[10:])
    assert len({tuple(fu.ids) for _, fu, _ in frames[10:]}) == 1


def test_without_a_registration_the_first_sensor_is_the_world():
    f = MarkerFuser(MarkerFusionSettings(confirm_frames=1))
    f.add_frame("kinect-0", 0, [[0.1, 0.2, 2.0]], [1.0])
    fused = f.fuse(0)
    assert np.allclose(fused.positions, [[0.1, 0.2, 2.0]]) and fused.sensors == ("kinect-0",)


def test_a_stale_sensor_frame_is_not_used():
    f = make_fuser(max_age_s=0.05, confirm_frames=1)
    f.add_frame("kinect-0", 0, [[0.1, 0.2, 2.0]], [1.0])
    assert len(f.fuse(40_000_000)) == 1
    assert len(f.fuse(60_000_000)) == 0


@pytest.mark.parametrize(
    ("positions", "errors", "match"),
    [
        ([[0, 0]], [1.0], r"positions: expected shape \(M, 3\)"),
        ([[0, 0, np.nan]], [1.0], "positions: non-finite"),
        ([[0, 0, 1]], [1.0, 2.0], r"errors_cm: expected shape \(1,\)"),
        ([[0, 0, 1]], [-1.0], "errors_cm: expected finite values >= 0"),
        (np.zeros((300, 3)), np.ones(300), "at most 256 candidates"),
    ],
)
def test_malformed_candidates_are_refused_naming_the_field(positions, errors, match):
    with pytest.raises(ValueError, match=match):
        check_candidates(positions, errors)
    with pytest.raises(ValueError, match=match):
        MarkerFuser().add_frame("k", 0, positions, errors)


def test_settings_are_checked_naming_the_field():
    with pytest.raises(ValueError, match="approach: expected one of"):
        MarkerFusionSettings(approach="mean")
    with pytest.raises(ValueError, match="match_threshold_m"):
        MarkerFusionSettings(match_threshold_m=0.0)


def test_a_flood_of_candidates_keeps_at_most_max_markers():
    from fusionkit.markers.fusion import MAX_MARKERS

    rng = np.random.default_rng(4)
    f = make_fuser()
    for k in range(5):
        for s in range(3):
            f.add_frame(f"kinect-{s}", k * PERIOD_NS, rng.uniform(-3, 3, (200, 3)), np.ones(200))
        fused = f.fuse(k * PERIOD_NS)
        assert len(fused) <= MAX_MARKERS and f.tracked <= MAX_MARKERS
    assert f.dropped > 0


def test_a_marker_one_sensor_sees_is_output_from_its_third_frame_two_sensors_at_once():
    f = make_fuser()  # confirm_frames 3
    one = np.array([[0.1, 0.2, 2.0]])
    shown = []
    for k in range(4):
        f.add_frame("kinect-0", k * PERIOD_NS, one, [1.0])
        shown.append(len(f.fuse(k * PERIOD_NS)))
    assert shown == [0, 0, 1, 1]
    g = make_fuser()
    W = RIG[0].apply(one)  # the same point in the world, seen by kinect-1 too
    g.add_frame("kinect-0", 0, one, [1.0])
    g.add_frame("kinect-1", 0, RIG[1].inverse().apply(W), [1.0])
    assert len(g.fuse(0)) == 1


def test_a_sensor_predicted_under_half_a_centimetre_weighs_by_its_error():
    """One near, precise sensor (1 mm sd, rated 0.17 cm) beside two poor ones (6 mm, rated
    about 1 cm): the fused markers beat the precise sensor alone. With the skeletons' error
    floor of 0.5 cm the precise one would weigh only 4 x a poor one, and the fused markers
    would be a third worse than it alone."""

    def mean_error(sensors):
        rng = np.random.default_rng(11)
        f = make_fuser(kalman=False)
        frames = run(f, rng, moving, 3.0, sensors=sensors, sigma=(0.0004, 0.0024, 0.0024))
        return float(np.mean(errors_against_truth(frames[10:])))

    precise = mean_error((0,))
    assert mean_error((0, 1, 2)) < precise, precise


def _seen_by_three(offset_m: np.ndarray, rated_cm: float = 0.5):
    """A marker still at CENTRE seen by the three sensors every frame, kinect-2's candidate
    ``offset_m`` (world, m) off the marker though rated ``rated_cm``: [fused frame]."""
    f = make_fuser(kalman=False)
    rng = np.random.default_rng(12)
    out = []
    for k in range(30):
        for s in range(3):
            W = CENTRE[None] + (offset_m[None] if s == 2 else 0.0)
            cam, _ = observe(rng, W, s, 0.0002)  # 0.5 mm sd at 2.5 m
            f.add_frame(f"kinect-{s}", k * PERIOD_NS + s * 11_000_000, cam, [rated_cm])
        out.append(f.fuse(k * PERIOD_NS + 25_000_000))
    return out


def test_a_sensor_far_off_its_predicted_error_is_left_out():
    """kinect-2 puts the marker 2.5 cm off (a corona on another surface) while rating it
    0.5 cm like the others: it is left out, the fused marker stays within 3 mm (the three
    weighted alike would put it 8 mm off)."""
    frames = _seen_by_three(np.array([0.025, 0.0, 0.0]))
    err = [np.linalg.norm(f.positions[0] - CENTRE) for f in frames[3:]]
    assert all(len(f) == 1 for f in frames[3:])
    assert max(err) < 0.003, max(err)
    assert all(f.contributors[0] == 2 for f in frames[3:])


def test_sensors_that_agree_within_their_errors_are_all_kept():
    frames = _seen_by_three(np.array([0.004, 0.0, 0.0]))
    assert all(f.contributors[0] == 3 for f in frames[3:])


def test_a_marker_made_twice_is_merged_into_the_older_id():
    """kinect-1's registration is 8 cm off at first: the marker both see becomes two fused
    markers, each fed by one sensor. The registration then comes nearer over a second (as a
    registrar converging does) and the two fused markers come together: once nearer than the
    match threshold, one is left, with the older id, fed by both sensors (without the merge
    both stay, each fed by its sensor)."""
    f = make_fuser(kalman=False)
    rng = np.random.default_rng(13)
    W = CENTRE[None]
    counts, ids = [], []
    for k in range(70):
        # 8 cm until frame 10, then less, down to 1.5 cm from frame 40 (a registration's
        # error left, or two sensors' biases): two fused markers 1.5 cm apart, each fed by one
        shift = 0.015 + 0.065 * min(max((40 - k) / 30, 0.0), 1.0)
        f.set_registration(
            "kinect-1",
            RigidTransform(RIG[1].rotation, RIG[1].translation + [shift, 0.0, 0.0], "kinect-1"),
        )
        for s in (0, 1):
            cam, _ = observe(rng, W, s, 0.0002)
            f.add_frame(f"kinect-{s}", k * PERIOD_NS + s * 11_000_000, cam, [0.5])
        fused = f.fuse(k * PERIOD_NS + 20_000_000)
        counts.append(len(fused))
        ids.append(fused.ids.tolist())
    assert counts[8] == 2
    first = min(ids[8])
    assert all(c == 1 for c in counts[45:]), counts
    assert all(i == [first] for i in ids[45:]), ids[45:]
    assert fused.contributors.tolist() == [2]
