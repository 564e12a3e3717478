"""The marker error model: a predicted position error (cm) for each marker candidate.

Like the skeleton's error model it rates an observation from its situation, here from the
causes of a marker's error in the IR and depth images:

* ``z^2`` and ``z^4``: depth noise and the lateral size of a pixel grow with the distance z;
* ``z^2 / area``: the centroid of a blob of few pixels is coarse (its error shrinks with the
  square root of its pixel count, a pixel being z / f metres wide);
* ``spread^2`` and ``spread^2 / samples``: a corona whose inliers disagree (noise, flying
  pixels, a body covering part of it) gives a z of that uncertainty, the more so with few;
* ``edge^2``: blobs near the image border (distortion, a blob cut by the border), with
  ``edge = max(0, 1 - border_px / 40)``;
* ``z^2 / samples^2``: a corona of few valid depth pixels is a marker partly covered (a hand,
  the body behind it) or at a grazing angle, whose depth is off by a share of its distance: on
  the simulator's frames the inlier count ranks a marker's error better than any other cause
  (Spearman -0.6 within a depth band).

The expected squared error is a non-negative combination of these (plus a constant):
``E[e^2] = sum_k c_k f_k`` (m^2), fitted by non-negative least squares (:func:`fit`) on
simulated frames whose truth is known, with the tail (errors over 3 times the prediction)
trimmed round by round, then scaled so that the prediction ``100 sqrt(c . f)`` cm matches the
errors themselves.
:data:`FITTED` holds the shipped coefficients (docs/markers.md says how they were fitted: on
simulator seeds kept apart from the evaluation's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from fusionkit.frames import Intrinsics

__all__ = ["FEATURE_NAMES", "FITTED", "MarkerErrorModel", "fit", "marker_features"]

FEATURE_NAMES = (
    "const",
    "z2",
    "z4",
    "z2_per_area",
    "spread2",
    "spread2_per_sample",
    "edge2",
    "z2_per_sample2",
)

#: Coefficients (m^2 per feature unit) fitted on simulator seeds 100-103, 5 s each, 16913
#: matched detections (``python -m fusionkit.evaluation.marker_detection --fit --seeds 100 101
#: 102 103 --duration 5``; docs/markers.md).
FITTED: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 4.514, 0.0, 0.003472)


def marker_features(
    z: np.ndarray,
    area: np.ndarray,
    samples: np.ndarray,
    spread: np.ndarray,
    border_px: np.ndarray,
    intr: Intrinsics | None = None,
) -> np.ndarray:
    """(M, 8) features of M candidates: z (m), blob area (px), corona inliers, corona spread
    (m), distance of the blob to the image border (px). ``intr`` is accepted for models that
    scale by the focal length (unused by these features)."""
    z = np.asarray(z, float)
    area = np.maximum(np.asarray(area, float), 1.0)
    samples = np.maximum(np.asarray(samples, float), 1.0)
    spread = np.asarray(spread, float)
    spread = np.where(np.isfinite(spread), spread, 0.0)
    edge = np.clip(1.0 - np.asarray(border_px, float) / 40.0, 0.0, 1.0)
    s2 = spread * spread
    z2 = z * z
    return np.column_stack(
        [np.ones_like(z), z2, z2 * z2, z2 / area, s2, s2 / samples, edge * edge, z2 / samples**2]
    )


@dataclass(frozen=True)
class MarkerErrorModel:
    """``predict_cm(features) = 100 sqrt(features @ coef)``; coef: (8,) non-negative."""

    coef: tuple[float, ...] = FITTED

    def __post_init__(self) -> None:
        if len(self.coef) != len(FEATURE_NAMES) or min(self.coef) < 0:
            raise ValueError(f"coef: need {len(FEATURE_NAMES)} non-negative coefficients")

    def predict_cm(self, features: np.ndarray) -> np.ndarray:
        """(M,) predicted errors in cm of the features (M, 8)."""
        if len(features) == 0:
            return np.zeros(0)
        return 100.0 * np.sqrt(np.maximum(features @ np.asarray(self.coef), 0.0))


def fit(
    features: np.ndarray, errors_m: np.ndarray, trim: float = 3.0, rounds: int = 5
) -> MarkerErrorModel:
    """Fit the coefficients on N observations: features (N, 8), true errors (N,) m (the
    distance from each candidate to its true marker), by NNLS on the squared errors.

    Robust to the tail: a candidate whose error is over ``trim`` times the model's RMS
    prediction (a flying pixel, a blob merged with a stray reflection: what the fusion's
    outlier rule leaves out) is left out of the next round's fit, for ``rounds`` rounds, so
    those few do not set the coefficients (on the shipped data it moved them little; the
    inlier-count feature is what sharpened the near/far contrast)."""
    if len(features) < len(FEATURE_NAMES):
        raise ValueError(f"fit: need at least {len(FEATURE_NAMES)} observations")
    F = np.asarray(features, float)
    e = np.asarray(errors_m, float)
    # scale the columns to unit RMS so NNLS is well conditioned, then undo the scaling
    scale = np.sqrt(np.mean(F**2, axis=0))
    scale[scale == 0] = 1.0
    core = np.ones(len(e), bool)
    for _ in range(max(rounds, 1)):
        coef, _ = nnls(F[core] / scale, e[core] ** 2)
        coef = coef / scale
        # rms prediction: sqrt(E[e^2]); the core is within trim of it
        rms = np.sqrt(np.maximum(F @ coef, 0.0))
        kept = e <= trim * rms
        if kept.sum() < len(FEATURE_NAMES) or np.array_equal(kept, core):
            break
        core = kept
    # the mean square fits the RMS; scale the prediction p to the errors themselves: the
    # least-squares k of e ~ k p over the core, i.e. coef * k^2 (p grows as sqrt(coef))
    p = np.sqrt(np.maximum(F[core] @ coef, 0.0))
    k = float(e[core] @ p / max(p @ p, 1e-300))
    return MarkerErrorModel(tuple(float(c) for c in coef * k * k))
