"""Export trained error models to ONNX files with their metadata, and write the model card.

``fusionkit train`` ends here: the models refitted on the whole study are converted (the
boosting model with onnxmltools, the linear models with skl2onnx), checked against the native
models on held-out rows, and written atomically with the cross-validated metrics, the training
description and a golden probe inside (``fusionkit.errormodel.onnx_model``).
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from fusionkit.errormodel.onnx_model import (
    ModelMeta,
    export_boosting,
    export_sklearn,
    load_error_model,
    save_model,
    verify_export,
)
from fusionkit.skeleton import JOINT_COUNT, JOINT_GROUPS, JOINT_NAMES

__all__ = ["SHIPPED_KINDS", "export_models", "model_card"]

#: The models shipped in models/: the default (boosting) and the paper's linear alternative.
SHIPPED_KINDS = ("boosting", "gamma")


def _probe(X: np.ndarray, joint: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """25 golden rows: one real study row per joint (every joint id is exercised)."""
    rows = [rng.choice(np.flatnonzero(joint == j)) for j in range(JOINT_COUNT)]
    return X[np.array(rows)]


def _metrics(report: dict, kind: str) -> dict:
    m = report["models"][kind]
    return {
        "offset_cm": m["offset_cm"],
        "per_joint_offset_cm": m.get("per_joint_offset_cm"),
        "mean_error_cm": report["mean_error_cm"],
        "cv": "leave-one-participant-out",
    }


def export_models(
    result,
    out_dir: str | Path,
    *,
    kinds: Iterable[str] = SHIPPED_KINDS,
    version: str | None = None,
    held_out_rows: int = 5000,
) -> dict[str, dict]:
    """Write ``error-{kind}.onnx`` for each kind into ``out_dir``.

    result: a :class:`~fusionkit.errormodel.train.TrainingResult`. Returns per kind the path,
    the sha256 and the largest ONNX-vs-native difference on ``held_out_rows`` study rows
    (refused above 1e-4 by :func:`verify_export`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report, study = result.report, result.study
    seed = int(report.get("seed", 0))
    rng = np.random.default_rng(seed + 7)
    probe_x = _probe(study.X, study.joint, rng)
    rows = rng.choice(len(study.X), size=min(held_out_rows, len(study.X)), replace=False)
    version = version or f"{_dt.date.today():%Y.%m.%d}-seed{seed}"
    training = {
        "data": "simulated study (fusionkit.errormodel.dataset)",
        "dataset": report.get("dataset"),
        "config": report.get("config"),
        "seed": seed,
    }
    shipped: dict[str, dict] = {}
    for kind in kinds:
        native = result.models[kind]
        meta = ModelMeta(
            name=f"error-{kind}",
            kind=kind,
            version=version,
            training=training,
            metrics=_metrics(report, kind),
        )
        if kind == "boosting":
            proto = export_boosting(native, meta=meta, probe_x=probe_x)
        else:
            proto = export_sklearn(native, meta=meta, probe_x=probe_x)
        diff = verify_export(proto, native.predict, study.X[rows])
        path = save_model(proto, out / f"error-{kind}.onnx")
        info = load_error_model(path.read_bytes(), source=str(path)).info
        shipped[kind] = {
            "path": str(path),
            "sha256": info.sha256,
            "bytes": path.stat().st_size,
            "max_abs_diff_cm": float(diff),
            "version": version,
        }
    return shipped


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _dataset_text(d: dict) -> str:
    if not d:
        return ""
    return (
        f"Dataset: {len(d.get('participants', []))} simulated participants "
        f"({', '.join(d.get('participants', []))}) doing {len(d.get('motions', []))} motion types "
        f"({', '.join(d.get('motions', []))}), seen by {len(d.get('sensors', []))} sensors: "
        f"{d.get('minutes', 0):g} simulated minutes, {d.get('frames', 0):,} sensor frames, "
        f"{d.get('rows', 0):,} joint rows used for fitting (every {d.get('frame_stride', 1)}th "
        "frame)."
    )


def model_card(report: dict, shipped: dict[str, dict], command: str) -> str:
    """The models/README.md text: what the models are, how good, how made, where they fail."""
    paper = report.get("paper", {})
    lines = [
        "# Error models",
        "",
        "The joint error models error-predict serves: for every joint of every body frame, the",
        "predicted distance in cm between where the Kinect puts the joint and where it is,",
        "from the paper's 8 heuristics, the distance to the joint's left/right partner and the",
        "joint id (`fusionkit.heuristics.FEATURES`).",
        "",
        "| file | kind | sha256 | bytes |",
        "| --- | --- | --- | --- |",
    ]
    for kind, s in shipped.items():
        lines.append(
            f"| `{Path(s['path']).name}` | {kind} | `{s['sha256'][:12]}` | {s['bytes']:,} |"
        )
    lines += [
        "",
        "`error-boosting.onnx` is the default. Both files carry their metadata (feature names",
        "and order, joint set, units, kind, version, training description, cross-validated",
        "metrics) and a golden probe; error-predict refuses a file that does not reproduce its",
        "probe. `fusionkit model show` prints what is served; `fusionkit model swap FILE`",
        "changes it while tracking runs.",
        "",
        "## Evaluation",
        "",
        f"Made by `{command}` (about 5 minutes here). Cross-validation leaves one",
        "participant out at a time (nobody is in both the training and the test rows).",
        "Offset = mean |predicted - measured|",
        f"error in cm; the mean measured error is {report['mean_error_cm']:.2f} cm "
        f"(paper: {paper.get('mean_error_cm', 12)}).",
        "",
        "| model | offset (cm) | paper (cm) |",
        "| --- | --- | --- |",
    ]
    for kind in ("state_linear", "linear", "gamma", "boosting"):
        m = report["models"][kind]
        lines.append(
            f"| {kind} | {_fmt(m['offset_cm'])} | {_fmt(paper.get('offset_cm', {}).get(kind))} |"
        )
    lines += ["", "Per joint group (offset in cm):", ""]
    head = "| joints | " + " | ".join(("state_linear", "linear", "gamma", "boosting")) + " |"
    lines += [head, "| --- | --- | --- | --- | --- |"]
    for group, joints in JOINT_GROUPS.items():
        cells = []
        for kind in ("state_linear", "linear", "gamma", "boosting"):
            per = report["models"][kind].get("per_joint_offset_cm") or {}
            vals = [per.get(JOINT_NAMES[j]) for j in joints]
            vals = [v for v in vals if v is not None]
            cells.append(_fmt(float(np.mean(vals))) if vals else "—")
        lines.append(f"| {group} | " + " | ".join(cells) + " |")
    ranking = report.get("ranking_as_in_paper")
    lines += [
        "",
        f"Ranking as in the paper (state only worst, boosting best): {ranking}.",
        report.get("ranking_explanation", "") or "",
        "",
        "## How it was made",
        "",
        _dataset_text(report.get("dataset") or {}),
        "The full report (per joint, per state, the influence of each heuristic, PNGs) is",
        "written beside the `--json` file; docs/error-model.md explains the method.",
        "",
        "## Limits",
        "",
        "- Trained on the simulated rig (docs/simulator.md), not on a real Kinect: the errors it",
        "  predicts are the simulator's error causes. Retrain on real recordings with truth",
        "  (an optical system, as the paper did) before trusting its figures on hardware.",
        "- A skeleton the SDK mirrors (user facing away) is recognised by its feet pointing",
        "  against its torso (docs/error-model.md), but which joints it swaps and by how much",
        "  is only partly predictable: wrists and elbows keep the largest offsets.",
        "- The gamma model can predict very large errors far outside the training range",
        "  (its log link extrapolates); the boosting model saturates instead.",
        "",
    ]
    return "\n".join(lines)
