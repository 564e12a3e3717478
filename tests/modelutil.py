"""Small real error models for tests: trained here on synthetic features, exported to ONNX.

Synthetic rows: gamma-distributed errors whose mean depends on joint, state, distance,
jitter and rotation, so a model has something real to learn; no study data needed.
"""

from __future__ import annotations

import lightgbm as lgb
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from fusionkit.errormodel import ModelMeta, embed_metadata, export_boosting, onnx_model

FEATURES = onnx_model._features()
N_FEATURES = len(FEATURES)

__all__ = ["FEATURES", "N_FEATURES", "boosting_bytes", "handmade", "lgbm", "meta", "synthetic"]


def synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = np.column_stack(
        [
            rng.integers(0, 25, n),  # joint
            rng.choice(3, n, p=[0.05, 0.15, 0.8]),  # state
            rng.uniform(0.8, 4.5, n),  # distance_m
            rng.uniform(0, 1, n),  # fov_x
            rng.uniform(0, 1, n),  # fov_y
            rng.uniform(0, 180, n),  # rotation_deg
            rng.gamma(2, 0.5, n),  # jitter_cm
            rng.gamma(2, 0.5, n),  # bone_length_dev_cm
            rng.uniform(0, 90, n),  # bone_view_angle_deg
            rng.uniform(0, 60, n),  # partner_distance_cm
        ]
    ).astype(np.float32)
    joint_effect = np.sin(X[:, 0])  # not ordered by id: a categorical split pays off
    mu = np.exp(
        1.0
        + 0.4 * joint_effect
        + 0.35 * (2 - X[:, 1])
        + 0.15 * X[:, 2]
        + 0.1 * X[:, 6]
        + 0.004 * X[:, 5]
    )
    return X, rng.gamma(4.0, mu / 4.0)


def meta(kind: str = "boosting", **kw) -> ModelMeta:
    return ModelMeta(
        name=kw.pop("name", f"test-{kind}"),
        kind=kind,
        version=kw.pop("version", "0.0.1"),
        training=kw.pop("training", {"rows": 4000, "synthetic": True}),
        metrics=kw.pop("metrics", {"offset_cm": 1.25, "per_joint": {"3": 1.5}}),
    )


def lgbm(X, y, n_estimators=30, **params) -> lgb.LGBMRegressor:
    model = lgb.LGBMRegressor(
        n_estimators=n_estimators, num_leaves=15, learning_rate=0.1, verbose=-1, n_jobs=1, **params
    )
    return model.fit(X, y, categorical_feature=[0])


def handmade(
    w: float,
    *,
    width: int = N_FEATURES,
    batch: str | int = "N",
    elem: int = TensorProto.FLOAT,
    probe_y: np.ndarray | None = None,
) -> bytes:
    """``features -> where(isnan(x), 0, x) @ w`` (NaN-safe linear), built with onnx.helper."""
    dtype = helper.tensor_dtype_to_np_dtype(elem)
    graph = helper.make_graph(
        [
            helper.make_node("IsNaN", ["features"], ["nan"]),
            helper.make_node("Where", ["nan", "zero", "features"], ["clean"]),
            helper.make_node("MatMul", ["clean", "w"], ["variable"]),
        ],
        "handmade",
        [helper.make_tensor_value_info("features", elem, [batch, width])],
        [helper.make_tensor_value_info("variable", elem, [batch, 1])],
        initializer=[
            numpy_helper.from_array(np.full((width, 1), w, dtype), "w"),
            numpy_helper.from_array(np.zeros((), dtype), "zero"),
        ],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    proto.ir_version = 9
    probe_x = synthetic(25, seed=3)[0]
    if probe_y is None:
        probe_y = probe_x[:, :width].astype(np.float64) @ np.full(width, w)
    embed_metadata(proto, meta=meta("linear", name="handmade"), probe_x=probe_x, probe_y=probe_y)
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def boosting_bytes(seed: int = 1, n_estimators: int = 30, name: str = "test-boosting") -> bytes:
    """A tiny gamma LightGBM model (categorical joint) exported with its metadata."""
    X, y = synthetic(4000, seed=seed)
    model = lgbm(X, y, n_estimators=n_estimators, objective="gamma")
    proto = export_boosting(
        model, meta=meta(name=name, version=f"0.0.{seed}"), probe_x=synthetic(25, seed + 100)[0]
    )
    return proto.SerializeToString()
