"""Rigid bodies (fusionkit.markers.rigid) and their definitions file (markers.definitions).

Bodies are seen as fused markers with shuffled ids and positions with noise; every check is
against the pose they were placed in.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.geometry import quat_to_matrix, rotation_angle_deg
from fusionkit.markers import definitions as defs_file
from fusionkit.markers.rigid import (
    RigidBodyDefinition,
    RigidBodyTracker,
    check_definition,
    random_definition,
)

THR = 0.015
#: Three props (random_definition, seed 0; the cube's marker 3 moved off the line of 1 and 2):
#: a 3-marker wand, a 4- and a 5-marker body.
WAND = RigidBodyDefinition(
    "wand", [[0.063, -0.083, -0.095], [-0.12, 0.07, 0.083], [0.057, 0.013, 0.012]]
)
CUBE = RigidBodyDefinition(
    "cube",
    [
        [-0.161, -0.147, 0.037],
        [0.008, -0.003, -0.029],
        [0.131, 0.115, 0.034],
        [0.017, 0.057, -0.013],  # moved 3.3 cm: markers 1-3 were 1.3 cm (rms) off a line
    ],
)
STAR = RigidBodyDefinition(
    "star",
    [
        [-0.087, 0.076, -0.11],
        [-0.047, 0.136, 0.195],
        [0.03, -0.049, -0.075],
        [0.144, -0.053, -0.045],
        [-0.039, -0.109, 0.035],
    ],
)
BODIES = (WAND, CUBE, STAR)


def place(body: RigidBodyDefinition, R: np.ndarray, t) -> np.ndarray:
    """The body's markers (n, 3) in the world at pose (R, t): x = R p + t."""
    return body.points @ R.T + np.asarray(t, dtype=float)


def scene(rng, poses, noise_m=0.0, hide=()):
    """Fused markers of bodies at poses {body: (R, t)}: (ids, positions, errors, truth id ->
    (body name, marker index)), shuffled, ``hide``: (body name, marker index) left out."""
    X, who = [], []
    for body, (R, t) in poses.items():
        for i, x in enumerate(place(body, R, t)):
            if (body.name, i) not in hide:
                X.append(x)
                who.append((body.name, i))
    X = np.array(X) + rng.normal(0.0, noise_m, (len(X), 3))
    order = rng.permutation(len(X))
    ids = rng.choice(10_000, len(X), replace=False)
    return ids, X[order], np.full(len(X), 0.5), {int(ids[k]): who[o] for k, o in enumerate(order)}


def by_name(poses):
    return {p.name: p for p in poses}


def test_the_props_are_valid_definitions():
    RigidBodyTracker(BODIES, THR)  # checks each and against the others


def test_a_definition_with_ambiguous_distances_is_refused_naming_them():
    # a right triangle with legs of 10.0 and 10.5 cm: two connections 0.5 cm apart
    body = RigidBodyDefinition("bad", [[0, 0, 0], [0.10, 0, 0], [0, 0.105, 0]])
    with pytest.raises(ValueError) as err:
        check_definition(body, THR)
    msg = str(err.value)
    assert "ambiguous distances" in msg
    assert "0-1 (10.00 cm)" in msg and "0-2 (10.50 cm)" in msg
    with pytest.raises(ValueError, match="ambiguous distances"):
        RigidBodyTracker([body], THR)
    # the same body passes with a threshold below the gap
    check_definition(body, 0.004)


def test_markers_closer_than_the_threshold_are_refused():
    body = RigidBodyDefinition("twin", [[0, 0, 0], [0.01, 0, 0], [0, 0.2, 0.05]])
    with pytest.raises(ValueError, match=r"markers 0 and 1 are 1\.0 cm apart"):
        check_definition(body, THR)


def test_a_body_that_repeats_another_ones_triangle_is_refused_naming_both():
    copy = RigidBodyDefinition("copy", np.vstack([WAND.points, [[0.3, 0.2, 0.1]]]))
    with pytest.raises(ValueError, match="copy: markers .* form the triangle of wand's"):
        RigidBodyTracker([WAND, copy], THR)


def test_a_definition_with_its_markers_on_a_line_is_refused():
    """The old simulated wand: its third marker 3 cm off a 30 cm stick, 0.56 cm (rms) off the
    line; its roll about that line was 23-26 degrees off on the simulated rig."""
    wand = RigidBodyDefinition("stick", [[0, 0, 0], [0, 0.12, 0], [0.03, 0.30, 0]])
    with pytest.raises(
        ValueError, match=r"stick: its markers lie within 0\.56 cm \(rms\) of a line"
    ):
        check_definition(wand, THR)


def test_a_four_marker_body_with_three_on_a_line_is_refused_naming_them():
    """A body of 4 keeps its pose through the loss of any one marker: the other three must
    give an orientation (here losing marker 3 leaves 0, 1, 2 on a line)."""
    body = RigidBodyDefinition(
        "tee", [[0, 0, 0], [0.075, 0.002, 0.0], [0.20, -0.001, 0.002], [-0.016, 0.132, 0.061]]
    )
    with pytest.raises(ValueError, match=r"tee: markers \[0, 1, 2\] lie within"):
        check_definition(body, THR)


#: Five markers, three of them (0, 1, 2) within 1.2 mm of a line: valid (any four are off a
#: line), but seen as those three alone it has no orientation.
FIVE = RigidBodyDefinition(
    "five",
    [
        [0.0, 0.0, 0.0],
        [0.075, 0.002, 0.0],
        [0.2, -0.001, 0.002],
        [-0.077, 0.094, -0.133],
        [-0.131, 0.183, -0.115],
    ],
)


def test_a_body_seen_only_by_markers_on_a_line_is_not_reported():
    rng = np.random.default_rng(14)
    R, t = Rotation.random(random_state=15).as_matrix(), np.array([0.1, 1.0, 2.2])
    tracker = RigidBodyTracker([FIVE], THR)
    ids, X, e, _ = scene(rng, {FIVE: (R, t)}, 0.0005, {("five", 3), ("five", 4)})
    assert tracker.solve(ids, X, e) == []
    ids, X, e, _ = scene(rng, {FIVE: (R, t)}, 0.0005, {("five", 4)})
    (p,) = tracker.solve(ids, X, e)  # with a marker off the line: found, turn and all
    assert rotation_angle_deg(quat_to_matrix(p.orientation), R) < 2.0


def test_a_mirror_image_of_a_body_matches_its_distances_but_not_its_confidence():
    """The mirror image of a non-planar body has every one of its distances, but no turn
    puts the body on it: the fit's residual lowers the confidence (the distances alone kept
    it at 1)."""
    mirrored = STAR.points * np.array([-1.0, 1.0, 1.0]) + [0.0, 1.0, 2.5]
    real = STAR.points + [0.0, 1.0, 2.5]
    tracker = RigidBodyTracker([STAR], THR)
    (m,) = tracker.solve(np.arange(5), mirrored, np.full(5, 0.5))
    (r,) = RigidBodyTracker([STAR], THR).solve(np.arange(5), real, np.full(5, 0.5))
    assert r.confidence > 0.99
    assert m.confidence < 0.5, m.confidence


def test_bad_definitions_are_refused_naming_the_field():
    with pytest.raises(ValueError, match="3..16 markers, got 2"):
        RigidBodyDefinition("two", [[0, 0, 0], [0.1, 0, 0]])
    with pytest.raises(ValueError, match="invalid body name"):
        RigidBodyDefinition("a/b", WAND.points)
    with pytest.raises(ValueError, match="finite"):
        RigidBodyDefinition("nan", [[0, 0, np.nan], [0.1, 0, 0], [0, 0.2, 0]])


def test_every_body_is_found_with_its_markers_and_pose():
    rng = np.random.default_rng(1)
    poses = {
        b: (Rotation.random(random_state=k).as_matrix(), [0.6 * k - 0.6, 1.0, 2.5])
        for k, b in enumerate(BODIES)
    }
    ids, X, e, truth = scene(rng, poses)
    found = by_name(RigidBodyTracker(BODIES, THR).solve(ids, X, e))
    assert set(found) == {"wand", "cube", "star"}
    for b, (R, t) in poses.items():
        p = found[b.name]
        assert [truth[int(i)] for i in p.marker_ids] == [(b.name, i) for i in range(b.n)]
        assert np.allclose(p.position, t, atol=1e-9)
        assert rotation_angle_deg(quat_to_matrix(p.orientation), R) < 1e-4  # arccos rounding
        assert p.confidence > 0.99 and p.markers_used == b.n


@pytest.mark.parametrize("body", [CUBE, STAR], ids=lambda b: b.name)
def test_a_body_with_one_marker_hidden_keeps_its_identity_and_pose(body):
    rng = np.random.default_rng(2)
    tracker = RigidBodyTracker(BODIES, THR)
    R, t = Rotation.random(random_state=3).as_matrix(), np.array([0.2, 1.1, 2.0])
    others = {WAND: (np.eye(3), [-0.8, 1.0, 2.5])}
    for hidden in range(body.n):
        ids, X, e, truth = scene(rng, {body: (R, t), **others}, 0.001, {(body.name, hidden)})
        p = by_name(tracker.solve(ids, X, e))[body.name]
        assert p.markers_used == body.n - 1
        assert p.marker_ids[hidden] == -1
        assert all(truth[int(i)] == (body.name, k) for k, i in enumerate(p.marker_ids) if i >= 0)
        assert np.linalg.norm(p.position - t) < 0.005
        assert rotation_angle_deg(quat_to_matrix(p.orientation), R) < 2.0


def test_a_three_marker_body_with_one_hidden_is_not_reported():
    rng = np.random.default_rng(4)
    ids, X, e, _ = scene(rng, {WAND: (np.eye(3), [0, 1, 2])}, 0.0, {("wand", 1)})
    assert RigidBodyTracker(BODIES, THR).solve(ids, X, e) == []


def test_two_bodies_crossing_never_swap_markers():
    """Two bodies pass through each other (their centres 2 cm apart at the closest) while
    turning, a stray marker beside them; markers keep their ids except where two pass
    closer than 3 cm (a marker fusion would swap those): there they get fresh ids."""
    rng = np.random.default_rng(5)
    tracker = RigidBodyTracker(BODIES, THR)
    ids = {}  # (body, marker) -> fused id
    next_id = 1
    for k in range(90):
        s = k / 89.0
        pose = {
            CUBE: (Rotation.from_rotvec([0, 3 * s, 0]).as_matrix(), [-0.4 + 0.8 * s, 1.0, 2.5]),
            STAR: (Rotation.from_rotvec([2 * s, 0, 1]).as_matrix(), [0.4 - 0.8 * s, 1.02, 2.5]),
        }
        X, who = [], []
        for b, (R, t) in pose.items():
            X.extend(place(b, R, t))
            who.extend((b.name, i) for i in range(b.n))
        X.append(np.array([0.0, 0.8, 2.4]))  # a stray reflection
        who.append(("stray", 0))
        X = np.array(X) + rng.normal(0, 0.001, (len(X), 3))
        D = np.linalg.norm(X[:, None] - X[None], axis=-1) + np.eye(len(X))
        for m in np.flatnonzero((D < 0.03).any(1)):
            ids[who[m]] = next_id = next_id + 1
        for w in who:
            if w not in ids:
                ids[w] = next_id = next_id + 1
        fid = np.array([ids[w] for w in who])
        order = rng.permutation(len(X))
        truth = {int(fid[m]): who[m] for m in range(len(X))}
        found = by_name(tracker.solve(fid[order], X[order], np.full(len(X), 0.5)))
        for b, (_, t) in pose.items():
            p = found.get(b.name)
            if p is None:
                continue
            names = {truth[int(i)][0] for i in p.marker_ids if i >= 0}
            assert names == {b.name}, f"frame {k}: {b.name} took {names}"
            assert np.linalg.norm(p.position - t) < 0.01, f"frame {k}: {b.name}"
        assert len(found) == 2 or k in range(30, 60), f"frame {k}: found {sorted(found)}"


def test_a_kept_body_holds_a_marker_rated_poor_that_a_new_body_would_not_take():
    """The cube is tracked with its four markers; then marker 0 is hidden and marker 1 is
    2 cm off (one far sensor sees it, rating it 1.2 cm): the body keeps its identity on its
    three markers, the fused ids saying it is the same. A tracker seeing that frame first does
    not identify it (its distances are off by more than the 1.5 cm threshold)."""
    R, t = Rotation.from_rotvec([0.2, 0.5, 0.1]).as_matrix(), np.array([0.1, 1.0, 2.4])
    X = place(CUBE, R, t)
    ids = np.array([11, 12, 13, 14])
    tracker = RigidBodyTracker([CUBE], THR)
    (p,) = tracker.solve(ids, X, np.full(4, 0.4))
    off = X.copy()
    # 2 cm off, away from markers 2 and 3: its connections to them 1.6-2 cm longer
    away = X[1] - (X[2] + X[3]) / 2
    off[1] += 0.02 * away / np.linalg.norm(away)
    errors = np.array([0.4, 1.2, 0.4, 0.4])
    held = tracker.solve(ids[1:], off[1:], errors[1:])
    assert [b.marker_ids.tolist() for b in held] == [[-1, 12, 13, 14]]
    # three markers, one 2 cm off: the origin within that (1.7 cm), the confidence says so
    assert np.linalg.norm(held[0].position - t) < 0.02
    assert held[0].confidence < 0.6
    assert RigidBodyTracker([CUBE], THR).solve(ids[1:], off[1:], errors[1:]) == []


def test_the_pose_weighs_markers_by_their_predicted_errors_below_half_a_centimetre():
    """Three of the cube's markers exact and rated 0.1 cm, the fourth 1 cm off and rated
    0.45 cm: the fit follows the three (weights 1 / e^2: 100 against 5). With the skeletons'
    0.5 cm floor all four weighed alike and the origin moved 2.5 mm."""
    R, t = Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix(), np.array([0.0, 1.0, 2.0])
    X = place(CUBE, R, t)
    X[3] += [0.01, 0.0, 0.0]
    (p,) = RigidBodyTracker([CUBE], THR).solve(np.arange(4), X, [0.1, 0.1, 0.1, 0.45])
    assert np.linalg.norm(p.position - t) < 0.001
    assert rotation_angle_deg(quat_to_matrix(p.orientation), R) < 0.5


def test_pose_error_of_a_noisy_body_is_within_the_noise():
    rng = np.random.default_rng(6)
    sigma = 0.003  # 3 mm per axis and marker
    tracker = RigidBodyTracker(BODIES, THR)
    pos_err, ang_err = [], []
    for k in range(200):
        R, t = Rotation.random(random_state=100 + k).as_matrix(), rng.uniform(-1, 1, 3)
        ids, X, e, _ = scene(rng, {STAR: (R, t)}, sigma)
        p = by_name(tracker.solve(ids, X, np.full(len(X), 0.3)))["star"]
        pos_err.append(np.linalg.norm(p.position - t))
        ang_err.append(rotation_angle_deg(quat_to_matrix(p.orientation), R))
    # the centroid of 5 markers: 3D error ~ sigma sqrt(3 / 5) = 2.3 mm on average
    assert np.mean(pos_err) < sigma
    # rotation: sigma over the body's ~12 cm radius, ~1.4 degrees: well under 2
    assert np.mean(ang_err) < 2.0


def test_a_stray_marker_on_a_connection_is_resolved_by_the_deviation():
    """A stray marker that has one of the body's connections to the body's markers (within
    the threshold, but farther off than the real one) does not replace the real marker."""
    rng = np.random.default_rng(7)
    R, t = np.eye(3), np.array([0.0, 1.0, 2.0])
    X = place(CUBE, R, t)
    d01 = np.linalg.norm(X[0] - X[1])
    # a point at distance d01 + 1 cm from marker 0, away from the body
    stray = X[0] + (X[0] - t) / np.linalg.norm(X[0] - t) * (d01 + 0.01)
    Y = np.vstack([X, stray])
    p = by_name(RigidBodyTracker(BODIES, THR).solve(np.arange(5), Y, np.full(5, 0.5)))["cube"]
    assert p.marker_ids.tolist() == [0, 1, 2, 3]
    assert p.confidence > 0.9
    del rng


def test_random_definition_keeps_the_margin():
    rng = np.random.default_rng(8)
    a = random_definition(rng, "a", 4, margin_m=0.02)
    b = random_definition(rng, "b", 4, others=[a], margin_m=0.02)
    RigidBodyTracker([a, b], 0.02)


# -- the definitions file ---------------------------------------------------------------------


def test_definitions_round_trip_through_the_file(tmp_path):
    path = tmp_path / "rigid.toml"
    defs_file.save_definitions(path, BODIES)
    back = defs_file.load_definitions(path, THR)
    assert [b.name for b in back] == ["wand", "cube", "star"]
    for a, b in zip(BODIES, back, strict=True):
        assert np.allclose(a.points, b.points, atol=1e-4)
    assert defs_file.load_definitions(tmp_path / "none.toml", THR) == []


def test_define_from_markers_and_remove():
    R, t = Rotation.random(random_state=9).as_matrix(), [1.0, 1.2, 2.0]
    defs = defs_file.define([WAND], "cube", place(CUBE, R, t), THR)
    assert [b.name for b in defs] == ["wand", "cube"]
    # defined as held: the same shape, centred, in the pose it was held in
    assert np.allclose(defs[1].distances(), CUBE.distances())
    assert np.allclose(defs[1].points.mean(0), 0.0)
    with pytest.raises(ValueError, match="ambiguous distances"):
        defs_file.define(defs, "flat", [[0, 0, 0], [0.1, 0, 0], [0, 0.105, 0]], THR)
    assert [b.name for b in defs_file.remove(defs, "wand")] == ["cube"]
    with pytest.raises(KeyError, match="no rigid body 'nope'; defined: wand, cube"):
        defs_file.remove(defs, "nope")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("version = 2", "version: this reader reads version 1"),
        ('[bodies.w]\nmarkers = "x"', r"bodies\.w\.markers: expected a list"),
        ("[bodies.w]\nsize = 1", r"bodies\.w\.markers: missing"),
        ("[bodies.w]\nmarkers = [[0, 0, 0], [0.1, 0, 0]]", "3..16 markers"),
        ("[bodies.w]\nmarkers = [[0,0,0],[0.1,0,0],[0,0.105,0]]", "ambiguous distances"),
        ("bodies = [", "not a TOML file"),
    ],
)
def test_a_malformed_file_is_refused_naming_the_field(tmp_path, text, match):
    path = tmp_path / "rigid.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        defs_file.load_definitions(path, THR)
