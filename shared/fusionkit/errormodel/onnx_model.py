"""The joint error model as an ONNX file: export, validation before use, and prediction.

The paper ("Heuristics: Error Influencing Factors", "Linear Regression Models", "Non-Linear
Boosting Model") predicts the tracking error of each joint from heuristic features; the fusion
then trusts a joint the less, the larger its predicted error. Models are trained in Python
(lightgbm, scikit-learn) and served from ONNX files with onnxruntime, so a service needs neither
library and a model can be swapped while the mesh runs.

File contract (schema 1):

* one input ``features``, float32 ``[N, 10]`` with a dynamic batch ``N``: one row per joint per
  body, columns in the order of ``fusionkit.heuristics.FEATURES``;
* one output, float32 ``[N, 1]``: the predicted joint error in cm;
* metadata (``ModelProto.metadata_props``, JSON where structured): ``fusionkit.schema`` "1",
  ``fusionkit.feature_names``, ``fusionkit.joint_set`` (the 25 Kinect v2 joint names),
  ``fusionkit.units`` "cm", ``fusionkit.model_kind``, ``fusionkit.model_name``,
  ``fusionkit.model_version``, ``fusionkit.training``, ``fusionkit.metrics``, and the golden probe
  ``fusionkit.probe_x`` / ``fusionkit.probe_y`` (rows and what the *native* model predicted for
  them; it catches a wrong feature order, a missing link function or an altered file).

:func:`load_error_model` checks all of this, in the order of the ONNX notes (§2), on a session of
its own, and raises :class:`ModelRefused` saying what is wrong. It never touches a live model, so
a service may run it in a worker thread (``asyncio.to_thread``) and then swap a reference.

The code is in three parts, and this module is their one public surface: :mod:`.contract`
(the names above, the metadata classes and the errors), :mod:`.export` (onnxmltools for
LightGBM, skl2onnx for the GLM pipelines; those and lightgbm / sklearn are imported only when
exporting, so serving needs just onnx and onnxruntime) and :mod:`.loader` (the validation and
the validated :class:`ErrorModel`).
"""

from __future__ import annotations

from fusionkit.errormodel import contract, export, loader
from fusionkit.errormodel.contract import *  # noqa: F403

# bench_rating times the loader's steps one by one with the private helpers below, and the
# tests read the metadata keys: those are re-exported too.
from fusionkit.errormodel.contract import (  # noqa: F401
    _BATCH_SIZES,
    K_VERSION,
    _close,
    _edge_rows,
    _features,
    _session,
)
from fusionkit.errormodel.export import *  # noqa: F403
from fusionkit.errormodel.loader import *  # noqa: F403
from fusionkit.errormodel.loader import (  # noqa: F401
    _check_metadata,
    _check_signature,
    _require_finite,
    _runner,
    _validate,
)

#: The public names: each part's own surface.
__all__ = [*contract.__all__, *export.__all__, *loader.__all__]
