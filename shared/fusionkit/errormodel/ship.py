"""Export trained error models to ONNX files with their metadata, write the model card, and
ship them (replace the models in ``models/``).

``fusionkit train`` ends in :func:`export_models`: the models refitted on the whole study are
converted (the boosting model with onnxmltools, the linear models with skl2onnx), checked
against the native models on held-out rows, and written atomically with the cross-validated
metrics, the training description and a golden probe inside (``fusionkit.errormodel.onnx_model``)
into a folder the user chose, never into the shipped ``models/``. ``fusionkit model ship`` is
:func:`ship_models`, the one way to replace the shipped files: each is validated by the loader
first, and nothing is replaced unless all pass.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from fusionkit.atomic import write_atomic
from fusionkit.errormodel.onnx_model import (
    ModelMeta,
    ModelRefused,
    export_boosting,
    export_sklearn,
    load_error_model,
    save_model,
    verify_export,
)
from fusionkit.skeleton import JOINT_COUNT, JOINT_GROUPS, JOINT_NAMES

__all__ = [
    "SHIPPED_KINDS",
    "SHIPPED_FILES",
    "MODEL_CARD",
    "export_models",
    "model_card",
    "ship_models",
]

#: The models shipped in models/: the default (boosting) and the paper's linear alternative.
SHIPPED_KINDS = ("boosting", "gamma")
#: Their file names (what export_models writes and ship_models accepts) -> the kind inside.
SHIPPED_FILES = {f"error-{kind}.onnx": kind for kind in SHIPPED_KINDS}
#: The model card beside them.
MODEL_CARD = "README.md"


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
        path = save_model(proto, out / f"error-{kind}.onnx")  # a SHIPPED_FILES name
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
        "`fusionkit train --out DIR` writes new models elsewhere (out/models by default); only",
        "`fusionkit model ship DIR` replaces these files, after validating every one of them.",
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
            found = [per.get(JOINT_NAMES[j]) for j in joints]
            vals = [v for v in found if v is not None]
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


def _ship_sources(source: Path) -> list[Path]:
    """The model files at ``source`` (a folder of them, or one file), names checked."""
    if source.is_dir():
        files = sorted(source.glob("*.onnx"))
        if not files:
            raise ValueError(f"{source}: no .onnx model files to ship")
    elif source.is_file():
        files = [source]
    else:
        raise ValueError(f"{source}: no such file or folder")
    for f in files:
        if f.name not in SHIPPED_FILES:
            raise ValueError(
                f"{f}: not a shipped model name; ship {' or '.join(SHIPPED_FILES)} "
                "(the names `fusionkit train --out` writes)"
            )
    return files


def ship_models(source: str | Path, models_dir: str | Path) -> list[dict]:
    """Replace the shipped models in ``models_dir`` with those at ``source``.

    source: the folder ``fusionkit train --out`` wrote (its ``error-{kind}.onnx`` files, and
    its model card README.md, which replaces the shipped card), or one such file (the card is
    then left as it is). Every file is first validated by the loader
    (:func:`~fusionkit.errormodel.onnx_model.load_error_model`: the file contract, its golden
    probe, the edge rows) and must hold the kind its name says; nothing is replaced unless all
    pass (:class:`ModelRefused` or ``ValueError`` otherwise). Then each file is written with
    :func:`~fusionkit.atomic.write_atomic`, so error-predict or a reader never sees half a model.
    Returns, per file shipped: path, kind, version, sha256 and the replaced file's sha256 (None
    when there was none); the card, when shipped, as a last row of kind "card".
    """
    source, models_dir = Path(source), Path(models_dir)
    folder = source if source.is_dir() else source.parent
    if folder.resolve() == models_dir.resolve():
        raise ValueError(f"{source} is already in the shipped models folder {models_dir}")
    checked = []
    for f in _ship_sources(source):
        data = f.read_bytes()
        model = load_error_model(data, source=str(f))
        if model.info.kind != SHIPPED_FILES[f.name]:
            raise ModelRefused(f"named {f.name} but holds a {model.info.kind} model", source=str(f))
        checked.append((f.name, data, model.info))
    card = source / MODEL_CARD if source.is_dir() else None
    card_text = card.read_bytes() if card is not None and card.is_file() else None
    shipped = []
    for name, data, info in checked:
        target = models_dir / name
        before = hashlib.sha256(target.read_bytes()).hexdigest() if target.is_file() else None
        write_atomic(target, data)
        shipped.append(
            {
                "path": str(target),
                "kind": info.kind,
                "version": info.version,
                "sha256": info.sha256,
                "replaced_sha256": before,
            }
        )
    if card_text is not None:
        path = write_atomic(models_dir / MODEL_CARD, card_text)
        digest = hashlib.sha256(card_text).hexdigest()
        shipped.append(
            {
                "path": str(path),
                "kind": "card",
                "version": "",
                "sha256": digest,
                "replaced_sha256": None,
            }
        )
    return shipped
