"""Single-sensor marker detection against the simulator's truth, and the marker error model's fit.

:func:`detection_study` runs the marker rig (:class:`fusionkit.sim.marker_rig.MarkerRigSim`)
and the marker core (:func:`fusionkit.markers.detect.detect_markers`) on every frame of every
sensor, as the marker-extract service does, and matches each candidate to the nearest true
marker centre in that sensor's camera space (within ``match_m``): a match is a detection with
a true error, anything else a false positive (a stray reflection, an emitter, a merged blob).
A marker counts as visible when at least half its disc is in view and uncovered.

:func:`fit_error_model` fits :mod:`fusionkit.markers.error_model` on the matched detections of
seeds kept apart from the evaluation's (the shipped coefficients: seeds 100-103)::

    python -m fusionkit.evaluation.marker_detection --fit --seeds 100 101 102 103
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import numpy as np

from fusionkit.markers.detect import DetectParams, detect_markers
from fusionkit.markers.error_model import FEATURE_NAMES, MarkerErrorModel, fit
from fusionkit.markers.mask import MaskLearner, keep_image
from fusionkit.sim.marker_rig import MarkerRigSim, default_scene
from fusionkit.sim.rig import default_rig

__all__ = ["DetectionStudy", "detection_study", "fit_error_model"]


@dataclass
class DetectionStudy:
    """Matched detections (N,): true error (m), predicted error (cm), z (m), features (N, 7);
    per-sensor counts of visible markers, detections and false positives."""

    errors_m: list[float] = field(default_factory=list)
    predicted_cm: list[float] = field(default_factory=list)
    z_m: list[float] = field(default_factory=list)
    features: list[np.ndarray] = field(default_factory=list)
    visible: int = 0
    found: int = 0
    false_positives: int = 0
    frames: int = 0

    @property
    def recall(self) -> float:
        return self.found / self.visible if self.visible else float("nan")

    @property
    def precision(self) -> float:
        n = self.found + self.false_positives
        return self.found / n if n else float("nan")

    def summary(self) -> dict:
        e = np.asarray(self.errors_m) * 100
        z, pred = np.asarray(self.z_m), np.asarray(self.predicted_cm)
        by_z = {}
        for lo in (0.5, 1.5, 2.5, 3.5):
            sel = (z >= lo) & (z < lo + 1.0)
            if sel.any():
                by_z[f"{lo:.1f}-{lo + 1:.1f} m"] = round(float(e[sel].mean()), 3)
        corr = float(np.corrcoef(pred, e)[0, 1]) if len(e) > 2 else float("nan")
        return {
            "frames": self.frames,
            "visible": self.visible,
            "recall": round(self.recall, 4),
            "precision": round(self.precision, 4),
            "false_positives": self.false_positives,
            "error_mean_cm": round(float(e.mean()), 3) if len(e) else None,
            "error_median_cm": round(float(np.median(e)), 3) if len(e) else None,
            "error_p95_cm": round(float(np.percentile(e, 95)), 3) if len(e) else None,
            "error_mean_cm_by_depth": by_z,
            "predicted_mean_cm": round(float(pred.mean()), 3) if len(pred) else None,
            "predicted_vs_true_r": round(corr, 3),
            "predicted_offset_mean_cm": round(float(np.abs(pred - e).mean()), 3)
            if len(e)
            else None,
        }


def detection_study(
    seed: int,
    duration_s: float = 10.0,
    n_sensors: int = 4,
    n_people: int = 2,
    mask_frames: int = 10,
    params: DetectParams | None = None,
    model: MarkerErrorModel | None = None,
    match_m: float = 0.05,
) -> DetectionStudy:
    """Run ``duration_s`` of the marker rig of ``seed``. The first ``mask_frames`` frames of
    each sensor are rendered without props or people (the room's strays only) and teach the
    automatic mask; 0: no mask."""
    spec = default_rig(n_sensors, n_people, seed=seed)
    study = DetectionStudy()
    keeps: dict[str, np.ndarray | None] = {s.sensor_id: None for s in spec.sensors}
    if mask_frames:
        empty = MarkerRigSim(spec, default_scene(n_people, seed))
        for i, s in enumerate(spec.sensors):
            learner = MaskLearner((s.intrinsics.height, s.intrinsics.width))
            for _ in range(mask_frames):  # the static reflectors alone, no one in the room
                learner.add(empty.imagers[i].render(_cam(empty, i))[0])
            keeps[s.sensor_id] = keep_image(learner.hits.shape, learned=learner.mask())
    sim = MarkerRigSim(spec, default_scene(n_people, seed))
    for chunk, _done in sim.walk(duration_s):
        for s in spec.sensors:
            cam, vis = chunk.markers_cam[s.sensor_id], chunk.visible[s.sensor_id]
            for k, frame in enumerate(chunk.frames[s.sensor_id]):
                ir, depth = frame.images()
                found = detect_markers(ir, depth, s.intrinsics, params, keeps[s.sensor_id], model)
                _score(study, found, cam[k], vis[k] >= 0.5, match_m)
    return study


def _cam(sim: MarkerRigSim, i: int) -> np.ndarray:
    """Sensor i's static reflectors (world, with diameters) in its camera space."""
    w2c = sim.imagers[i].world2cam
    st = sim.static[i]
    return np.column_stack([st[:, :3] @ w2c.rotation.T + w2c.translation, st[:, 3]])


def _score(study: DetectionStudy, found, truth_cam: np.ndarray, visible: np.ndarray, match_m):
    study.frames += 1
    study.visible += int(visible.sum())
    taken = np.zeros(len(truth_cam), bool)
    for m in range(len(found)):
        d = np.linalg.norm(truth_cam - found.positions[m], axis=1)
        d[taken] = np.inf
        j = int(np.argmin(d)) if len(d) else -1
        if j < 0 or d[j] > match_m:
            study.false_positives += 1
            continue
        taken[j] = True
        if visible[j]:
            study.found += 1
        study.errors_m.append(float(d[j]))
        study.predicted_cm.append(float(found.errors_cm[m]))
        study.z_m.append(float(found.positions[m][2]))
        study.features.append(found.features[m])


def fit_error_model(
    seeds: tuple[int, ...], duration_s: float = 10.0
) -> tuple[MarkerErrorModel, dict]:
    """Fit the marker error model on the matched detections of ``seeds``; returns the model
    and a summary (observations, coefficients, the fit's mean absolute offset in cm)."""
    feats, errs = [], []
    for seed in seeds:
        st = detection_study(seed, duration_s)
        feats.extend(st.features)
        errs.extend(st.errors_m)
    F, e = np.asarray(feats), np.asarray(errs)
    model = fit(F, e)
    offset = np.abs(model.predict_cm(F) - e * 100).mean()
    return model, {
        "observations": len(e),
        "coef": dict(zip(FEATURE_NAMES, model.coef, strict=True)),
        "mean_abs_offset_cm": float(offset),
        "mean_error_cm": float(e.mean() * 100),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fusionkit.evaluation.marker_detection")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--fit", action="store_true", help="fit the error model on the seeds")
    ap.add_argument("--no-mask", action="store_true", help="no automatic mask")
    args = ap.parse_args(argv)
    if args.fit:
        model, info = fit_error_model(tuple(args.seeds), args.duration)
        print(info)
        print("FITTED =", tuple(float(f"{c:.4g}") for c in model.coef))
        return 0
    for seed in args.seeds:
        study = detection_study(seed, args.duration, mask_frames=0 if args.no_mask else 10)
        print(seed, study.summary())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
