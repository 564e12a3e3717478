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
import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from fusionkit.errormodel.dataset import StudyData, build_study
from fusionkit.errormodel.estimators import (
    FEATURE_NAMES,
    HEURISTICS,
    MODEL_KINDS,
    BoostingParams,
    PerJointBoosting,
    TrainConfig,
    fit_model,
    make_model,
)
from fusionkit.errormodel.validation import (  # noqa: F401 (_permute_within_joint: tests)
    _bar,
    _gain_shares,
    _influence,
    _joint_mean_oof,
    _permute_within_joint,
    cross_validate,
    offsets,
    participant_folds,
)
from fusionkit.skeleton import JOINT_NAMES
from fusionkit.skeleton import JointType as J

__all__ = [
    "MODEL_KINDS",
    "FEATURE_NAMES",
    "HEURISTICS",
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
