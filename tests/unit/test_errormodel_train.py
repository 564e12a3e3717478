"""The error study and the error models (paper: "Error Prediction").

A tiny study (2 participants x 2 motions x 4 s on the 4-sensor layout) is simulated once per
module; the labels are checked against an independent re-simulation, the folds against the
participants, and the models against what each of them can and cannot know.
"""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from fusionkit.errormodel.dataset import (
    StudyConfig,
    _session_seeds,
    build_study,
    study_layout,
)
from fusionkit.errormodel.train import (
    FEATURE_NAMES,
    HEURISTICS,
    MODEL_KINDS,
    BoostingParams,
    PerJointBoosting,
    TrainConfig,
    _permute_within_joint,
    cross_validate,
    fit_final_models,
    fit_model,
    offsets,
    participant_folds,
    run_training,
    train,
)
from fusionkit.evaluation.errormodel_report import PNG_NAMES, format_report, write_outputs
from fusionkit.heuristics import FEATURES
from fusionkit.sim.body import DEFAULT_BUILDS
from fusionkit.sim.rig import PersonSpec, RigSimulator, RigSpec
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, TrackingState

TINY = StudyConfig(
    participants=DEFAULT_BUILDS[:2], motions=("natural", "frontal"), seconds_per_motion=4.0
)
FEW_TREES = BoostingParams(n_estimators=40, min_child_samples=20)
TINY_TRAIN = TrainConfig(study=TINY, boosting=FEW_TREES, influence_rows_per_fold=5000)


@pytest.fixture(scope="module")
def study():
    return build_study(TINY)


def _session(cfg: StudyConfig, pi: int, mi: int) -> RigSimulator:
    """An independent simulator of session (participant pi, motion mi) of the study."""
    person = PersonSpec(0, cfg.participants[pi], cfg.motions[mi])
    return RigSimulator(RigSpec(study_layout(cfg), (person,), seed=_session_seeds(cfg)[pi][mi]))


# --- the dataset ---------------------------------------------------------------------------------


def test_feature_order_is_the_heuristics_modules():
    assert FEATURE_NAMES == FEATURES
    assert FEATURES[1:] == HEURISTICS


def test_labels_are_the_true_camera_space_errors(study):
    """First kept frame of sensor 0 in session (0, 0): the study's labels equal the distance
    between the reported joints and the truth mapped into the camera by hand (R^T (p - t))."""
    sensor = study_layout(TINY)[0]
    chunk = _session(TINY, 0, 0).step(min(TINY.chunk_s, TINY.seconds_per_motion))
    sc = chunk.sensors[sensor.sensor_id]
    kept = [
        k
        for k in range(len(sc.seq))
        if sc.output.tracked[k, 0] and sc.seq[k] % TINY.frame_stride == 0
    ]
    assert kept, "the sensor facing the user should track them within the first chunk"
    k = kept[0]
    R, t = sensor.cam2world.rotation, sensor.cam2world.translation
    truth_cam = (sc.truth_world[k, 0] - t) @ R  # row vectors: R^T (p - t)
    expected = np.linalg.norm(sc.output.positions[k, 0] - truth_cam, axis=1) * 100
    rows = (study.participant == 0) & (study.motion == 0) & (study.sensor == 0)
    np.testing.assert_allclose(study.y[rows][:JOINT_COUNT], expected, rtol=1e-9)
    np.testing.assert_array_equal(study.joint[rows][:JOINT_COUNT], np.arange(JOINT_COUNT))
    np.testing.assert_array_equal(
        study.X[rows][:JOINT_COUNT, 1], sc.output.states[k, 0].astype(np.float32)
    )
    assert 0.1 < expected.mean() < 100  # centimetres, not metres


def test_rows_come_only_from_tracked_bodies_at_kept_frames(study):
    expected_rows = expected_body_frames = 0
    for pi in range(len(TINY.participants)):
        for mi in range(len(TINY.motions)):
            sim = _session(TINY, pi, mi)
            t = 0.0
            while t < TINY.seconds_per_motion - 1e-9:
                chunk = sim.step(min(TINY.chunk_s, TINY.seconds_per_motion - t))
                t += TINY.chunk_s
                for sc in chunk.sensors.values():
                    tracked = sc.output.tracked[:, 0]
                    expected_body_frames += int(tracked.sum())
                    keep = tracked & (sc.seq % TINY.frame_stride == 0)
                    expected_rows += int(keep.sum()) * JOINT_COUNT
    assert study.rows == expected_rows > 0
    assert study.body_frames == expected_body_frames
    assert study.frames >= study.body_frames  # one person: at most one body per frame
    assert study.X.dtype == np.float32 and study.X.shape == (study.rows, len(FEATURES))
    assert np.isfinite(study.X).all() and np.isfinite(study.y).all() and (study.y > 0).all()
    # A tracked body's joints are Tracked or Inferred, never NotTracked (as in the paper).
    assert set(np.unique(study.X[:, 1])) <= {1.0, 2.0}
    assert study.summary()["rows_all"] == study.body_frames * JOINT_COUNT


def test_the_study_is_deterministic_for_a_seed(study):
    again = build_study(TINY)
    for name in ("X", "y", "participant", "motion", "sensor", "joint"):
        np.testing.assert_array_equal(getattr(again, name), getattr(study, name))
    other = build_study(StudyConfig(**{**TINY.__dict__, "seed": 1}))
    assert other.rows != study.rows or not np.array_equal(other.y, study.y)


def test_progress_reports_simulated_seconds():
    done = []
    cfg = StudyConfig(
        participants=DEFAULT_BUILDS[:2], motions=("bending",), seconds_per_motion=1.5, chunk_s=1.0
    )
    build_study(cfg, done.append)
    assert done == pytest.approx([1.0, 1.5, 2.5, 3.0])


def test_study_config_names_what_is_wrong():
    with pytest.raises(ValueError, match="participants"):
        StudyConfig(participants=DEFAULT_BUILDS[:1])
    with pytest.raises(ValueError, match="motions"):
        StudyConfig(motions=("moonwalk",))
    with pytest.raises(ValueError, match="frame_stride"):
        StudyConfig(frame_stride=0)


# --- cross-validation and models -----------------------------------------------------------------


def test_folds_leave_one_participant_out(study):
    folds = participant_folds(study.participant)
    assert len(folds) == len(TINY.participants)
    seen = np.zeros(study.rows, int)
    for train_rows, test_rows in folds:
        train_p = set(study.participant[train_rows].tolist())
        test_p = set(study.participant[test_rows].tolist())
        assert len(test_p) == 1 and not train_p & test_p
        assert len(train_rows) + len(test_rows) == study.rows
        seen[test_rows] += 1
    np.testing.assert_array_equal(seen, 1)  # every row predicted out of fold exactly once


def test_state_model_predicts_one_value_per_state(study):
    model = fit_model("state_linear", study.X, study.y)
    rng = np.random.default_rng(3)
    probe = rng.random((300, len(FEATURES))).astype(np.float32) * 5
    probe[:, 0] = rng.integers(0, JOINT_COUNT, 300)
    probe[:, 1] = np.repeat([0.0, 1.0, 2.0], 100)
    pred = model.predict(probe)
    assert len(np.unique(np.round(pred, 9))) == 3
    for s in (1, 2):  # a seen state gets its mean error (the least-squares optimum)
        expected = study.y[study.X[:, 1] == s].mean()
        np.testing.assert_allclose(pred[probe[:, 1] == s], expected, rtol=1e-6)


def test_boosting_beats_the_state_only_model(study):
    folds = participant_folds(study.participant)
    oof_state, _ = cross_validate("state_linear", study, folds, TINY_TRAIN)
    oof_boost, _ = cross_validate("boosting", study, folds, TINY_TRAIN)
    assert np.isfinite(oof_boost).all() and (oof_boost > 0).all()
    assert offsets(oof_boost, study)["offset_cm"] < offsets(oof_state, study)["offset_cm"]


def test_boosting_treats_the_joint_as_categorical(study):
    model = fit_model("boosting", study.X, study.y, TINY_TRAIN)
    trees = orjson.dumps(model.booster_.dump_model()["tree_info"]).decode()
    assert '"decision_type":"=="' in trees


def test_per_joint_boosting_routes_rows_by_joint(study):
    model = PerJointBoosting(FEW_TREES).fit(study.X, np.maximum(study.y, 0.1))
    assert sorted(model.models_) == list(range(JOINT_COUNT))
    rows = np.flatnonzero(study.joint == 7)[:20]
    np.testing.assert_allclose(
        model.predict(study.X[rows]), model.models_[7].predict(study.X[rows])
    )
    bad = study.X[:1].copy()
    bad[0, 0] = 30
    with pytest.raises(ValueError, match="joint ids"):
        model.predict(bad)


def test_permutation_stays_within_each_joint():
    rng = np.random.default_rng(0)
    joint = rng.integers(0, 4, 200)
    X = np.c_[joint, rng.random((200, 3))].astype(np.float32)
    Xp = _permute_within_joint(X, 2, joint, rng)
    np.testing.assert_array_equal(Xp[:, [0, 1, 3]], X[:, [0, 1, 3]])
    for j in range(4):
        np.testing.assert_array_equal(np.sort(Xp[joint == j, 2]), np.sort(X[joint == j, 2]))
    assert not np.array_equal(Xp[:, 2], X[:, 2])


def test_final_models_predict_the_raw_feature_matrix(study):
    models = fit_final_models(study, TINY_TRAIN)
    assert set(models) == set(MODEL_KINDS)
    for kind, model in models.items():
        pred = model.predict(study.X[:50])
        assert pred.shape == (50,) and np.isfinite(pred).all(), kind
    assert (models["gamma"].predict(study.X) > 0).all()  # the log link never goes negative


# --- the report ----------------------------------------------------------------------------------


def test_final_models_export_to_onnx_and_run_the_same(study):
    """The pipelines are what the ONNX helper converts (the runtime clamps to >= 0)."""
    from fusionkit.errormodel import ModelMeta, export_boosting, export_sklearn, load_error_model

    models = fit_final_models(study, TINY_TRAIN)
    probe, X = study.X[:50], study.X[:2000]
    for kind, model in models.items():
        meta = ModelMeta(name=f"test-{kind}", kind=kind, version="0")
        export = export_boosting if kind == "boosting" else export_sklearn
        proto = export(model, meta=meta, probe_x=probe)
        served = load_error_model(proto.SerializeToString(), source=kind).predict(X)
        expected = np.maximum(model.predict(X), 0.0)
        np.testing.assert_allclose(served, expected, rtol=1e-4, atol=1e-3, err_msg=kind)


def test_training_report_has_the_required_figures(tmp_path):
    report = run_training(TINY_TRAIN, progress=False)
    orjson.dumps(report)  # JSON-ready
    assert report["mean_error_cm"] > 0
    for kind in MODEL_KINDS:
        m = report["models"][kind]
        assert m["offset_cm"] > 0
        assert list(m["per_joint_offset_cm"]) == list(JOINT_NAMES)
        assert set(m["per_state_offset_cm"]) <= {s.name for s in TrackingState}
        assert 0.0 <= m["negative_fraction"] <= 1.0
    assert report["models"]["gamma"]["negative_fraction"] == 0.0
    assert report["paper"]["offset_cm"] == {
        "state_linear": 8.5,
        "linear": 6.4,
        "gamma": 4.4,
        "boosting": 3.2,
    }
    assert report["paper"]["mean_error_cm"] == 12.0
    assert isinstance(report["ranking_as_in_paper"], bool)
    assert report["ranking_as_in_paper"] or report["ranking_explanation"]
    assert set(report["boosting_choice"]) >= {
        "chosen",
        "categorical_offset_cm",
        "per_joint_offset_cm",
        "reason",
    }
    assert report["dataset"]["rows"] > 0 and report["dataset"]["frames"] > 0
    assert report["dataset"]["participants"] == [b.name for b in TINY.participants]
    assert {"simulate", "cv_boosting", "influence", "final_fit", "total"} <= set(report["seconds"])
    assert report["seed"] == TINY_TRAIN.seed
    # Influences: shares of the explained error; they sum to it per joint.
    for jn in JOINT_NAMES:
        share, infl = report["influence_share"][jn], report["influence"][jn]
        assert list(share) == list(HEURISTICS)
        if sum(share.values()) > 0:
            assert sum(share.values()) == pytest.approx(1.0)
            assert sum(infl.values()) == pytest.approx(report["explained"][jn])
        assert 0.0 <= report["explained"][jn] <= 1.0

    written = write_outputs(report, tmp_path / "train.json", tmp_path / "png")
    assert orjson.loads((tmp_path / "train.json").read_bytes())["seed"] == TINY_TRAIN.seed
    for name in PNG_NAMES.values():
        assert (tmp_path / "png" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = format_report(report)
    assert "| Wrist l/r |" in md and "| offset `boosting` (cm) |" in md
    assert len(written) == 4


def test_train_keeps_the_chosen_boosting_variant(study):
    cfg = TrainConfig(study=TINY, boosting=FEW_TREES, compare_per_joint=False)
    result = train(cfg, study=study)
    assert result.report["boosting_choice"]["chosen"] == "categorical"
    assert not isinstance(result.models["boosting"], PerJointBoosting)
    assert result.study is study
