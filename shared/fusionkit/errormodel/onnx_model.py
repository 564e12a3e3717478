"""The joint error model as an ONNX file: export, validation before use, and prediction.

The paper ("Heuristics: Error Influencing Factors", "Linear Regression Models", "Non-Linear
Boosting Model") predicts the tracking error of each joint from heuristic features; the fusion
then trusts a joint the less, the larger its predicted error. Models are trained in Python
(lightgbm, scikit-learn) and served from ONNX files with onnxruntime, so a service needs neither
library and a model can be swapped while the mesh runs.

File contract (schema 1):

* one input ``features``, float32 ``[N, 10]`` with a dynamic batch ``N``: one row per joint per
  body, columns in the order of ``fusionkit.heuristics.FEATURES``;
* one output, float32 ``[N, 1]``: the predicted joint error in cm;
* metadata (``ModelProto.metadata_props``, JSON where structured): ``fusionkit.schema`` "1",
  ``fusionkit.feature_names``, ``fusionkit.joint_set`` (the 25 Kinect v2 joint names),
  ``fusionkit.units`` "cm", ``fusionkit.model_kind``, ``fusionkit.model_name``,
  ``fusionkit.model_version``, ``fusionkit.training``, ``fusionkit.metrics``, and the golden probe
  ``fusionkit.probe_x`` / ``fusionkit.probe_y`` (rows and what the *native* model predicted for
  them; it catches a wrong feature order, a missing link function or an altered file).

:func:`load_error_model` checks all of this, in the order of the ONNX notes (§2), on a session of
its own, and raises :class:`ModelRefused` saying what is wrong. It never touches a live model, so
a service may run it in a worker thread (``asyncio.to_thread``) and then swap a reference.

Export uses onnxmltools for LightGBM and skl2onnx for the GLM pipelines; those (and lightgbm /
sklearn) are imported only when exporting, so serving needs just onnx and onnxruntime.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import orjson

from fusionkit.atomic import write_atomic
from fusionkit.heuristics import FEATURES
from fusionkit.skeleton import JOINT_NAMES

__all__ = [
    "SCHEMA_VERSION",
    "MODEL_KINDS",
    "TOLERANCE",
    "ModelMeta",
    "ModelInfo",
    "ModelRefused",
    "ExportError",
    "ErrorModel",
    "export_boosting",
    "export_sklearn",
    "embed_metadata",
    "verify_export",
    "save_model",
    "check_onnx",
    "load_error_model",
    "load_error_model_file",
]

SCHEMA_VERSION = "1"
MODEL_KINDS = ("boosting", "gamma", "linear", "state_linear")
UNITS = "cm"
INPUT_NAME = "features"
#: ONNX vs native, and the golden probe: |a - b| <= TOLERANCE * max(1, |b|) (absolute below
#: 1 cm, relative above). float32 tree sums stay near 1e-6 relative (notes §1a).
TOLERANCE = 1e-4

_P = "fusionkit."
K_SCHEMA, K_FEATURES, K_JOINTS, K_UNITS = (
    _P + k for k in ("schema", "feature_names", "joint_set", "units")
)
K_KIND, K_NAME, K_VERSION = (_P + k for k in ("model_kind", "model_name", "model_version"))
K_TRAINING, K_METRICS, K_PROBE_X, K_PROBE_Y = (
    _P + k for k in ("training", "metrics", "probe_x", "probe_y")
)
REQUIRED_KEYS = (
    K_SCHEMA,
    K_FEATURES,
    K_JOINTS,
    K_UNITS,
    K_KIND,
    K_NAME,
    K_VERSION,
    K_TRAINING,
    K_METRICS,
    K_PROBE_X,
    K_PROBE_Y,
)

# Edge rows every model must answer with a finite error: a nominal row (a tracked head 2.5 m
# away), the same with one feature NaN in turn, all zeros, all NaN, and values far outside
# any training data. Features not named here get 0 (nominal) and 1000 (large).
_NOMINAL = {
    "joint": 3.0,
    "state": 2.0,
    "distance_m": 2.5,
    "fov_x": 0.3,
    "fov_y": 0.2,
    "rotation_deg": 20.0,
    "jitter_cm": 0.5,
    "bone_length_dev_cm": 0.5,
    "bone_view_angle_deg": 60.0,
}
_LARGE = {
    "joint": 24.0,
    "state": 2.0,
    "distance_m": 20.0,
    "fov_x": 3.0,
    "fov_y": 3.0,
    "rotation_deg": 180.0,
    "jitter_cm": 500.0,
    "bone_length_dev_cm": 500.0,
    "bone_view_angle_deg": 90.0,
}
_BATCH_SIZES = (1, 25, 150)

# onnxruntime#27089: creating sessions concurrently is not thread-safe, so builds are serialised
# (a build takes ~10-25 ms; predictions on existing sessions are not affected).
_SESSION_BUILD_LOCK = threading.Lock()


def _features() -> tuple[str, ...]:
    """The feature order the library computes: ``fusionkit.heuristics.FEATURES``."""
    return tuple(FEATURES)


def _feature_list(names: tuple[str, ...]) -> str:
    return ", ".join(names[:2]) + ", ..." if len(names) > 2 else ", ".join(names)


class ModelRefused(ValueError):
    """A model failed validation: ``reason`` says what to fix, ``source`` where it came from."""

    def __init__(self, reason: str, *, source: str = ""):
        super().__init__(reason)
        self.reason, self.source = reason, source

    def __str__(self) -> str:
        where = f" {self.source}" if self.source else ""
        return f"error model{where} refused: {self.reason}"


class ExportError(ValueError):
    """A model cannot be exported faithfully (unsupported option, or ONNX differs from native)."""


@dataclass(frozen=True)
class ModelMeta:
    """What is written into the file besides the graph.

    ``kind`` is one of :data:`MODEL_KINDS`; ``version`` is free text (e.g. "2026.05.1");
    ``training`` describes the data and settings, ``metrics`` the cross-validated results
    (e.g. ``{"offset_cm": 4.1, "per_joint_offset_cm": {...}}``); both must be JSON-serialisable.
    """

    name: str
    kind: str
    version: str
    training: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"ModelMeta.kind {self.kind!r} is not one of {MODEL_KINDS}")
        for attr in ("name", "version"):
            if not isinstance(getattr(self, attr), str) or not getattr(self, attr):
                raise ValueError(f"ModelMeta.{attr} must be a non-empty string")
        for attr in ("training", "metrics"):
            if not isinstance(getattr(self, attr), Mapping):
                raise ValueError(f"ModelMeta.{attr} must be a dict")


@dataclass(frozen=True)
class ModelInfo:
    """What a loaded model says about itself. ``sha256`` is of the file's bytes."""

    name: str
    kind: str
    version: str
    sha256: str
    feature_names: tuple[str, ...]
    metrics: dict
    source: str
    n_features: int
    training: dict


# --------------------------------------------------------------------------------------------
# Sessions and small helpers


def _session(data: bytes) -> ort.InferenceSession:
    """A CPU session with the settings measured best on 2 vCPUs (notes §3)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # Spinning threads blow up the p99 on a shared 2-core machine.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    with _SESSION_BUILD_LOCK:
        return ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])


def _as_features(X: Any, n_features: int, what: str = "features") -> np.ndarray:
    """``X`` as a C-contiguous float32 ``(N, n_features)`` array (no copy when it already is)."""
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[1] != n_features:
        names = _feature_list(_features())
        raise ValueError(
            f"{what}: expected shape (N, {n_features}) with columns ({names}), got {X.shape}"
        )
    if X.dtype != np.float32 or not X.flags.c_contiguous:
        X = np.ascontiguousarray(X, dtype=np.float32)
    return X


def _close(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Per row: within TOLERANCE (absolute or relative), both-NaN counting as equal."""
    both_nan = np.isnan(got) & np.isnan(want)
    with np.errstate(invalid="ignore"):
        ok = np.abs(got - want) <= TOLERANCE * np.maximum(1.0, np.abs(want))
    return ok | both_nan


def _json(value: Any, what: str) -> str:
    try:
        return orjson.dumps(
            value, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS
        ).decode()
    except TypeError as e:
        raise ExportError(f"{what} is not JSON-serialisable: {e}") from None


def _edge_rows(features: tuple[str, ...]) -> tuple[np.ndarray, list[str]]:
    n = len(features)
    nominal = np.array([_NOMINAL.get(f, 0.0) for f in features], np.float32)
    large = np.array([_LARGE.get(f, 1000.0) for f in features], np.float32)
    rows = [np.zeros(n, np.float32), large, np.full(n, np.nan, np.float32)]
    labels = [
        "all zeros",
        "large values ("
        + ", ".join(f"{f} {v:g}" for f, v in zip(features, large, strict=True))
        + ")",
        "all features NaN",
    ]
    for i, f in enumerate(features):
        row = nominal.copy()
        row[i] = np.nan
        rows.append(row)
        labels.append(f"{f} NaN")
    return np.ascontiguousarray(rows, dtype=np.float32), labels


# --------------------------------------------------------------------------------------------
# Export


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
            K_SCHEMA: SCHEMA_VERSION,
            K_FEATURES: _json(list(features), "feature names"),
            K_JOINTS: _json(list(JOINT_NAMES), "joint set"),
            K_UNITS: UNITS,
            K_KIND: meta.kind,
            K_NAME: meta.name,
            K_VERSION: meta.version,
            K_TRAINING: _json(dict(meta.training), "ModelMeta.training"),
            K_METRICS: _json(dict(meta.metrics), "ModelMeta.metrics"),
            # float32 -> Python float is exact, so the rows round-trip bit for bit.
            K_PROBE_X: _json(probe_x.tolist(), "probe_x"),
            K_PROBE_Y: _json(probe_y.tolist(), "probe_y"),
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


# --------------------------------------------------------------------------------------------
# Loading and validation


class ErrorModel:
    """A validated error model. ``predict`` is safe to call from several threads at once.

    Build it with :func:`load_error_model`; the session is private to this object.
    """

    __slots__ = ("_session", "_input", "_output", "info")

    def __init__(
        self, session: ort.InferenceSession, input_name: str, output_name: str, info: ModelInfo
    ):
        self._session, self._input, self._output = session, input_name, [output_name]
        self.info = info

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Predicted joint errors, cm, ``(N,)`` float32 ``>= 0`` for features ``(N, 10)``.

        Pass float32 C-contiguous rows to avoid a copy; other dtypes / layouts are converted.
        """
        X = _as_features(X, self.info.n_features)
        if X.shape[0] == 0:
            return np.zeros(0, np.float32)
        y = self._session.run(self._output, {self._input: X})[0].reshape(-1)
        # Linear models can go below zero far from their data; an error cannot.
        return np.maximum(y, np.float32(0.0), out=y)

    def __repr__(self) -> str:
        i = self.info
        return f"ErrorModel({i.name!r}, {i.kind}, version {i.version!r}, sha256 {i.sha256[:12]})"


def load_error_model_file(path: str | os.PathLike) -> ErrorModel:
    """:func:`load_error_model` of a file; a missing or unreadable file is refused too."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelRefused(f"model file {path} does not exist", source=str(path)) from None
    except OSError as e:
        raise ModelRefused(f"cannot read model file {path}: {e.strerror}", source=str(path)) from e
    return load_error_model(data, source=str(path))


def check_onnx(data: bytes) -> str | None:
    """Step 1 of the validation alone: why ``data`` is not a well-formed ONNX model, or None.

    Parsing and the ONNX checker hold the GIL for ~10 ms on a 1 MB model, which would stall
    an event loop by that much even from a worker thread; a service runs this in a child
    process instead and then calls ``load_error_model(..., checked=True)``. Returns text
    rather than raising, so the answer crosses a process boundary as it is.
    """
    try:
        _check_onnx(bytes(data))
    except ModelRefused as e:
        return e.reason
    return None


def _check_onnx(data: bytes) -> None:
    if not data:
        raise ModelRefused("not an ONNX model: the file is empty")
    try:
        proto = onnx.load_from_string(data)
    except Exception as e:  # protobuf DecodeError and friends
        raise ModelRefused(f"not an ONNX model: {e} (the file is corrupt or truncated)") from e
    try:
        onnx.checker.check_model(proto, full_check=True)
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelRefused(f"not an ONNX model: the ONNX checker says {first}") from e


def load_error_model(data: bytes, *, source: str, checked: bool = False) -> ErrorModel:
    """Validate the bytes of an ONNX error model and return it ready to predict.

    ``source`` names where the bytes came from (a path, a key) for messages and ``info``.
    Checks, in order: ONNX parse + checker; onnxruntime session; metadata (schema, feature names
    and order, joint set, units, kind, probe); one float input ``[N, 10]`` with dynamic ``N`` and
    one float output; batches of 1, 25 and 150 rows give ``(n, 1)`` finite outputs; the golden
    probe is reproduced within :data:`TOLERANCE`; edge rows (zeros, huge values, NaN in each
    feature) give finite outputs. Raises :class:`ModelRefused` at the first failure.
    Builds its own session and touches no other state, so it may run in a worker thread.
    ``checked``: :func:`check_onnx` already passed (in another process): skip step 1.
    """
    try:
        return _validate(bytes(data), source, checked)
    except ModelRefused as e:
        raise ModelRefused(e.reason, source=source) from e.__cause__


def _validate(data: bytes, source: str, checked: bool = False) -> ErrorModel:
    features = _features()
    n = len(features)
    # 1. A well-formed ONNX model.
    if not checked:
        _check_onnx(data)
    elif not data:
        raise ModelRefused("not an ONNX model: the file is empty")
    # 2. onnxruntime can run it.
    try:
        session = _session(data)
    except Exception as e:
        raise ModelRefused(f"onnxruntime cannot load the model: {e}") from e
    # 3. Metadata.
    md = dict(session.get_modelmeta().custom_metadata_map)
    meta = _check_metadata(md, features)
    probe_x, probe_y = meta.pop("probe_x"), meta.pop("probe_y")
    # 4. Signature.
    input_name, output_name = _check_signature(session, features)
    # 5. Batches of frame sizes.
    run = _runner(session, input_name, output_name)
    for b in _BATCH_SIZES:
        out = run(probe_x[np.arange(b) % probe_x.shape[0]], f"a batch of {b} rows")
        if out.shape != (b, 1):
            raise ModelRefused(
                f"a batch of {b} rows gives output shape {out.shape}, expected ({b}, 1)"
            )
        _require_finite(out, f"on a batch of {b} rows (taken from the golden probe)")
    # 6. The golden probe.
    out = run(probe_x, "the golden probe").reshape(-1).astype(np.float64)
    _require_finite(out, "on the golden probe")
    ok = _close(out, probe_y)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise ModelRefused(
            f"does not reproduce its golden probe: {int((~ok).sum())} of {ok.size} rows differ "
            f"by more than {TOLERANCE:g} (row {i}: {out[i]:.6g} cm, recorded {probe_y[i]:.6g} cm)"
            "; the file was altered, or the graph does not match the model that was exported"
        )
    # 7. Edge rows.
    edge, labels = _edge_rows(features)
    out = run(edge, "edge rows").reshape(-1)
    bad = ~np.isfinite(out)
    if bad.any():
        which = "; ".join(f"{labels[i]} -> {out[i]}" for i in np.flatnonzero(bad))
        raise ModelRefused(
            f"outputs non-finite errors (NaN / inf) for edge inputs: {which}. Every row must get "
            "a finite error: impute NaN features inside the model (e.g. a SimpleImputer)"
        )
    info = ModelInfo(
        name=meta["name"],
        kind=meta["kind"],
        version=meta["version"],
        sha256=hashlib.sha256(data).hexdigest(),
        feature_names=features,
        metrics=meta["metrics"],
        source=source,
        n_features=n,
        training=meta["training"],
    )
    return ErrorModel(session, input_name, output_name, info)


def _parse_json(md: dict[str, str], key: str, kind: type) -> Any:
    try:
        value = orjson.loads(md[key])
    except orjson.JSONDecodeError as e:
        raise ModelRefused(f"metadata {key} is not valid JSON: {e}") from None
    if not isinstance(value, kind):
        raise ModelRefused(f"metadata {key} should be a JSON {kind.__name__}, got {value!r:.80}")
    return value


def _check_metadata(md: dict[str, str], features: tuple[str, ...]) -> dict[str, Any]:
    if K_SCHEMA not in md:
        raise ModelRefused(
            f"metadata {K_SCHEMA} missing: this is not a FusionKit error model "
            "(export it with fusionkit.errormodel.export_boosting / export_sklearn)"
        )
    if md[K_SCHEMA] != SCHEMA_VERSION:
        raise ModelRefused(
            f"metadata {K_SCHEMA} is {md[K_SCHEMA]!r}; this FusionKit reads schema "
            f"{SCHEMA_VERSION!r}"
        )
    missing = [k for k in REQUIRED_KEYS if k not in md]
    if missing:
        raise ModelRefused(f"metadata {', '.join(missing)} missing")
    names = tuple(_parse_json(md, K_FEATURES, list))
    if names != features:
        if sorted(map(str, names)) == sorted(features):
            i = next(i for i, (a, b) in enumerate(zip(names, features, strict=True)) if a != b)
            detail = (
                f"the same features in another order (column {i} is {names[i]!r}, "
                f"expected {features[i]!r})"
            )
        else:
            detail = f"{list(names)}"
        raise ModelRefused(
            f"metadata {K_FEATURES} is {detail}; this FusionKit computes {list(features)}. "
            "Retrain the model on the current features"
        )
    joints = tuple(_parse_json(md, K_JOINTS, list))
    if joints != JOINT_NAMES:
        raise ModelRefused(
            f"metadata {K_JOINTS} is {list(joints)}, expected the {len(JOINT_NAMES)} Kinect v2 "
            f"joints in SDK order {list(JOINT_NAMES)}"
        )
    if md[K_UNITS] != UNITS:
        raise ModelRefused(f"metadata {K_UNITS} is {md[K_UNITS]!r}, expected {UNITS!r}")
    if md[K_KIND] not in MODEL_KINDS:
        raise ModelRefused(f"metadata {K_KIND} is {md[K_KIND]!r}, expected one of {MODEL_KINDS}")
    for key in (K_NAME, K_VERSION):
        if not md[key]:
            raise ModelRefused(f"metadata {key} is empty")
    training = _parse_json(md, K_TRAINING, dict)
    metrics = _parse_json(md, K_METRICS, dict)
    raw_x, raw_y = _parse_json(md, K_PROBE_X, list), _parse_json(md, K_PROBE_Y, list)
    try:
        probe_x, probe_y = np.array(raw_x, np.float32), np.array(raw_y, np.float64)
    except (TypeError, ValueError) as e:  # ragged or non-numeric lists
        raise ModelRefused(f"metadata {K_PROBE_X} / {K_PROBE_Y} are not numeric tables: {e}") from e
    n = len(features)
    if probe_x.ndim != 2 or probe_x.shape[0] == 0 or probe_x.shape[1] != n:
        raise ModelRefused(
            f"metadata {K_PROBE_X} has shape {probe_x.shape}, expected (k >= 1, {n})"
        )
    if probe_y.shape != (probe_x.shape[0],):
        raise ModelRefused(
            f"metadata {K_PROBE_Y} has shape {probe_y.shape}, expected ({probe_x.shape[0]},)"
        )
    if not (np.isfinite(probe_x).all() and np.isfinite(probe_y).all()):
        raise ModelRefused(f"metadata {K_PROBE_X} / {K_PROBE_Y} contain non-finite values")
    return {
        "name": md[K_NAME],
        "kind": md[K_KIND],
        "version": md[K_VERSION],
        "training": training,
        "metrics": metrics,
        "probe_x": np.ascontiguousarray(probe_x),
        "probe_y": probe_y,
    }


def _check_signature(session: ort.InferenceSession, features: tuple[str, ...]) -> tuple[str, str]:
    n = len(features)
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1:
        raise ModelRefused(
            f"the model has {len(inputs)} inputs ({', '.join(i.name for i in inputs)}), "
            f"expected exactly one: {INPUT_NAME} float32 [N, {n}]"
        )
    x = inputs[0]
    if x.type != "tensor(float)":
        raise ModelRefused(f"input {x.name!r} is {x.type}, expected tensor(float) (float32)")
    if len(x.shape) != 2:
        raise ModelRefused(f"input {x.name!r} has shape {x.shape}, expected [N, {n}] (rank 2)")
    batch, width = x.shape
    if width != n:
        raise ModelRefused(f"input width {width}, expected {n} features ({', '.join(features)})")
    if isinstance(batch, int):
        raise ModelRefused(
            f"input {x.name!r} has a fixed batch of {batch} rows; the batch dimension must be "
            "dynamic (None or a name) so frames of any number of bodies fit"
        )
    if len(outputs) != 1:
        raise ModelRefused(
            f"the model has {len(outputs)} outputs ({', '.join(o.name for o in outputs)}), "
            "expected exactly one: the error in cm, float32 [N, 1]"
        )
    if outputs[0].type != "tensor(float)":
        raise ModelRefused(
            f"output {outputs[0].name!r} is {outputs[0].type}, expected tensor(float) (float32)"
        )
    return x.name, outputs[0].name


def _runner(
    session: ort.InferenceSession, input_name: str, output_name: str
) -> Callable[[np.ndarray, str], np.ndarray]:
    def run(X: np.ndarray, what: str) -> np.ndarray:
        try:
            out = session.run([output_name], {input_name: np.ascontiguousarray(X, np.float32)})[0]
        except Exception as e:
            raise ModelRefused(f"fails to run on {what}: {e}") from e
        return np.asarray(out)

    return run


def _require_finite(out: np.ndarray, where: str) -> None:
    if np.isnan(out).any():
        raise ModelRefused(f"outputs NaN {where}")
    if not np.isfinite(out).all():
        raise ModelRefused(f"outputs inf {where}")
