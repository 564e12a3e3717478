"""Training the error models: the paper's "Linear Regression Models", "Non-Linear Boosting Model"
and "Explained and Systematic Error", on the simulated study (:mod:`.dataset`).

Four models predict a joint's error (cm) from its heuristics (the 9 float32 columns of
``fusionkit.heuristics.FEATURES``), each an estimator over that raw matrix, so that the ONNX
export takes exactly what the runtime feeds it:

* ``state_linear``: least squares on the one-hot tracking state only; it predicts one value per
  state (each state's mean error), the paper's 8.5 cm model;
* ``linear``: least squares on all heuristics (joint and state one-hot, the rest standardised
  after a Yeo-Johnson transform, see below); paper 6.4 cm;
* ``gamma``: a gamma GLM with log link on the same design (errors are positive and long-tailed);
  paper 4.4 cm. Jitter and bone-length deviation are heavy-tailed (up to ~4 m when the tracker
  jumps); through the exponential link, merely standardised, they made the GLM predict up to
  900 m on held-out participants (0.25 % of the rows gave 18 % of its offset, which then was
  worse than the straight line's). A Yeo-Johnson transform (then standardised) of the numeric
  heuristics compresses those tails, turning exp(b x) into a power law; both linear models use
  it so that they differ only in the link (``numeric_transform="standard"`` restores plain
  standardising);
* ``boosting``: stochastic gradient boosting (LightGBM, gamma objective, bagging as in
  Friedman 2002, the paper's [6]) with the joint id as a categorical feature; paper 3.2 cm. Also
  25 per-joint boosting models are fitted on the same folds; the single categorical model is
  kept unless the per-joint set is clearly better (onnx-notes §4: one file, one session run per
  frame, atomic hot-swap).

Validation is leave-one-participant-out: every row gets an out-of-fold prediction from a model
that never saw that participant. The **offset** is the paper's "difference between predicted
and measured error": mean |predicted - measured| in cm, overall, per joint and per state.

**Explained error** (paper: "how much closer the predicted error gets to the measured one when a
heuristic is included", summed over the heuristics) is measured per joint as
``explained_j = 1 - offset_j(boosting) / offset_j(joint mean)``: the share of the offset of a
model that knows only the joint (its training-fold mean) that the heuristics remove. The
**influence** of heuristic h on joint j is its permutation importance on the out-of-fold
predictions: the increase of joint j's offset when h is shuffled among joint j's test rows,
``delta_hj``; ``share_hj = max(delta_hj, 0) / sum_h max(delta_hj, 0)`` is its part of the
explained error (the paper's "34% to 74%"), and ``influence_hj = share_hj * explained_j`` sums
to the explained error over h (the stacked bars of Figure 3). Permutation on held-out data is
used instead of split gain because it measures what the paper describes (how much closer the
prediction gets) on data the model did not fit, and works for one categorical-joint model where
split gain cannot be split by joint; the split-gain shares of the 25 per-joint models
(Friedman's relative influence, what R's ``gbm`` reports) are given beside it as a cross-check.
"""

from __future__ import annotations

import copy
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.compose import ColumnTransformer
from sklearn.impute import SimpleImputer
from sklearn.linear_model import GammaRegressor, LinearRegression
from sklearn.model_selection import LeaveOneGroupOut
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import OneHotEncoder, PowerTransformer, StandardScaler

from fusionkit.errormodel.dataset import StudyConfig, StudyData, build_study
from fusionkit.heuristics import FEATURES
from fusionkit.skeleton import JOINT_COUNT, JOINT_GROUPS, JOINT_NAMES, TrackingState
from fusionkit.skeleton import JointType as J

__all__ = [
    "MODEL_KINDS",
    "FEATURE_NAMES",
    "PAPER",
    "BoostingParams",
    "TrainConfig",
    "TrainingResult",
    "PerJointBoosting",
    "make_model",
    "fit_model",
    "participant_folds",
    "cross_validate",
    "offsets",
    "fit_final_models",
    "train",
    "run_training",
]

MODEL_KINDS = ("state_linear", "linear", "gamma", "boosting")

FEATURE_NAMES = FEATURES  # the columns of every model's input
JOINT_COL, STATE_COL = 0, 1
NUMERIC_COLS = list(range(2, len(FEATURE_NAMES)))
HEURISTICS = FEATURE_NAMES[1:]  # the paper's 8 heuristics (the joint is not one)
STATES = tuple(float(s) for s in TrackingState)  # 0 not tracked, 1 inferred, 2 tracked

#: The paper's figures (cm unless a share).
PAPER = {
    "mean_error_cm": 12.0,
    "offset_cm": {"state_linear": 8.5, "linear": 6.4, "gamma": 4.4, "boosting": 3.2},
    "gamma_central_cm": 1.9,
    "gamma_wrist_cm": 7.5,
    "boosting_spine_shoulder_neck_cm": 1.2,
    "boosting_wrists_feet_cm": 5.5,
    "explained_wrist": 0.31,
    "explained_neck": 0.80,
    "rotation_top_joints": 23,
    "rotation_share": [0.34, 0.74],
    "distance_share": [0.05, 0.25],
    "fov_y_share": [0.08, 0.30],
}

_CENTRAL = (J.SpineBase, J.SpineMid, J.SpineShoulder, J.Neck)
_WRISTS = (J.WristLeft, J.WristRight)
_FEET = (J.FootLeft, J.FootRight)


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


def participant_folds(participant: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Leave-one-participant-out folds: (train rows, test rows), one per participant."""
    participant = np.asarray(participant)
    if len(np.unique(participant)) < 2:
        raise ValueError("participant_folds: need rows of at least 2 participants")
    dummy = np.zeros((len(participant), 1))
    return list(LeaveOneGroupOut().split(dummy, groups=participant))


def _bar(total: int, desc: str, unit: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=sys.stderr,
        disable=None if enabled else True,
        leave=False,
    )


def cross_validate(
    kind: str,
    study: StudyData,
    folds: list[tuple[np.ndarray, np.ndarray]],
    cfg: TrainConfig | None = None,
    *,
    progress: bool = False,
) -> tuple[np.ndarray, list]:
    """Out-of-fold predictions (N,) cm of ``kind`` and the fold models."""
    cfg = cfg or TrainConfig()
    oof = np.full(study.rows, np.nan)
    models = []
    with _bar(len(folds), f"CV {kind}", "fold", progress) as bar:
        for train_rows, test_rows in folds:
            model = fit_model(kind, study.X[train_rows], study.y[train_rows], cfg)
            oof[test_rows] = model.predict(study.X[test_rows])
            models.append(model)
            bar.update()
    return oof, models


# --- metrics -------------------------------------------------------------------------------------


def _per_joint(values: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """Mean of values (N,) per joint id -> (25,) (NaN for a joint without rows)."""
    s = np.bincount(joint, weights=values, minlength=JOINT_COUNT)
    n = np.bincount(joint, minlength=JOINT_COUNT)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _clean(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)


def offsets(pred: np.ndarray, study: StudyData) -> dict:
    """The offset mean |pred - measured| (cm): overall, per joint, per Table-1 group, per state."""
    a = np.abs(pred - study.y)
    pj = _per_joint(a, study.joint)
    state = study.X[:, STATE_COL].astype(np.int64)
    return {
        "offset_cm": float(a.mean()),
        "per_joint_offset_cm": {n: _clean(v) for n, v in zip(JOINT_NAMES, pj, strict=True)},
        "per_group_offset_cm": {
            g: _clean(np.nanmean(pj[list(js)])) for g, js in JOINT_GROUPS.items()
        },
        "per_state_offset_cm": {
            TrackingState(s).name: float(a[state == s].mean()) for s in np.unique(state)
        },
        "per_state_rows": {
            TrackingState(s).name: int(np.sum(state == s)) for s in np.unique(state)
        },
        # The runtime clamps predictions to >= 0; the offsets are of the model as fitted.
        "negative_fraction": float(np.mean(pred < 0)),
    }


def _joint_mean_oof(study: StudyData, folds) -> np.ndarray:
    """Out-of-fold prediction of a model that knows only the joint: its training-fold mean."""
    oof = np.empty(study.rows)
    for train_rows, test_rows in folds:
        means = _per_joint(study.y[train_rows], study.joint[train_rows])
        oof[test_rows] = means[study.joint[test_rows]]
    return oof


def _permute_within_joint(
    X: np.ndarray, col: int, joint: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """X with column ``col`` shuffled among the rows of each joint (its own distribution)."""
    by_joint = np.argsort(joint, kind="stable")
    shuffled = np.lexsort((rng.random(len(joint)), joint))  # same joint blocks, random inside
    Xp = X.copy()
    Xp[by_joint, col] = X[shuffled, col]
    return Xp


def _influence(
    study: StudyData,
    folds,
    fold_models: list,
    oof: np.ndarray,
    baseline_oof: np.ndarray,
    seed: int,
    max_rows: int,
    progress: bool,
) -> tuple[dict, dict, dict, dict]:
    """Permutation influence per joint and heuristic (see the module docstring).

    Returns (explained {joint: fraction}, influence {joint: {h: fraction of the error}},
    share {joint: {h: fraction of the explained error}}, delta {joint: {h: cm}})."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF163]))
    a_model = _per_joint(np.abs(oof - study.y), study.joint)
    a_base = _per_joint(np.abs(baseline_oof - study.y), study.joint)
    explained = np.clip(1.0 - a_model / a_base, 0.0, 1.0)
    delta = np.zeros((JOINT_COUNT, len(HEURISTICS)))
    n = np.zeros(JOINT_COUNT)
    with _bar(len(folds) * len(HEURISTICS), "influence", "perm", progress) as bar:
        for (_, test_rows), model in zip(folds, fold_models, strict=True):
            if len(test_rows) > max_rows:
                test_rows = np.sort(rng.choice(test_rows, max_rows, replace=False))
            X, y, joint = study.X[test_rows], study.y[test_rows], study.joint[test_rows]
            n += np.bincount(joint, minlength=JOINT_COUNT)
            a_ref = np.abs(oof[test_rows] - y)
            for hi, name in enumerate(HEURISTICS):
                Xp = _permute_within_joint(X, FEATURE_NAMES.index(name), joint, rng)
                a_perm = np.abs(model.predict(Xp) - y)
                # Summed per joint over folds, then divided by the joint's rows below.
                delta[:, hi] += np.bincount(joint, a_perm - a_ref, minlength=JOINT_COUNT)
                bar.update()
    delta /= np.maximum(n, 1)[:, None]
    pos = np.clip(delta, 0.0, None)
    share = pos / np.maximum(pos.sum(axis=1, keepdims=True), 1e-12)
    influence = share * explained[:, None]

    def table(M):
        return {
            jn: {h: float(v) for h, v in zip(HEURISTICS, row, strict=True)}
            for jn, row in zip(JOINT_NAMES, M, strict=True)
        }

    explained_d = {jn: _clean(v) for jn, v in zip(JOINT_NAMES, explained, strict=True)}
    return explained_d, table(influence), table(share), table(delta)


def _gain_shares(per_joint_fold_models: list[PerJointBoosting]) -> dict:
    """Split-gain shares of the heuristics per joint, averaged over the per-joint fold models."""
    gain = np.zeros((JOINT_COUNT, len(HEURISTICS)))
    for pj in per_joint_fold_models:
        for j, m in pj.models_.items():
            g = m.booster_.feature_importance(importance_type="gain")[1:]  # drop the joint
            gain[j] += g / max(g.sum(), 1e-12)
    gain /= max(len(per_joint_fold_models), 1)
    return {
        jn: {h: float(v) for h, v in zip(HEURISTICS, row, strict=True)}
        for jn, row in zip(JOINT_NAMES, gain, strict=True)
    }


def _ranking(report_models: dict) -> tuple[bool, list[str], str]:
    """Is state_linear > linear > gamma > boosting (offsets) as in the paper? And why not."""
    off = {k: report_models[k]["offset_cm"] for k in MODEL_KINDS}
    order = sorted(MODEL_KINDS, key=lambda k: -off[k])
    if order == list(MODEL_KINDS):
        return True, order, ""
    why = {
        ("state_linear", "linear"): "the heuristics add nothing a least-squares line can use",
        ("linear", "gamma"): (
            "through the exponential link, extreme values of heavy-tailed heuristics (jitter, "
            "bone-length deviation of held-out participants) give huge predictions; the "
            "Yeo-Johnson design (numeric_transform) compresses them"
        ),
        ("gamma", "boosting"): "the trees overfit the training participants",
        ("state_linear", "gamma"): "the log-link GLM extrapolates badly on held-out builds",
        ("state_linear", "boosting"): "the trees overfit the training participants",
        ("linear", "boosting"): "the trees overfit the training participants",
    }
    parts = []
    for i, a in enumerate(MODEL_KINDS):
        for b in MODEL_KINDS[i + 1 :]:
            if off[b] >= off[a]:
                parts.append(
                    f"{b} ({off[b]:.2f} cm) is not better than {a} ({off[a]:.2f} cm): {why[(a, b)]}"
                )
    return False, order, "; ".join(parts)


def _highlights(models: dict, explained: dict, share: dict) -> dict:
    """The simulated counterparts of the paper's per-joint statements."""

    def mean_joints(name: str, joints: Iterable[int]) -> float:
        pj = models[name]["per_joint_offset_cm"]
        return float(np.mean([pj[JOINT_NAMES[j]] for j in joints]))

    top = {jn: max(s, key=s.get) for jn, s in share.items()}
    known = [v for v in explained.values() if v is not None]
    return {
        "gamma_central_cm": mean_joints("gamma", _CENTRAL),
        "gamma_wrist_cm": mean_joints("gamma", _WRISTS),
        "boosting_spine_shoulder_neck_cm": mean_joints("boosting", (J.SpineShoulder, J.Neck)),
        "boosting_wrists_feet_cm": mean_joints("boosting", _WRISTS + _FEET),
        "explained_wrist": float(np.mean([explained[JOINT_NAMES[j]] for j in _WRISTS])),
        "explained_neck": explained[JOINT_NAMES[J.Neck]],
        "explained_range": [min(known), max(known)] if known else None,
        "rotation_top_joints": sum(h == "rotation_deg" for h in top.values()),
        "top_heuristic": top,
        "rotation_share": _share_range(share, "rotation_deg"),
        "distance_share": _share_range(share, "distance_m"),
        "fov_y_share": _share_range(share, "fov_y"),
    }


def _share_range(share: dict, h: str) -> list[float]:
    v = [s[h] for s in share.values()]
    return [float(min(v)), float(max(v))]


# --- the run -------------------------------------------------------------------------------------


@dataclass
class TrainingResult:
    """report: the JSON-ready report; models: {kind: fitted on all rows} (the boosting one is
    the chosen variant); study: the data they were fitted on."""

    report: dict
    models: dict
    study: StudyData


def fit_final_models(
    study: StudyData, cfg: TrainConfig | None = None, boosting_variant: str = "categorical"
) -> dict:
    """Each model refitted on every row of the study, for export. boosting_variant:
    "categorical" (one LGBMRegressor) or "per_joint" (a :class:`PerJointBoosting`)."""
    cfg = cfg or TrainConfig()
    if boosting_variant not in ("categorical", "per_joint"):
        raise ValueError(f"boosting_variant: 'categorical' or 'per_joint', got {boosting_variant}")
    kinds = {k: k for k in MODEL_KINDS}
    if boosting_variant == "per_joint":
        kinds["boosting"] = "boosting_per_joint"
    return {k: fit_model(kinds[k], study.X, study.y, cfg) for k in MODEL_KINDS}


def train(cfg: TrainConfig | None = None, *, progress: bool = False, study=None) -> TrainingResult:
    """Simulate the study (unless given), cross-validate the four models by participant, measure
    the influences, choose the boosting variant and refit everything on all rows."""
    cfg = cfg or TrainConfig()
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    if study is None:
        with _bar(round(cfg.study.total_seconds), "simulating", "sim s", progress) as bar:
            study = build_study(cfg.study, lambda s: bar.update(round(s) - bar.n))
    seconds["simulate"] = time.perf_counter() - t0
    if study.rows == 0:
        raise ValueError("study: no tracked body rows; the sensors never tracked anyone")
    folds = participant_folds(study.participant)

    oof, fold_models = {}, {}
    for kind in MODEL_KINDS:
        t0 = time.perf_counter()
        oof[kind], fold_models[kind] = cross_validate(kind, study, folds, cfg, progress=progress)
        seconds[f"cv_{kind}"] = time.perf_counter() - t0
    models = {k: offsets(oof[k], study) for k in MODEL_KINDS}

    # One categorical-joint model against 25 per-joint models, on the same folds.
    cat = models["boosting"]
    choice = {"chosen": "categorical", "categorical_offset_cm": cat["offset_cm"]}
    gain_shares = None
    if cfg.compare_per_joint:
        t0 = time.perf_counter()
        oof_pj, pj_models = cross_validate(
            "boosting_per_joint", study, folds, cfg, progress=progress
        )
        seconds["cv_boosting_per_joint"] = time.perf_counter() - t0
        pj = offsets(oof_pj, study)
        gain_shares = _gain_shares(pj_models)
        better = pj["offset_cm"] < cat["offset_cm"] * (1 - cfg.per_joint_margin)
        choice |= {
            "per_joint_offset_cm": pj["offset_cm"],
            "per_joint_per_joint_offset_cm": pj["per_joint_offset_cm"],
            "categorical_per_joint_offset_cm": cat["per_joint_offset_cm"],
            "margin": cfg.per_joint_margin,
        }
        if better:
            choice["chosen"] = "per_joint"
            models["boosting"] = pj
            oof["boosting"], fold_models["boosting"] = oof_pj, pj_models
        rel = 1 - pj["offset_cm"] / cat["offset_cm"]
        choice["reason"] = (
            f"25 per-joint models {pj['offset_cm']:.3f} cm vs one categorical-joint model "
            f"{cat['offset_cm']:.3f} cm ({100 * rel:+.1f} % for per-joint); per-joint is taken "
            f"only if more than {100 * cfg.per_joint_margin:.0f} % better, because one model "
            "means one ONNX file, one session run per frame and an atomic hot-swap "
            "(onnx-notes §4)"
        )
    else:
        choice["reason"] = "per-joint models not compared (compare_per_joint=False)"

    descriptions = {
        "state_linear": "LinearRegression on the one-hot tracking state",
        "linear": "LinearRegression on one-hot joint and state + "
        + ("standardised" if cfg.numeric_transform == "standard" else "Yeo-Johnson, standardised")
        + " heuristics",
        "gamma": f"GammaRegressor (log link, alpha {cfg.gamma_alpha}) on the linear design",
        "boosting": (
            "LightGBM gamma, joint categorical"
            if choice["chosen"] == "categorical"
            else "25 per-joint LightGBM gamma models"
        ),
    }
    for k in MODEL_KINDS:
        models[k]["description"] = descriptions[k]

    t0 = time.perf_counter()
    baseline_oof = _joint_mean_oof(study, folds)
    baseline = offsets(baseline_oof, study)
    explained, influence, share, delta = _influence(
        study,
        folds,
        fold_models["boosting"],
        oof["boosting"],
        baseline_oof,
        cfg.seed,
        cfg.influence_rows_per_fold,
        progress,
    )
    seconds["influence"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    final = fit_final_models(study, cfg, choice["chosen"])
    seconds["final_fit"] = time.perf_counter() - t0

    in_order, order, why = _ranking(models)
    seconds["total"] = time.perf_counter() - t_all
    report = {
        "mean_error_cm": float(study.y.mean()),
        "median_error_cm": float(np.median(study.y)),
        "mean_error_per_motion_cm": {
            m: float(study.y[study.motion == i].mean()) for i, m in enumerate(study.motions)
        },
        "models": models,
        "baseline_joint_mean": {
            "offset_cm": baseline["offset_cm"],
            "per_joint_offset_cm": baseline["per_joint_offset_cm"],
        },
        "paper": copy.deepcopy(PAPER),  # the report may be edited; PAPER stays
        "ranking_as_in_paper": in_order,
        "ranking": order,
        "ranking_explanation": why,
        "explained": explained,
        "influence": influence,
        "influence_share": share,
        "influence_delta_cm": delta,
        "influence_gain_share_per_joint_models": gain_shares,
        "highlights": _highlights(models, explained, share),
        "boosting_choice": choice,
        "folds": [
            {
                "test_participant": study.participants[int(study.participant[te[0]])],
                "train_rows": int(len(tr)),
                "test_rows": int(len(te)),
            }
            for tr, te in folds
        ],
        "definitions": {
            "offset": "mean |out-of-fold predicted - measured| joint error (cm), "
            "leave-one-participant-out (paper: difference between predicted and measured error)",
            "explained": "1 - offset_j(boosting) / offset_j(training-fold mean of joint j) "
            "(paper: the sum of the influences; how much closer the prediction gets)",
            "influence": "share_hj * explained_j; share_hj = max(delta_hj, 0) / sum_h, delta_hj "
            "= increase of joint j's offset when heuristic h is permuted among joint j's "
            "held-out rows (paper: variable importance of the boosting model)",
        },
        "dataset": study.summary(),
        "feature_names": list(FEATURE_NAMES),
        "config": cfg.to_dict(),
        "seconds": seconds,
        "seed": cfg.seed,
        "study_seed": cfg.study.seed,
    }
    return TrainingResult(report, final, study)


def run_training(cfg: TrainConfig | None = None, *, progress: bool = False) -> dict:
    """`fusionkit train`: the JSON-ready report (:func:`train` keeps the fitted models)."""
    return train(cfg, progress=progress).report
