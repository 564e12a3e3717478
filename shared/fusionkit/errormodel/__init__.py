"""The joint error model (paper: "Heuristics: Error Influencing Factors"): features -> cm.

``onnx_model`` holds the ONNX file contract, export, validation and runtime; it is imported on
first use of one of its names, so ``fusionkit.errormodel.dataset`` / ``train`` load without
onnxruntime.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .onnx_model import (
        MODEL_KINDS,
        SCHEMA_VERSION,
        TOLERANCE,
        ErrorModel,
        ExportError,
        ModelInfo,
        ModelMeta,
        ModelRefused,
        embed_metadata,
        export_boosting,
        export_sklearn,
        load_error_model,
        load_error_model_file,
        save_model,
        verify_export,
    )

__all__ = [
    "SCHEMA_VERSION",
    "MODEL_KINDS",
    "TOLERANCE",
    "ModelMeta",
    "ModelInfo",
    "ModelRefused",
    "ExportError",
    "ErrorModel",
    "export_boosting",
    "export_sklearn",
    "embed_metadata",
    "verify_export",
    "save_model",
    "load_error_model",
    "load_error_model_file",
]

_ONNX_API = frozenset(__all__)


def __getattr__(name: str):
    if name in _ONNX_API:
        from . import onnx_model

        return getattr(onnx_model, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
