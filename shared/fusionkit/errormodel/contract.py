"""The ONNX error-model file contract (schema 1) and what its export and its loader share.

The names and metadata keys of the contract (``fusionkit.errormodel.onnx_model`` describes it),
the two dataclasses written into and read out of a file (:class:`ModelMeta`,
:class:`ModelInfo`), the two errors (:class:`ModelRefused`, :class:`ExportError`), and the
helpers both sides use: the onnxruntime session settings, the ``(N, 10)`` float32 feature
matrix, the tolerance test and the edge rows every model must answer.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import onnxruntime as ort
import orjson

from fusionkit.heuristics import FEATURES

__all__ = [
    "SCHEMA_VERSION",
    "MODEL_KINDS",
    "TOLERANCE",
    "UNITS",
    "INPUT_NAME",
    "REQUIRED_KEYS",
    "ModelMeta",
    "ModelInfo",
    "ModelRefused",
    "ExportError",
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
