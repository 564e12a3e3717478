"""The ONNX error model: export equals native, metadata round-trips, bad files are refused.

Models are tiny and trained here on synthetic features (gamma-distributed errors whose mean
depends on joint, state, distance, jitter, ...), so the test needs no study data.
"""

import asyncio
import hashlib

import lightgbm as lgb
import numpy as np
import onnx
import orjson
import pytest
from onnx import TensorProto, helper
from sklearn.compose import ColumnTransformer
from sklearn.impute import SimpleImputer
from sklearn.linear_model import GammaRegressor, LinearRegression
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import OneHotEncoder, StandardScaler

from fusionkit.errormodel import (
    ErrorModel,
    ExportError,
    ModelMeta,
    ModelRefused,
    export_boosting,
    export_sklearn,
    load_error_model,
    load_error_model_file,
    onnx_model,
    save_model,
    verify_export,
)
from fusionkit.skeleton import JOINT_NAMES
from tests.modelutil import FEATURES, N_FEATURES
from tests.modelutil import handmade as _handmade
from tests.modelutil import lgbm as _lgbm
from tests.modelutil import meta as _meta
from tests.modelutil import synthetic as _synthetic


@pytest.fixture(scope="module")
def data():
    X, y = _synthetic(4000, seed=1)
    X_test, y_test = _synthetic(1000, seed=2)
    return X, y, X_test


@pytest.fixture(scope="module")
def booster(data):
    X, y, _ = data
    return _lgbm(X, y, objective="gamma")


@pytest.fixture(scope="module")
def boosting_bytes(booster, data):
    _, _, X_test = data
    proto = export_boosting(booster, meta=_meta(), probe_x=X_test[:25])
    return proto.SerializeToString()


def _column_features(imputer: bool = True) -> ColumnTransformer:
    numeric = [SimpleImputer(strategy="median")] if imputer else []
    return ColumnTransformer(
        [
            (
                "joint_state",
                OneHotEncoder(
                    categories=[list(range(25)), [0, 1, 2]],
                    handle_unknown="ignore",
                    sparse_output=False,
                ),
                [0, 1],
            ),
            ("heuristics", make_pipeline(*numeric, StandardScaler()), list(range(2, N_FEATURES))),
        ]
    )


def _pipelines() -> dict[str, Pipeline]:
    state_only = ColumnTransformer(
        [("state", OneHotEncoder(categories=[[0, 1, 2]], handle_unknown="ignore"), [1])]
    )
    return {
        "gamma": Pipeline([("features", _column_features()), ("glm", GammaRegressor(alpha=1e-4))]),
        "linear": Pipeline([("features", _column_features()), ("lm", LinearRegression())]),
        "state_linear": Pipeline([("features", state_only), ("lm", LinearRegression())]),
    }


def _with_props(data: bytes, changes: dict[str, str | None]) -> bytes:
    """``data`` with metadata entries replaced (None removes the key)."""
    proto = onnx.load_from_string(data)
    props = {p.key: p.value for p in proto.metadata_props}
    for key, value in changes.items():
        if value is None:
            del props[key]
        else:
            props[key] = value
    helper.set_model_props(proto, props)
    return proto.SerializeToString()


def _refusal(data: bytes) -> str:
    with pytest.raises(ModelRefused) as info:
        load_error_model(data, source="test.onnx")
    assert info.value.source == "test.onnx"
    return str(info.value)


# --------------------------------------------------------------------------------------------
# Export equals native


def test_boosting_export_matches_lightgbm_on_held_out_rows(booster, boosting_bytes, data):
    _, _, X_test = data
    assert "cat_threshold=" in booster.booster_.model_to_string()  # a categorical joint split
    proto = onnx.load_from_string(boosting_bytes)
    assert "Exp" in {n.op_type for n in proto.graph.node}  # the gamma log link is in the graph
    assert (
        verify_export(proto, booster.predict, X_test) < 1e-4 * np.abs(booster.predict(X_test)).max()
    )
    model = load_error_model(boosting_bytes, source="mem")
    np.testing.assert_allclose(model.predict(X_test), booster.predict(X_test), rtol=1e-4)


def test_raw_booster_exports_like_the_regressor(booster, data):
    _, _, X_test = data
    raw = lgb.Booster(model_str=booster.booster_.model_to_string())
    proto = export_boosting(raw, meta=_meta(), probe_x=X_test[:25])
    assert verify_export(proto, raw.predict, X_test[25:]) < 1e-3


@pytest.mark.parametrize("kind", ["gamma", "linear", "state_linear"])
def test_glm_pipeline_export_matches_sklearn_on_held_out_rows(kind, data):
    X, y, X_test = data
    pipe = _pipelines()[kind].fit(X, y)
    proto = export_sklearn(pipe, meta=_meta(kind), probe_x=X_test[:25])
    assert verify_export(proto, pipe.predict, X_test[25:]) <= 1e-4 * max(
        1.0, np.abs(pipe.predict(X_test)).max()
    )
    model = load_error_model(proto.SerializeToString(), source="mem")
    assert model.info.kind == kind
    np.testing.assert_allclose(
        model.predict(X_test), np.maximum(pipe.predict(X_test), 0), rtol=1e-4, atol=1e-4
    )


def test_verify_export_raises_when_onnx_and_native_differ(booster, boosting_bytes, data):
    _, _, X_test = data
    proto = onnx.load_from_string(boosting_bytes)
    with pytest.raises(ExportError, match="differs from the native model on 1000 of 1000 rows"):
        verify_export(proto, lambda X: booster.predict(X) * 1.001, X_test)


# --------------------------------------------------------------------------------------------
# Metadata and runtime


def test_metadata_round_trips(boosting_bytes):
    model = load_error_model(boosting_bytes, source="models/boost.onnx")
    info = model.info
    assert (info.name, info.kind, info.version) == ("test-boosting", "boosting", "0.0.1")
    assert info.metrics == {"offset_cm": 1.25, "per_joint": {"3": 1.5}}
    assert info.training == {"rows": 4000, "synthetic": True}
    assert info.feature_names == FEATURES and info.n_features == len(FEATURES)
    assert info.sha256 == hashlib.sha256(boosting_bytes).hexdigest()
    assert info.source == "models/boost.onnx"
    props = {p.key: p.value for p in onnx.load_from_string(boosting_bytes).metadata_props}
    assert set(props) == set(onnx_model.REQUIRED_KEYS)
    assert props["fusionkit.schema"] == "1" and props["fusionkit.units"] == "cm"
    assert orjson.loads(props["fusionkit.joint_set"]) == list(JOINT_NAMES)


def test_feature_order_is_the_heuristics_module_s():
    from fusionkit import heuristics

    assert tuple(heuristics.FEATURES) == onnx_model._features() == FEATURES


def test_predict_shapes_dtypes_and_width(boosting_bytes, data):
    _, _, X_test = data
    model = load_error_model(boosting_bytes, source="mem")
    y = model.predict(X_test[:150])
    assert y.shape == (150,) and y.dtype == np.float32 and (y > 0).all()
    # Other dtypes and layouts give the same answer (they are converted).
    np.testing.assert_array_equal(model.predict(np.asfortranarray(X_test[:150], np.float64)), y)
    assert model.predict(X_test[:0]).shape == (0,)
    with pytest.raises(ValueError, match=r"expected shape \(N, 10\).*joint, state.*got \(10, 8\)"):
        model.predict(X_test[:10, :8])
    with pytest.raises(ValueError, match=rf"got \({N_FEATURES},\)"):
        model.predict(X_test[0])


def test_predict_clips_negative_errors_at_zero():
    model = load_error_model(_handmade(-0.01), source="mem")
    X = _synthetic(50, seed=4)[0]
    assert (X.sum(axis=1) > 0).all()  # so the raw output is negative everywhere
    np.testing.assert_array_equal(model.predict(X), np.zeros(50, np.float32))


def test_validation_runs_in_a_worker_thread(boosting_bytes, data):
    _, _, X_test = data

    async def swap() -> ErrorModel:
        return await asyncio.to_thread(load_error_model, boosting_bytes, source="thread")

    model = asyncio.run(swap())
    assert model.predict(X_test[:25]).shape == (25,)


def test_save_model_writes_atomically_and_loads_back(boosting_bytes, tmp_path):
    path = tmp_path / "boost.onnx"
    path.write_bytes(b"old model")
    save_model(onnx.load_from_string(boosting_bytes), path)
    assert path.read_bytes() == boosting_bytes
    assert [p.name for p in tmp_path.iterdir()] == ["boost.onnx"]  # no temporary left behind
    assert load_error_model_file(path).info.source == str(path)


def test_missing_file_is_refused_with_its_path(tmp_path):
    with pytest.raises(ModelRefused, match=r"model file .*nothing\.onnx does not exist"):
        load_error_model_file(tmp_path / "nothing.onnx")


# --------------------------------------------------------------------------------------------
# Refusals


def test_random_bytes_are_not_an_onnx_model():
    data = np.random.default_rng(0).bytes(4096)
    assert "not an ONNX model" in _refusal(data)
    assert "not an ONNX model: the file is empty" in _refusal(b"")


def test_a_truncated_file_is_refused(boosting_bytes):
    assert "not an ONNX model" in _refusal(boosting_bytes[: len(boosting_bytes) // 2])


def test_a_model_with_8_input_features_is_refused():
    message = _refusal(_handmade(0.1, width=8))
    assert f"input width 8, expected {N_FEATURES} features (joint, state, distance_m" in message


def test_a_model_that_outputs_nan_is_refused():
    # NaN weights: valid file, metadata and signature; only the numbers are wrong.
    assert "outputs NaN" in _refusal(_handmade(float("nan"), probe_y=np.zeros(25)))


def test_the_handmade_model_itself_is_accepted():
    # The control for the two tests above: a finite weight passes every check.
    assert load_error_model(_handmade(0.1), source="mem").info.name == "handmade"


def test_a_fixed_batch_or_double_input_is_refused():
    assert "batch dimension must be dynamic" in _refusal(_handmade(0.1, batch=25))
    assert "tensor(double), expected tensor(float)" in _refusal(
        _handmade(0.1, elem=TensorProto.DOUBLE)
    )


@pytest.mark.parametrize(
    "key", ["fusionkit.feature_names", "fusionkit.probe_y", "fusionkit.model_kind"]
)
def test_missing_metadata_is_refused(boosting_bytes, key):
    assert f"metadata {key} missing" in _refusal(_with_props(boosting_bytes, {key: None}))


def test_a_file_without_fusionkit_metadata_is_not_an_error_model(boosting_bytes):
    proto = onnx.load_from_string(boosting_bytes)
    del proto.metadata_props[:]
    assert "fusionkit.schema missing: this is not a FusionKit error model" in _refusal(
        proto.SerializeToString()
    )


def test_a_wrong_feature_order_is_refused(boosting_bytes):
    swapped = list(FEATURES)
    swapped[2], swapped[3] = swapped[3], swapped[2]
    message = _refusal(
        _with_props(boosting_bytes, {"fusionkit.feature_names": orjson.dumps(swapped).decode()})
    )
    assert "another order (column 2 is 'fov_x', expected 'distance_m')" in message


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"fusionkit.units": "mm"}, "fusionkit.units is 'mm', expected 'cm'"),
        ({"fusionkit.joint_set": '["Head"]'}, "fusionkit.joint_set is ['Head']"),
        ({"fusionkit.schema": "2"}, "reads schema '1'"),
        ({"fusionkit.model_kind": "forest"}, "fusionkit.model_kind is 'forest'"),
        ({"fusionkit.metrics": "{oops"}, "fusionkit.metrics is not valid JSON"),
        ({"fusionkit.probe_x": "[[1, 2]]"}, "probe_x has shape (1, 2)"),
    ],
)
def test_bad_metadata_values_are_refused(boosting_bytes, changes, expected):
    assert expected in _refusal(_with_props(boosting_bytes, changes))


def test_a_golden_probe_that_does_not_match_is_refused(boosting_bytes):
    props = {p.key: p.value for p in onnx.load_from_string(boosting_bytes).metadata_props}
    probe_y = np.array(orjson.loads(props["fusionkit.probe_y"]))
    probe_y[7] += 0.01
    message = _refusal(
        _with_props(
            boosting_bytes,
            {"fusionkit.probe_y": orjson.dumps(probe_y.tolist()).decode()},
        )
    )
    assert "does not reproduce its golden probe: 1 of 25 rows differ" in message
    assert "row 7" in message


@pytest.mark.parametrize(
    ("params", "expected"),
    [
        ({"linear_tree": True}, "linear_tree=True cannot be exported"),
        ({"boosting_type": "rf", "bagging_freq": 1, "bagging_fraction": 0.5}, "boosting='rf'"),
        ({"zero_as_missing": True}, "zero_as_missing=True cannot be exported"),
    ],
)
def test_unexportable_boosters_are_refused_at_export(data, params, expected):
    X, y, X_test = data
    model = _lgbm(X, y, n_estimators=5, objective="gamma", **params)
    with pytest.raises(ExportError, match=expected):
        export_boosting(model, meta=_meta(), probe_x=X_test[:25])


def test_a_booster_with_named_features_in_another_order_is_refused(data):
    X, y, X_test = data
    names = list(FEATURES[::-1])
    model = lgb.LGBMRegressor(n_estimators=5, verbose=-1, n_jobs=1).fit(X, y, feature_name=names)
    with pytest.raises(ExportError, match="not in the order"):
        export_boosting(model, meta=_meta(), probe_x=X_test[:25])


def test_a_glm_that_outputs_nan_for_nan_features_is_refused_at_export(data):
    X, y, X_test = data
    pipe = Pipeline([("f", _column_features(imputer=False)), ("glm", GammaRegressor())]).fit(X, y)
    with pytest.raises(ExportError, match=r"distance_m NaN -> nan.*SimpleImputer"):
        export_sklearn(pipe, meta=_meta("gamma"), probe_x=X_test[:25])


def test_model_meta_checks_its_fields():
    with pytest.raises(ValueError, match="kind 'forest' is not one of"):
        ModelMeta(name="m", kind="forest", version="1")
    with pytest.raises(ValueError, match="version must be a non-empty string"):
        ModelMeta(name="m", kind="gamma", version="")
