"""Leave-one-participant-out validation of the error models: out-of-fold predictions, the
paper's offsets, and the permutation influence of each heuristic per joint (the definitions
are in ``fusionkit.errormodel.train``'s docstring)."""

from __future__ import annotations

import sys

import numpy as np
from sklearn.model_selection import LeaveOneGroupOut

from fusionkit.errormodel.dataset import StudyData
from fusionkit.errormodel.estimators import (
    FEATURE_NAMES,
    HEURISTICS,
    STATE_COL,
    PerJointBoosting,
    TrainConfig,
    fit_model,
)
from fusionkit.skeleton import JOINT_COUNT, JOINT_GROUPS, JOINT_NAMES, TrackingState

__all__ = ["participant_folds", "cross_validate", "offsets"]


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
