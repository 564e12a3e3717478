"""The four error models and their settings (``fusionkit.errormodel.train`` explains them).

Each model is an estimator over the raw ``(N, 10)`` float32 feature matrix
(``fusionkit.heuristics.FEATURES``) that predicts a joint's error in cm, so the ONNX export takes
exactly what the runtime feeds it: ``state_linear`` and ``linear`` (least squares), ``gamma`` (a
gamma GLM with log link) and ``boosting`` (LightGBM, gamma objective), plus the 25 per-joint
boosting models of :class:`PerJointBoosting`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.compose import ColumnTransformer
from sklearn.impute import SimpleImputer
from sklearn.linear_model import GammaRegressor, LinearRegression
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import OneHotEncoder, PowerTransformer, StandardScaler

from fusionkit.errormodel.dataset import StudyConfig
from fusionkit.heuristics import FEATURES
from fusionkit.skeleton import JOINT_COUNT, TrackingState

__all__ = [
    "MODEL_KINDS",
    "FEATURE_NAMES",
    "HEURISTICS",
    "BoostingParams",
    "TrainConfig",
    "PerJointBoosting",
    "make_model",
    "fit_model",
]

MODEL_KINDS = ("state_linear", "linear", "gamma", "boosting")

FEATURE_NAMES = FEATURES  # the columns of every model's input
JOINT_COL, STATE_COL = 0, 1
NUMERIC_COLS = list(range(2, len(FEATURE_NAMES)))
HEURISTICS = FEATURE_NAMES[1:]  # the paper's 8 heuristics (the joint is not one)
STATES = tuple(float(s) for s in TrackingState)  # 0 not tracked, 1 inferred, 2 tracked


@dataclass(frozen=True)
class BoostingParams:
    """LightGBM parameters of the boosting models (per-joint ones: see TrainConfig).
    subsample < 1 makes it *stochastic* gradient boosting (Friedman 2002, the paper's [6]).
    n_jobs 1: on the 2 shared cores LightGBM's spinning OpenMP threads collapse when anything
    else runs (measured here: 100 trees on 100k rows 6.5 s with 1 thread, 42 s with 2)."""

    n_estimators: int = 500
    num_leaves: int = 31
    learning_rate: float = 0.05
    min_child_samples: int = 200
    subsample: float = 0.8
    n_jobs: int = 1  # OpenMP threads (see above)

    def __post_init__(self) -> None:
        for name in ("n_estimators", "num_leaves", "min_child_samples", "n_jobs"):
            if getattr(self, name) < 1:
                raise ValueError(f"boosting.{name}: must be >= 1, got {getattr(self, name)}")
        if not 0 < self.learning_rate <= 1 or not 0 < self.subsample <= 1:
            raise ValueError(
                f"boosting: learning_rate and subsample must be in (0, 1], got "
                f"{self.learning_rate}, {self.subsample}"
            )


@dataclass(frozen=True)
class TrainConfig:
    """The study to simulate and how to fit and compare the models.

    seed: for the models (bagging) and the permutations (the study has its own seed);
    gamma_alpha: L2 penalty of the gamma GLM (tiny: it only fixes the one-hot collinearity);
    min_error_cm: the gamma fits need y > 0, so y is clipped to this below (offsets use the
    measured y); per_joint_margin: the 25 per-joint models replace the categorical one only if
    their offset is lower by more than this fraction; compare_per_joint: fit them at all;
    per_joint_n_estimators: trees of each per-joint model (it sees 1/25 of the rows; onnx-notes
    §4 measured 25 x 150 trees better than 25 x 500; 25 x 200 is still 10 times the trees of
    the one model);
    influence_rows_per_fold: the permutations are scored on a random sample of at most this many
    held-out rows per fold (prediction is the cost; the explained error uses every row);
    numeric_transform: "yeo-johnson" or "standard", the linear models' numeric heuristics.
    """

    study: StudyConfig = field(default_factory=StudyConfig)
    seed: int = 0
    boosting: BoostingParams = field(default_factory=BoostingParams)
    gamma_alpha: float = 1e-4
    min_error_cm: float = 0.1
    per_joint_margin: float = 0.05
    compare_per_joint: bool = True
    per_joint_n_estimators: int = 200
    influence_rows_per_fold: int = 40_000
    numeric_transform: str = "yeo-johnson"

    def __post_init__(self) -> None:
        if not self.min_error_cm > 0:
            raise ValueError(f"min_error_cm: must be positive, got {self.min_error_cm}")
        if self.numeric_transform not in ("yeo-johnson", "standard"):
            raise ValueError(
                f"numeric_transform: 'yeo-johnson' or 'standard', got {self.numeric_transform!r}"
            )
        if self.per_joint_n_estimators < 1:
            raise ValueError(
                f"per_joint_n_estimators: must be >= 1, got {self.per_joint_n_estimators}"
            )
        if self.influence_rows_per_fold < JOINT_COUNT:
            raise ValueError(
                f"influence_rows_per_fold: must be >= {JOINT_COUNT}, "
                f"got {self.influence_rows_per_fold}"
            )
        if self.gamma_alpha < 0 or self.per_joint_margin < 0:
            raise ValueError(
                f"gamma_alpha and per_joint_margin: must be >= 0, got {self.gamma_alpha}, "
                f"{self.per_joint_margin}"
            )

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "study"}
        d["study"] = self.study.to_dict()
        return d


# --- the models ----------------------------------------------------------------------------------


def _design(state_only: bool, numeric_transform: str = "yeo-johnson") -> ColumnTransformer:
    """The raw (N, 10) matrix -> the linear models' design: one-hot joint and state (fixed
    categories, so every fold has the same columns; an unknown or NaN id gives all zeros), the
    other heuristics median-imputed (a NaN feature still gives a finite error) and standardised,
    after a Yeo-Johnson transform unless numeric_transform is "standard"."""
    onehot = {"categories": [list(STATES)], "handle_unknown": "ignore", "sparse_output": False}
    if state_only:
        return ColumnTransformer([("state", OneHotEncoder(**onehot), [STATE_COL])])
    onehot["categories"] = [[float(j) for j in range(JOINT_COUNT)], list(STATES)]
    scale = StandardScaler() if numeric_transform == "standard" else PowerTransformer()
    numeric = Pipeline([("impute", SimpleImputer(strategy="median")), ("scale", scale)])
    return ColumnTransformer(
        [
            ("joint_state", OneHotEncoder(**onehot), [JOINT_COL, STATE_COL]),
            ("heuristics", numeric, NUMERIC_COLS),
        ]
    )


def _lgbm(p: BoostingParams, seed: int):
    from lightgbm import LGBMRegressor

    return LGBMRegressor(
        objective="gamma",
        n_estimators=p.n_estimators,
        num_leaves=p.num_leaves,
        learning_rate=p.learning_rate,
        min_child_samples=p.min_child_samples,
        subsample=p.subsample,
        subsample_freq=1 if p.subsample < 1 else 0,
        n_jobs=p.n_jobs,
        random_state=seed,
        deterministic=True,
        force_row_wise=True,
        verbose=-1,
    )


class PerJointBoosting(RegressorMixin, BaseEstimator):
    """25 gamma boosting models, one per joint, routed by the joint id in column 0 (the
    alternative to one model with a categorical joint feature). models_: {joint id: model}."""

    def __init__(self, params: BoostingParams | None = None, seed: int = 0):
        self.params = params
        self.seed = seed

    def fit(self, X: np.ndarray, y: np.ndarray):
        joints = X[:, JOINT_COL].astype(np.int64)
        self.models_ = {}
        for j in np.unique(joints):
            rows = joints == j
            self.models_[int(j)] = _lgbm(self.params or BoostingParams(), self.seed).fit(
                X[rows], y[rows]
            )
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        joints = X[:, JOINT_COL].astype(np.int64)
        missing = sorted(set(np.unique(joints).tolist()) - set(self.models_))
        if missing:
            raise ValueError(f"PerJointBoosting: no model for joint ids {missing}")
        out = np.empty(len(X))
        for j, model in self.models_.items():
            rows = joints == j
            if rows.any():
                out[rows] = model.predict(X[rows])
        return out


def make_model(kind: str, cfg: TrainConfig | None = None):
    """An unfitted estimator of ``kind`` (MODEL_KINDS or "boosting_per_joint") over the raw
    (N, 10) float32 matrix."""
    cfg = cfg or TrainConfig()
    if kind == "state_linear":
        return Pipeline([("design", _design(True)), ("regressor", LinearRegression())])
    if kind == "linear":
        design = _design(False, cfg.numeric_transform)
        return Pipeline([("design", design), ("regressor", LinearRegression())])
    if kind == "gamma":
        glm = GammaRegressor(alpha=cfg.gamma_alpha, solver="newton-cholesky", max_iter=300)
        return Pipeline([("design", _design(False, cfg.numeric_transform)), ("regressor", glm)])
    if kind == "boosting":
        return _lgbm(cfg.boosting, cfg.seed)
    if kind == "boosting_per_joint":
        params = replace(cfg.boosting, n_estimators=cfg.per_joint_n_estimators)
        return PerJointBoosting(params, cfg.seed)
    raise ValueError(f"model kind: unknown {kind!r}; choose one of {MODEL_KINDS}")


def fit_model(kind: str, X: np.ndarray, y: np.ndarray, cfg: TrainConfig | None = None):
    """Fit a fresh ``kind`` model on X (N, 10) float32 and measured errors y (N,) cm.

    The gamma fits (GLM and boosting) get y clipped to ``cfg.min_error_cm`` (they need y > 0);
    the boosting model gets the joint id (column 0) as a categorical feature.
    """
    cfg = cfg or TrainConfig()
    model = make_model(kind, cfg)
    if kind in ("gamma", "boosting", "boosting_per_joint"):
        y = np.maximum(y, cfg.min_error_cm)
    if kind == "boosting":
        return model.fit(X, y, categorical_feature=[JOINT_COL])
    return model.fit(X, y)
