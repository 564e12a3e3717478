"""Rating body frames with an error model: the one code path error-predict and the offline
evaluators share (heuristics of each body -> the ONNX model -> predicted error per joint)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionkit.errormodel.onnx_model import ErrorModel, load_error_model_file
from fusionkit.frames import BodyFrame
from fusionkit.heuristics import HeuristicsTracker
from fusionkit.skeleton import JOINT_COUNT

__all__ = ["DEFAULT_MODEL", "default_models_dir", "load_default_model", "rate_frame"]

#: The model file served by default, in the models directory.
DEFAULT_MODEL = "error-boosting.onnx"


def default_models_dir() -> Path:
    """The shipped models, wherever the current directory is: ``fusionkit/data/models``.

    In the source tree that is a link to the checkout's ``models/`` (so an editable install
    reads them there); a wheel (``pip install .``, the Docker image) carries a copy of them as
    package data. Where links are not checked out (core.symlinks false), the checkout's
    ``models/`` beside ``shared/``. Only ``fusionkit model ship`` writes into this folder.
    """
    package = Path(__file__).resolve().parents[1]
    shipped = package / "data" / "models"
    if shipped.is_dir():
        return shipped.resolve()
    return package.parents[1] / "models"


def load_default_model() -> ErrorModel:
    """The shipped default model (models/error-boosting.onnx), validated."""
    return load_error_model_file(default_models_dir() / DEFAULT_MODEL)


def rate_frame(tracker: HeuristicsTracker, model: ErrorModel, frame: BodyFrame) -> np.ndarray:
    """Predicted error (cm) per joint of every body of ``frame``: (B, 25)."""
    features = tracker.features(frame)
    if not len(features):
        return np.zeros((0, JOINT_COUNT))
    return model.predict(features).reshape(len(frame.bodies), JOINT_COUNT)
