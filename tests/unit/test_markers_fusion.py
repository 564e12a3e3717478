"""Marker fusion (fusionkit.markers.fusion): sensors' candidates in, stable fused markers out.

A small rig: three sensors around a 1.5 m-radius area (their camera -> world transforms known,
the world is sensor 0's camera frame), each capturing at 30 fps with its own phase and
reporting every marker it sees in its camera frame with noise that grows with the distance,
and a predicted error that says so (roughly: a rating, not the truth).
"""

from __future__ import annotations

import numpy as np
import pytest

import fusionkit.markers.fusion as fusion_module
from fusionkit.geometry import RigidTransform, look_at
from fusionkit.markers.fusion import MarkerFuser, MarkerFusionSettings, check_candidates
from fusionkit.markers.rays import fuse_along_rays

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


def observe(rng, world: np.ndarray, sensor: int, sigma_per_m: float, along: float = 1.0):
    """One sensor's candidates of the markers world (M, 3): (camera positions (M, 3),
    errors_cm (M,)): noise sd = sigma_per_m x distance across the ray, ``along`` times that
    along it (1: isotropic)."""
    T = RIG[sensor]
    cam = (world - T.translation) @ T.rotation  # p_cam = R^T (p_world - t)
    dist = np.linalg.norm(cam, axis=1)
    sd = sigma_per_m * dist
    noise = rng.normal(0.0, 1.0, cam.shape) * sd[:, None]
    ray = cam / dist[:, None]
    # scale the noise's component along the ray: n + (along - 1) (n . r) r
    noise += (along - 1.0) * np.einsum("mi,mi->m", noise, ray)[:, None] * ray
    noisy = cam + noise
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
    along: float = 1.0,
):
    """Feed the rig's frames and fuse at 30 Hz (35 ms late); returns [(t_s, fused, truth)]."""
    out = []
    n = int(seconds * 30)
    for k in range(n):
        for s in sensors:
            t = k * PERIOD_NS + s * 11_000_000
            W = markers_at(t / 1e9)
            seen = [m for m in range(len(W)) if visible(t / 1e9, m)]
            cam, err = observe(rng, W[seen], s, sigma[s], along)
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
    """Same motion and isotropic noise; with isotropic weights (ray_ratio 1, the paper's
    weighted mean) the fused error below the best sensor's alone."""

    def mean_error(sensors, approach):
        rng = np.random.default_rng(1)
        f = make_fuser(approach=approach, ray_ratio=1.0)
        frames = run(f, rng, moving, 3.0, sensors=sensors, sigma=(0.003, 0.005, 0.008))
        return float(np.mean(errors_against_truth(frames[10:])))

    single = [mean_error((s,), "weighted") for s in range(3)]
    for approach in ("weighted", "outlier"):
        fused = mean_error((0, 1, 2), approach)
        assert fused < 0.9 * min(single), (approach, fused, single)
    # best takes one sensor per marker: no better than the best sensor, far from the worst
    assert mean_error((0, 1, 2), "best") < max(single)


def test_fusion_along_the_rays_beats_isotropic_weights_when_depth_errs_less():
    """Each sensor errs 3 times less along its ray than across it (as the simulated rig's
    detections do): weighting each observation's axes by that (ray_ratio < 1) beats the
    isotropic mean, and the default ratio keeps most of the gain."""

    def mean_error(**kw):
        rng = np.random.default_rng(2)
        f = make_fuser(kalman=False, **kw)
        frames = run(f, rng, moving, 3.0, sigma=(0.005, 0.005, 0.005), along=1 / 3)
        return float(np.mean(errors_against_truth(frames[10:])))

    isotropic = mean_error(ray_ratio=1.0)
    matched = mean_error(ray_ratio=1 / 3)
    default = mean_error()
    # measured: -17 % and -14 % (the rest of the error is the motion between frames)
    assert matched < 0.88 * isotropic, (matched, isotropic)
    assert default < 0.92 * isotropic, (default, isotropic)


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
        f = make_fuser(kalman=False, ray_ratio=1.0)  # isotropic noise, isotropic weights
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


def _swing(t_s: float) -> np.ndarray:
    """One marker swung on a 25 cm circle at 2.5 m/s (a wand in a quick hand): the path bends
    away from the straight line along its velocity by 1.4 cm a frame, more between sensors'
    frames out of phase and with the velocity's lag."""
    w = 10.0  # rad/s
    return CENTRE + 0.25 * np.array([[np.cos(w * t_s), np.sin(w * t_s), 0.0]])


def test_a_fast_swung_marker_keeps_its_id(monkeypatch):
    """Two things keep a swung marker: the match gate widens by half the way the marker moves
    between its fused time and a frame's, and the marker's velocity is measured in every frame
    by the sensors that saw it twice (:meth:`MarkerFuser._velocity`). Either alone holds this
    2.5 m/s swing; with neither the swing's bend loses the marker again and again (measured:
    10 ids in 1.6 s, 2.9 cm off). Much faster swings (4 m/s on this circle) are lost either
    way (measured: 6 ids, 10 without the measured velocity)."""
    measure = MarkerFuser.__dict__["_velocity"]

    def ids_seen(speed_gate: float, measured: bool) -> set[int]:
        monkeypatch.setattr(fusion_module, "_SPEED_GATE", speed_gate)
        no_measure = staticmethod(lambda g: None)
        monkeypatch.setattr(MarkerFuser, "_velocity", measure if measured else no_measure)
        frames = run(make_fuser(), np.random.default_rng(3), _swing, 2.0, sigma=(1e-3,) * 3)
        return {int(i) for _, f, _ in frames[10:] for i in f.ids}

    assert len(ids_seen(0.5, True)) == 1  # the default
    assert len(ids_seen(0.0, True)) == 1  # the measured velocity alone
    assert len(ids_seen(0.5, False)) == 1  # the widened gate alone
    assert len(ids_seen(0.0, False)) > 1  # neither: the failure, so the test can tell


def test_a_fast_body_s_marker_comes_back_beside_its_tracked_sibling():
    """Two markers 7 cm apart on a body swung at 3 m/s (a tool in a quick hand), the second
    hidden for a second (its track forgotten): when it is seen again, it lies within its
    sibling's gate, widened by the speed. A candidate left there is another marker, not the
    sibling seen badly, since the frame gave the sibling its own candidate (simulated rig,
    seed 1: the tool's other markers were dropped for as long as one was tracked). It is fused
    again, on a new id, near the truth."""
    w = 6.0  # rad/s on a 0.5 m circle: 3 m/s

    def body(t_s: float) -> np.ndarray:
        a = w * t_s + np.array([0.0, 0.14])  # 0.14 rad apart on the circle: 7 cm
        return CENTRE + 0.5 * np.column_stack([np.cos(a), np.sin(a), np.zeros(2)])

    def visible(t_s: float, m: int) -> bool:
        return not (m == 1 and 0.3 < t_s < 1.3)

    frames = run(make_fuser(), np.random.default_rng(5), body, 2.5, sigma=(1e-3,) * 3,
                 visible=visible)  # fmt: skip
    back = [(t, f, x) for t, f, x in frames if t > 1.5]
    both = [(t, f, x) for t, f, x in back if len(f) == 2]
    assert len(both) >= 0.9 * len(back), f"{len(both)} of {len(back)} frames with both"
    assert np.mean(errors_against_truth(both)) < 0.01


def _observation(sensor: str, t_s: float, x: np.ndarray, error_cm: float = 0.2):
    return fusion_module._Observation(sensor, int(t_s * 1e9), x, error_cm, np.zeros(3))


def test_a_marker_s_velocity_is_measured_by_each_sensor_free_of_its_bias():
    """A marker at 3 m/s along x whose track still says it stands: two sensors that saw it in
    two frames, each off by its own bias (2 cm, -1.5 cm), measure 3 m/s (the bias cancels in a
    sensor's own difference; one across the two sensors is off by 3.5 cm over 11 ms, 3 m/s);
    the track's velocity, a prior of 1 m/s sd, pulls a little, and a new marker's none. No
    sensor with two frames: None."""
    v_true = np.array([3.0, 0.0, 0.0])
    track = fusion_module._Track(1, 0, np.zeros(3), np.zeros(3), moving=True)
    bias = {"kinect-0": np.array([0.02, 0.0, 0.0]), "kinect-1": np.array([-0.015, 0.0, 0.0])}
    obs = [
        _observation(s, t, v_true * t + bias[s])
        for s, times in (("kinect-0", (0.000, 0.033)), ("kinect-1", (0.011, 0.044)))
        for t in times
    ]
    v = MarkerFuser._velocity(fusion_module._Group(track, obs))
    assert v is not None
    np.testing.assert_allclose(v, v_true, atol=0.02)
    assert v[0] < v_true[0]  # the prior's pull
    # a new marker's velocity is unknown, not 0: no prior, the measurement as it is
    new = fusion_module._Track(2, 0, np.zeros(3), np.zeros(3))
    v_new = MarkerFuser._velocity(fusion_module._Group(new, obs))
    assert v_new is not None
    np.testing.assert_allclose(v_new, v_true, atol=1e-9)
    lone = [
        _observation("kinect-0", 0.0, bias["kinect-0"]),
        _observation("kinect-1", 0.011, np.zeros(3)),
    ]
    assert MarkerFuser._velocity(fusion_module._Group(track, lone)) is None


def test_fusing_along_the_rays_takes_each_view_s_depth():
    """Two sensors at right angles, each exact along its ray and 1 cm off across it (in the
    plane of both rays): the fused point is exact (each one's depth fixes the other's lateral
    error); a lone
    observation keeps its position and error; rho = 1 is the inverse-variance mean."""
    truth = np.array([0.0, 0.0, 2.0])
    centres = np.array([[[0.0, 0.0, 0.0]], [[2.0, 0.0, 2.0]]])  # (S, K, 3)
    # sensor 0 looks along +z and errs in x; sensor 1 looks along -x and errs in z
    V = np.array([[[0.01, 0.0, 2.0]], [[0.0, 0.0, 2.01]]])
    e = np.array([[1.0], [1.0]])
    keep = np.ones((2, 1), bool)
    X, ef = fuse_along_rays(V, e, keep, centres, rho=0.01, floor_cm=0.1)
    # within 0.1 mm (the rays tilt by the lateral errors themselves); an isotropic mean: 7 mm
    np.testing.assert_allclose(X[0], truth, atol=1e-4)
    # tight in x and z, but y is across both rays: 0.5 cm^2 there, e_f = sqrt(0.5 / 2) cm
    assert ef[0] == pytest.approx(0.5, rel=0.01)
    alone, e_alone = fuse_along_rays(V, e, np.array([[True], [False]]), centres, 0.6, 0.1)
    np.testing.assert_allclose(alone[0], V[0, 0])
    assert e_alone[0] == pytest.approx(1.0)
    mean, _ = fuse_along_rays(V, np.array([[1.0], [2.0]]), keep, centres, 1.0, 0.1)
    np.testing.assert_allclose(mean[0], (4 * V[0, 0] + V[1, 0]) / 5)  # weights e^-2
    none, e_none = fuse_along_rays(V, e, np.zeros((2, 1), bool), centres, 0.6, 0.1)
    assert np.isnan(none).all() and np.isnan(e_none).all()
