"""Export of trained error models to ONNX files that the loader accepts.

LightGBM goes through onnxmltools, the scikit-learn GLM pipelines through skl2onnx; those (and
lightgbm / sklearn) are imported only here and only when exporting, so serving needs just onnx
and onnxruntime. Every export writes the metadata and the golden probe of the file contract
(:mod:`.contract`), checks ONNX against the native model and runs the loader's checks before it
returns.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from fusionkit.atomic import write_atomic
from fusionkit.errormodel import contract as c
from fusionkit.errormodel.contract import (
    INPUT_NAME,
    SCHEMA_VERSION,
    TOLERANCE,
    UNITS,
    ExportError,
    ModelMeta,
    ModelRefused,
    _as_features,
    _close,
    _feature_list,
    _features,
    _json,
    _session,
)
from fusionkit.errormodel.loader import load_error_model
from fusionkit.skeleton import JOINT_NAMES

__all__ = ["export_boosting", "export_sklearn", "embed_metadata", "verify_export", "save_model"]


def embed_metadata(
    proto: onnx.ModelProto, *, meta: ModelMeta, probe_x: Any, probe_y: Any
) -> onnx.ModelProto:
    """Write the FusionKit metadata into ``proto`` (in place; replaces existing entries).

    ``probe_x`` ``(k, 10)`` are golden input rows and ``probe_y`` ``(k,)`` what the native model
    predicted for them (cm). Both must be finite. Returns ``proto``.
    """
    features = _features()
    probe_x = _as_features(probe_x, len(features), "probe_x")
    probe_y = np.asarray(probe_y, dtype=np.float64).reshape(-1)
    if probe_x.shape[0] == 0 or probe_y.shape != (probe_x.shape[0],):
        raise ExportError(
            f"golden probe: need k >= 1 rows and k outputs, got {probe_x.shape[0]} rows "
            f"and {probe_y.size} outputs"
        )
    if not (np.isfinite(probe_x).all() and np.isfinite(probe_y).all()):
        raise ExportError("golden probe: rows and outputs must be finite (JSON has no NaN)")
    onnx.helper.set_model_props(
        proto,
        {
            c.K_SCHEMA: SCHEMA_VERSION,
            c.K_FEATURES: _json(list(features), "feature names"),
            c.K_JOINTS: _json(list(JOINT_NAMES), "joint set"),
            c.K_UNITS: UNITS,
            c.K_KIND: meta.kind,
            c.K_NAME: meta.name,
            c.K_VERSION: meta.version,
            c.K_TRAINING: _json(dict(meta.training), "ModelMeta.training"),
            c.K_METRICS: _json(dict(meta.metrics), "ModelMeta.metrics"),
            # float32 -> Python float is exact, so the rows round-trip bit for bit.
            c.K_PROBE_X: _json(probe_x.tolist(), "probe_x"),
            c.K_PROBE_Y: _json(probe_y.tolist(), "probe_y"),
        },
    )
    from fusionkit import __version__

    proto.producer_name, proto.producer_version = "fusionkit", __version__
    proto.doc_string = f"FusionKit joint error model {meta.name} ({meta.kind}) {meta.version}: cm"
    return proto


def verify_export(
    model_proto: onnx.ModelProto, native_predict: Callable[[np.ndarray], Any], X: Any
) -> float:
    """Max abs difference (cm) between the ONNX model and ``native_predict`` on rows ``X``.

    Use held-out rows. Raises :class:`ExportError` when any row differs by more than
    :data:`TOLERANCE` (absolute, or relative above 1 cm) or only one side is non-finite.
    """
    sess = _session(model_proto.SerializeToString())
    x = sess.get_inputs()[0]
    width = x.shape[1] if len(x.shape) == 2 and isinstance(x.shape[1], int) else len(_features())
    X = _as_features(X, width, "verify_export X")
    got = np.asarray(sess.run(None, {x.name: X})[0], np.float64).reshape(-1)
    want = np.asarray(native_predict(X), dtype=np.float64).reshape(-1)
    if got.shape != want.shape:
        raise ExportError(
            f"ONNX gives {got.size} outputs for {X.shape[0]} rows, native {want.size}"
        )
    ok = _close(got, want)
    diff = np.where(np.isnan(got) & np.isnan(want), 0.0, np.abs(got - want))
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise ExportError(
            f"ONNX differs from the native model on {int((~ok).sum())} of {ok.size} rows "
            f"(tolerance {TOLERANCE:g}); e.g. row {i}: onnx {got[i]:.6g}, native {want[i]:.6g}"
        )
    return float(np.nanmax(diff)) if diff.size else 0.0


def _finish_export(
    proto: onnx.ModelProto,
    meta: ModelMeta,
    probe_x: Any,
    native_predict: Callable[[np.ndarray], Any],
) -> onnx.ModelProto:
    probe_x = _as_features(probe_x, len(_features()), "probe_x")
    probe_y = np.asarray(native_predict(probe_x), dtype=np.float64).reshape(-1)
    embed_metadata(proto, meta=meta, probe_x=probe_x, probe_y=probe_y)
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ExportError(f"the converter produced an invalid ONNX model: {e}") from e
    verify_export(proto, native_predict, probe_x)
    # Fail here, not in the service: run exactly the checks the loader will run.
    try:
        load_error_model(proto.SerializeToString(), source=f"export of {meta.name}")
    except ModelRefused as e:
        raise ExportError(f"the exported model would be refused when loaded: {e.reason}") from e
    return proto


def _lightgbm_params(model_text: str) -> dict[str, str]:
    """The ``[key: value]`` lines of a LightGBM model file's ``parameters:`` section."""
    start = model_text.find("\nparameters:\n")
    if start < 0:
        return {}
    end = model_text.find("end of parameters", start)
    params = {}
    for line in model_text[start:end].splitlines():
        if line.startswith("[") and line.endswith("]") and ": " in line:
            key, value = line[1:-1].split(": ", 1)
            params[key] = value
    return params


def _check_booster(booster: Any, n_features: int) -> None:
    """Refuse what onnxmltools 1.16 converts wrongly or what the file contract cannot hold."""
    import lightgbm as lgb

    if not isinstance(booster, lgb.Booster):
        raise ExportError(
            f"export_boosting needs a fitted LGBMRegressor or a lightgbm.Booster, "
            f"got {type(booster).__name__}"
        )
    text = booster.model_to_string()
    params = _lightgbm_params(text)
    if params.get("linear_tree") in ("1", "true") or "is_linear=1" in text:
        # microsoft/onnxruntime#25623: converted silently and wrongly (up to 1.7 cm measured).
        raise ExportError(
            "LightGBM linear_tree=True cannot be exported to ONNX (the converter drops the "
            "leaf regressions without a warning); retrain with linear_tree=False"
        )
    if params.get("boosting") == "rf" or "\naverage_output\n" in text:
        raise ExportError(
            "LightGBM boosting='rf' cannot be exported (onnxmltools rescales random-forest "
            "output by a hard-coded 100); retrain with boosting='gbdt'"
        )
    if params.get("zero_as_missing") in ("1", "true") or _has_zero_missing_splits(text):
        raise ExportError(
            "LightGBM zero_as_missing=True cannot be exported (ONNX trees cannot treat 0 as "
            "missing); retrain with zero_as_missing=False"
        )
    if booster.num_model_per_iteration() != 1:
        raise ExportError("export_boosting needs a single-output regressor")
    if booster.num_feature() != n_features:
        raise ExportError(
            f"the booster has {booster.num_feature()} features, the error model needs "
            f"{n_features} ({_feature_list(_features())})"
        )
    names = list(booster.feature_name())
    if names != [f"Column_{i}" for i in range(n_features)] and names != list(_features()):
        raise ExportError(
            f"the booster's features {names} are not in the order {list(_features())}"
        )


def _has_zero_missing_splits(model_text: str) -> bool:
    # decision_type bits 2-3 hold LightGBM's missing type; 1 means "Zero".
    prefix = "decision_type="
    return any(
        (int(v) >> 2) & 3 == 1
        for line in model_text.splitlines()
        if line.startswith(prefix)
        for v in line[len(prefix) :].split()
    )


def export_boosting(model: Any, *, meta: ModelMeta, probe_x: Any) -> onnx.ModelProto:
    """A LightGBM regressor (``LGBMRegressor`` or ``Booster``) as a validated ONNX model.

    ``probe_x`` ``(k, 10)``: golden rows (25-150 held-out rows); their expected outputs come from
    the booster itself. The joint may be a categorical feature (exact integer ids). Log-link
    objectives (gamma, poisson, tweedie) export with their ``Exp``. Raises :class:`ExportError`
    for linear_tree, rf and zero_as_missing boosters, and when ONNX does not reproduce the
    booster on the probe.
    """
    from onnxmltools import convert_lightgbm
    from onnxmltools.convert.common.data_types import FloatTensorType

    booster = getattr(model, "booster_", model)  # an unfitted LGBMRegressor has no booster_
    n = len(_features())
    _check_booster(booster, n)
    proto = convert_lightgbm(
        booster,
        initial_types=[(INPUT_NAME, FloatTensorType([None, n]))],
        target_opset=15,  # the converter's maximum; the file declares only what it uses
        zipmap=False,
    )
    return _finish_export(proto, meta, probe_x, booster.predict)


def export_sklearn(pipeline: Any, *, meta: ModelMeta, probe_x: Any) -> onnx.ModelProto:
    """A fitted sklearn regressor / Pipeline over the ``(N, 10)`` features as a validated model.

    Meant for the linear, state_linear and gamma GLMs, e.g.
    ``ColumnTransformer([OneHotEncoder(joint, state; handle_unknown="ignore"),
    SimpleImputer -> StandardScaler (the rest)]) -> GammaRegressor``. The model must give a
    finite error for NaN features (edge checks), so impute numeric columns inside the pipeline.
    """
    from skl2onnx import to_onnx
    from skl2onnx.common.data_types import FloatTensorType

    n = len(_features())
    n_in = getattr(pipeline, "n_features_in_", None)
    if n_in is None:
        raise ExportError("export_sklearn needs a fitted estimator (no n_features_in_)")
    if n_in != n:
        raise ExportError(f"the pipeline was fitted on {n_in} features, the error model needs {n}")
    try:
        proto = to_onnx(
            pipeline, initial_types=[(INPUT_NAME, FloatTensorType([None, n]))], target_opset=18
        )
    except Exception as e:  # skl2onnx raises bare RuntimeError/NameError for unknown parts
        raise ExportError(
            f"skl2onnx cannot convert {type(pipeline).__name__}: {e} "
            "(LightGBM goes through export_boosting)"
        ) from e
    return _finish_export(proto, meta, probe_x, pipeline.predict)


def save_model(proto: onnx.ModelProto, path: str | os.PathLike) -> Path:
    """Write ``proto`` to ``path`` atomically (temporary file in the same folder, then rename),
    so a watcher never sees half a model. Returns the path."""
    return write_atomic(path, proto.SerializeToString())
