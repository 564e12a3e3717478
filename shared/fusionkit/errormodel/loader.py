"""The validating loader of ONNX error models and the validated model it returns.

:func:`load_error_model` checks a file against the contract (:mod:`.contract`) in the order of
the ONNX notes (§2), on a session of its own, and raises :class:`ModelRefused` saying what is
wrong; :class:`ErrorModel` is what passed, ready to predict.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import orjson

from fusionkit.errormodel.contract import (
    _BATCH_SIZES,
    INPUT_NAME,
    K_FEATURES,
    K_JOINTS,
    K_KIND,
    K_METRICS,
    K_NAME,
    K_PROBE_X,
    K_PROBE_Y,
    K_SCHEMA,
    K_TRAINING,
    K_UNITS,
    K_VERSION,
    MODEL_KINDS,
    REQUIRED_KEYS,
    SCHEMA_VERSION,
    TOLERANCE,
    UNITS,
    ModelInfo,
    ModelRefused,
    _as_features,
    _close,
    _edge_rows,
    _features,
    _session,
)
from fusionkit.skeleton import JOINT_NAMES

__all__ = ["ErrorModel", "check_onnx", "load_error_model", "load_error_model_file"]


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
