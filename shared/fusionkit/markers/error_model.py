"""The marker error model: a predicted position error (cm) for each marker candidate.

Like the skeleton's error model it rates an observation from its situation, here from the
causes of a marker's error in the IR and depth images. They multiply rather than add: a
pixel is z / f metres wide, so every error in pixels grows with the depth z, and the blob's
centroid and the corona's depth are the coarser the fewer pixels carry them. The model is a
power law in the measurements, linear in their logarithms:

    ln e = b_0 + b_z ln z + b_n ln n + b_A ln A + b_s ln(s + s_0) + b_edge edge

with z the depth (m), n the corona's inlier count, A the blob's area (px), s the corona's
spread (m, s_0 = 1 mm keeps a spread of 0 finite) and ``edge = max(0, 1 - border_px / 40)``
(blobs near the image border: distortion, a blob cut by it). The inlier count carries most:
its corona is a ring around the blob, so few inliers mean a small blob (a far or small marker,
whose saturated centroid is coarse) or a partly covered one (a hand, a body: both its
centroid and its depth are off). On the simulator the error falls 15-fold from 15 to 50
inliers (docs/markers.md, "The marker error model").

:func:`fit` finds b by least squares on ln e of matched detections whose truth is known, then
moves b_0 so that the mean prediction matches the mean error. The log makes the fit one of
ratios: the few large errors (a merged reflection, a flying pixel) weigh no more than any
other, where a fit of e^2 let them set the coefficients and flattened the near/far contrast
the fusion's weights need; what is left of them is trimmed (:func:`fit`). :data:`FITTED`
holds the shipped coefficients (fitted on simulator seeds kept apart from the evaluation's;
docs/markers.md says how).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionkit.frames import Intrinsics

__all__ = ["FEATURE_NAMES", "FITTED", "MarkerErrorModel", "fit", "marker_features"]

FEATURE_NAMES = ("const", "ln_z", "ln_samples", "ln_area", "ln_spread", "edge")

#: s_0 (m): added to the corona's spread before its logarithm.
SPREAD_FLOOR_M = 0.001

#: Coefficients b (cm-scaled: ``predict_cm = exp(F @ b)``) fitted on simulator seeds 100-103,
#: 5 s each (``python -m fusionkit.evaluation.marker_detection --fit --seeds 100 101 102 103
#: --duration 5``; docs/markers.md).
FITTED: tuple[float, ...] = (10.74, 1.001, -3.372, 0.5967, 0.4349, 0.04049)

#: Predictions are clipped to this range (cm): a candidate is never rated perfect, and one
#: rated worse than a few centimetres is as good as unweighted.
PREDICTION_RANGE_CM = (0.02, 20.0)


def marker_features(
    z: np.ndarray,
    area: np.ndarray,
    samples: np.ndarray,
    spread: np.ndarray,
    border_px: np.ndarray,
    intr: Intrinsics | None = None,
) -> np.ndarray:
    """(M, 6) features of M candidates (:data:`FEATURE_NAMES`): z (m), blob area (px), corona
    inliers, corona spread (m, NaN for none), distance of the blob to the image border (px).
    ``intr`` is accepted for models that scale by the focal length (unused by these)."""
    z = np.maximum(np.asarray(z, float), 1e-3)
    area = np.maximum(np.asarray(area, float), 1.0)
    samples = np.maximum(np.asarray(samples, float), 1.0)
    spread = np.asarray(spread, float)
    spread = np.where(np.isfinite(spread), np.maximum(spread, 0.0), 0.0)
    edge = np.clip(1.0 - np.asarray(border_px, float) / 40.0, 0.0, 1.0)
    return np.column_stack(
        [
            np.ones_like(z),
            np.log(z),
            np.log(samples),
            np.log(area),
            np.log(spread + SPREAD_FLOOR_M),
            edge,
        ]
    )


@dataclass(frozen=True)
class MarkerErrorModel:
    """``predict_cm(features) = exp(features @ coef)``, clipped to PREDICTION_RANGE_CM;
    coef: (6,) finite."""

    coef: tuple[float, ...] = FITTED

    def __post_init__(self) -> None:
        if len(self.coef) != len(FEATURE_NAMES) or not np.all(np.isfinite(self.coef)):
            raise ValueError(f"coef: need {len(FEATURE_NAMES)} finite coefficients")

    def predict_cm(self, features: np.ndarray) -> np.ndarray:
        """(M,) predicted errors in cm of the features (M, 6)."""
        if len(features) == 0:
            return np.zeros(0)
        # ln e = F b  ->  e = exp(F b), the exponent clipped so that exp cannot overflow
        log_e = np.clip(np.asarray(features, float) @ np.asarray(self.coef), -20.0, 20.0)
        return np.clip(np.exp(log_e), *PREDICTION_RANGE_CM)


def fit(
    features: np.ndarray, errors_m: np.ndarray, trim: float = 3.0, rounds: int = 5
) -> MarkerErrorModel:
    """Fit the coefficients on N observations: features (N, 6), true errors (N,) m (the
    distance from each candidate to its true marker): least squares on ln(100 e) (errors
    floored at 0.01 cm), then b_0 moved so that the mean prediction equals the mean error.

    Robust to the tail: a candidate whose ln e lies over ``trim`` robust standard deviations
    (1.4826 x the median absolute residual) from the fit (a flying pixel, a blob merged with a
    stray reflection: what the fusion's outlier rule leaves out) is left out of the next
    round, for ``rounds`` rounds; the mean is then that of the core."""
    F = np.asarray(features, float)
    e_cm = np.maximum(np.asarray(errors_m, float) * 100.0, 0.01)
    if F.ndim != 2 or F.shape[1] != len(FEATURE_NAMES) or len(F) != len(e_cm):
        raise ValueError(f"fit: need features (N, {len(FEATURE_NAMES)}) and N errors")
    if len(F) < 2 * len(FEATURE_NAMES):
        raise ValueError(f"fit: need at least {2 * len(FEATURE_NAMES)} observations")
    y = np.log(e_cm)
    core = np.ones(len(y), bool)
    for _ in range(max(rounds, 1)):
        # min_b |F b - ln e|^2 over the core; a feature constant over the data (edge on a rig
        # that never sees the border) gets 0 through lstsq's minimum-norm solution
        b, *_ = np.linalg.lstsq(F[core], y[core], rcond=None)
        res = y - F @ b
        sd = 1.4826 * np.median(np.abs(res[core]))
        kept = np.abs(res) <= trim * max(sd, 1e-9)
        if kept.sum() < 2 * len(FEATURE_NAMES) or np.array_equal(kept, core):
            break
        core = kept
    # exp(F b) estimates the median error; scale it to the mean: b_0 += ln(mean e / mean p)
    b[0] += float(np.log(e_cm[core].mean() / np.exp(F[core] @ b).mean()))
    return MarkerErrorModel(tuple(float(c) for c in b))
