"""The marker core on rendered Kinect v2 IR and depth images (real OpenCV, the image simulator).

Each test renders a frame with ``fusionkit.sim.ir_images`` (one sensor of the default rig, real
intrinsics and distortion) and runs the extraction of ``fusionkit.markers`` on it.
"""

import numpy as np
import pytest

from fusionkit.markers.corona import CoronaParams
from fusionkit.markers.detect import DetectParams, detect_markers
from fusionkit.markers.error_model import FEATURE_NAMES, MarkerErrorModel, fit, marker_features
from fusionkit.markers.extract import extract_blobs
from fusionkit.markers.mask import MaskLearner, MaskRegion, keep_image
from fusionkit.sim.ir_images import IR_SATURATION, SensorImager, project_points
from fusionkit.sim.rig import default_rig


@pytest.fixture(scope="module")
def imager():
    sensor = default_rig(4, 1).sensors[0]
    return SensorImager(sensor.intrinsics, sensor.cam2world, seed=3)


def _params(radius_m: float | None = None) -> DetectParams:
    return DetectParams(corona=CoronaParams(marker_radius_m=radius_m))


def test_a_marker_at_a_known_pixel_comes_back_within_a_tenth_of_a_pixel(imager):
    intr = imager.intr
    z, dia = 1.2, 0.025
    for k in range(6):
        # sub-pixel steps across a pixel, off the optical axis (the distortion counts)
        centre = np.array([0.05 + 0.0007 * k, -0.03 + 0.0005 * k, z])
        ir, depth, _ = imager.render(np.array([[*centre, dia]]))
        found = detect_markers(ir, depth, intr, _params(dia / 2))
        assert len(found) == 1, found.rejected
        truth_uv = project_points(intr, centre[None])[0]
        assert np.linalg.norm(found.uv[0] - truth_uv) < 0.1
        # 3-D within the depth noise: 3 sigma of one depth sample at this distance
        sigma = float(imager.depth_sigma_m(z, 0.0))
        assert np.linalg.norm(found.positions[0] - centre) < 3 * sigma


def test_a_saturated_marker_with_invalid_centre_depth_gets_its_z_from_the_corona(imager):
    intr = imager.intr
    centre = np.array([-0.2, 0.1, 2.0])
    ir, depth, _ = imager.render(np.array([[*centre, 0.02]]))
    u, v = np.round(project_points(intr, centre[None])[0]).astype(int)
    assert ir[v, u] == IR_SATURATION and depth[v, u] == 0  # the marker itself: no depth
    found = detect_markers(ir, depth, intr, _params(0.01))
    assert len(found) == 1
    assert found.samples[0] >= 8
    z_front = centre[2] * (1 - 0.01 / np.linalg.norm(centre))  # the corona sees the front
    assert abs(found.positions[0][2] - centre[2]) < 3 * float(imager.depth_sigma_m(2.0, 0.0))
    assert abs(found.positions[0][2] - z_front) > 0.005  # the centre, not the surface


@pytest.mark.parametrize("diameter, z", [(0.06, 1.5), (0.003, 1.0)], ids=["too-big", "too-small"])
def test_a_blob_too_big_or_too_small_for_its_distance_is_rejected(imager, diameter, z):
    ir, depth, _ = imager.render(np.array([[0.1, 0.0, z, diameter]]))
    assert len(extract_blobs(ir)) == 1  # it is a blob, and round
    found = detect_markers(ir, depth, imager.intr)
    assert len(found) == 0
    assert found.rejected["size"] == 1


def test_markers_of_every_size_in_range_pass_the_size_check(imager):
    for z in (0.8, 1.5, 2.5, 3.5):
        for dia in (0.01, 0.015, 0.025):
            ir, depth, _ = imager.render(np.array([[0.0, 0.1, z, dia]]))
            found = detect_markers(ir, depth, imager.intr)
            assert len(found) == 1, (z, dia, found.rejected)


def test_a_masked_stray_reflection_is_never_published(imager):
    intr = imager.intr
    spot = np.array([[0.3, -0.2, 3.0, 0.02]])  # a shiny fitting in the room
    learner = MaskLearner((intr.height, intr.width))
    for _ in range(10):  # no marker meant to be in view
        learner.add(imager.render(spot)[0])
    keep = keep_image((intr.height, intr.width), learned=learner.mask())
    marker = np.array([[-0.3, 0.1, 2.0, 0.02]])
    spot_uv = project_points(intr, spot[:, :3])[0]
    for _ in range(10):
        ir, depth, _ = imager.render(np.concatenate([spot, marker]))
        assert len(detect_markers(ir, depth, intr)) == 2  # unmasked: both
        found = detect_markers(ir, depth, intr, keep=keep)
        assert len(found) == 1
        assert np.linalg.norm(found.uv[0] - spot_uv) > 20


def test_a_manual_mask_region_hides_what_is_inside_it(imager):
    intr = imager.intr
    marker = np.array([[0.0, 0.0, 2.0, 0.02]])
    u, v = project_points(intr, marker[:, :3])[0].astype(int)
    keep = keep_image((intr.height, intr.width), (MaskRegion(u - 10, v - 10, u + 10, v + 10),))
    ir, depth, _ = imager.render(marker)
    assert len(detect_markers(ir, depth, intr, keep=keep)) == 0


def test_two_markers_closer_than_a_blob_diameter_are_one_not_a_phantom(imager):
    intr = imager.intr
    a, b = np.array([0.1, 0.0, 2.0]), np.array([0.112, 0.004, 2.0])  # 1.3 cm apart, 2 cm each
    ir, depth, _ = imager.render(np.array([[*a, 0.02], [*b, 0.02]]))
    assert len(extract_blobs(ir)) == 1  # the blobs merge in the image
    found = detect_markers(ir, depth, intr)
    assert len(found) == 1
    # the one candidate lies between the two markers, not beyond either
    p = found.positions[0]
    assert np.linalg.norm(p - a) < np.linalg.norm(b - a) + 0.01
    assert np.linalg.norm(p - b) < np.linalg.norm(b - a) + 0.01


def test_a_marker_cut_in_two_blobs_by_a_thin_occluder_is_one_candidate(imager):
    """A 6 mm rod 20 cm in front of a 2.5 cm marker, off its centre, cuts its blob into a
    large part and a sliver (15 and 4 px): two candidates 1-3 cm apart without the merge
    (the simulated rig's second largest source of false positives); one, the larger part,
    counted as ``split``."""
    intr = imager.intr
    centre = np.array([0.0, 0.1, 2.0])
    free = detect_markers(*imager.render(np.array([[*centre, 0.025]]))[:2], intr)
    rod = np.array([[[0.0045, -0.5, 1.8], [0.0045, 0.6, 1.8]]])
    ir, depth, _ = imager.render(np.array([[*centre, 0.025]]), rod, np.array([0.003]))
    assert len(extract_blobs(ir)) == 2
    found = detect_markers(ir, depth, intr)
    assert len(found) == 1 and found.rejected["split"] == 1
    assert np.linalg.norm(found.positions[0] - centre) < 0.01
    assert found.errors_cm[0] >= free.errors_cm[0]


def test_two_markers_of_a_prop_apart_in_the_image_stay_two(imager):
    intr = imager.intr
    a, b = np.array([0.1, 0.0, 3.5]), np.array([0.16, 0.0, 3.5])  # 6 cm apart at 3.5 m
    found = detect_markers(*imager.render(np.array([[*a, 0.015], [*b, 0.015]]))[:2], intr)
    assert len(found) == 2 and found.rejected["split"] == 0


def test_a_partly_covered_marker_is_biased_and_predicted_worse(imager):
    intr = imager.intr
    centre = np.array([0.0, 0.1, 2.0])
    free = detect_markers(*imager.render(np.array([[*centre, 0.025]]))[:2], intr)
    # a forearm-sized capsule 30 cm in front, covering about half of the blob
    cap = np.array([[[0.0075, -0.5, 1.7], [0.0075, 0.6, 1.7]]])
    ir, depth, vis = imager.render(np.array([[*centre, 0.025]]), cap, np.array([0.0065]))
    assert 0.2 < vis[0] < 0.8
    covered = detect_markers(ir, depth, intr)
    if len(covered):  # it may also be refused (its corona on the arm); if not, it is worse
        shift = np.linalg.norm(covered.uv[0] - free.uv[0])
        assert shift > 0.3
        assert covered.errors_cm[0] > free.errors_cm[0]


def test_images_of_the_wrong_size_or_type_are_refused_naming_them(imager):
    ir, depth, _ = imager.render(np.zeros((0, 4)))
    with pytest.raises(ValueError, match="depth"):
        detect_markers(ir, depth[:-1], imager.intr)
    with pytest.raises(ValueError, match="ir"):
        detect_markers(ir.astype(np.float32), depth, imager.intr)


def _measurements(rng, n):
    """n candidates' situations: z (m), area (px), corona inliers, spread (m), border (px)."""
    return (
        rng.uniform(1.2, 4.5, n),
        rng.uniform(2, 120, n),
        rng.integers(12, 70, n),
        rng.uniform(0.0, 0.01, n),
        rng.uniform(0, 250, n),
    )


def test_the_error_model_fit_recovers_its_coefficients():
    # errors that follow the power law exactly, times log-normal scatter (sd 0.5 in ln e)
    rng = np.random.default_rng(0)
    n = 4000
    feats = marker_features(*_measurements(rng, n))
    true = np.array([9.0, 1.0, -3.0, 0.5, 0.4, 0.3])
    errors_m = np.exp(feats @ true + 0.5 * rng.standard_normal(n)) / 100.0
    model = fit(feats, errors_m)
    assert len(model.coef) == len(FEATURE_NAMES)
    # the slopes (exponents of z, inliers, area, spread; the edge's factor) come back
    np.testing.assert_allclose(model.coef[1:], true[1:], atol=0.08)
    # and the prediction is scaled to the mean error, not its median
    got = model.predict_cm(feats)
    assert abs(got.mean() / (errors_m.mean() * 100) - 1) < 0.05


def test_the_error_model_fit_is_not_set_by_the_tail():
    # 6 % of candidates are blunders (1-4 cm whatever their situation: a flying pixel, a blob
    # merged with a stray reflection), as the simulator's corona depth gives: they must not
    # flatten the model, or near, good markers are predicted at several times their error and
    # the fusion's weights flatten (issue 13: 0.35 cm predicted, 0.12 cm measured). A fit of
    # the logarithm weighs a blunder like any other candidate.
    rng = np.random.default_rng(1)
    n = 6000
    feats = marker_features(*_measurements(rng, n))
    true = np.array([9.0, 1.0, -3.0, 0.5, 0.4, 0.0])
    core = np.exp(feats @ true + 0.4 * rng.standard_normal(n)) / 100.0
    blunder = rng.random(n) < 0.06
    errors_m = np.where(blunder, rng.uniform(0.01, 0.04, n), core)
    want = MarkerErrorModel(tuple(true)).predict_cm(feats)
    lo, hi = want < np.percentile(want, 10), want > np.percentile(want, 90)

    def contrast(p):  # the worst rated tenth's median error over the best rated tenth's
        return np.median(p[hi]) / np.median(p[lo])

    robust = contrast(fit(feats, errors_m).predict_cm(feats))
    plain = contrast(fit(feats, errors_m, rounds=1, trim=np.inf).predict_cm(feats))
    assert robust > 0.9 * contrast(want), (robust, contrast(want))
    assert plain < 0.8 * contrast(want)  # what the untrimmed fit does (measured: 0.69)


@pytest.mark.parametrize("speckle", [0, 400], ids=["sparse", "speckled"])
def test_stacked_components_equal_opencvs_on_the_whole_image(speckle):
    import cv2

    from fusionkit.markers.extract import _components

    rng = np.random.default_rng(speckle)
    binary = np.zeros((424, 512), np.uint8)
    for _ in range(25):  # discs, some touching, some on the border
        u, v, r = rng.integers(0, 512), rng.integers(0, 424), rng.integers(1, 9)
        cv2.circle(binary, (int(u), int(v)), int(r), 255, -1)
    binary[rng.integers(0, 424, speckle), rng.integers(0, 512, speckle)] = 255
    n1, l1, s1, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    n2, l2, s2 = _components(binary)
    assert n1 == n2
    # the same boxes and areas (OpenCV labels 2 x 2 blocks, so the order may differ; the
    # background's row is the stacked image's) ...
    assert sorted(map(tuple, s1[1:].tolist())) == sorted(map(tuple, s2[1:].tolist()))
    # ... and the same partition of the pixels: each of ours is exactly one of OpenCV's
    assert ((l1 > 0) == (l2 > 0)).all()
    for lab in range(1, n2):
        assert len(np.unique(l1[l2 == lab])) == 1
