"""The model error-predict serves, kept across restarts (issue 17: a restarted service went
back to its start-time model silently after a swap).

Every accepted swap writes the served model's bytes, atomically, to
``{state dir}/error-predict-{instance}.onnx`` (``fusionkit.mesh.config.state_dir``:
``$FUSIONKIT_STATE_DIR``, else ``$XDG_STATE_HOME/fusionkit``, else
``~/.local/state/fusionkit``), with what it was on a line of ``.source`` beside it. At start a
saved model is served instead of ``--model``, and said in the log; one that no longer
validates is moved aside (``.onnx.refused``), said, and ``--model`` is served. To go back to the
configured model: swap to it (``fusionkit model swap error-boosting.onnx``), or delete the
file.
"""

from __future__ import annotations

import os
from pathlib import Path

from fusionkit.atomic import free_name, remove_leftovers, write_atomic
from fusionkit.errormodel.onnx_model import ModelRefused
from fusionkit.mesh.config import state_dir
from fusionkit.mesh.keys import validate_id

from .models import MAX_MODEL_BYTES, Candidate

__all__ = ["active_model_file", "save_active", "saved_active", "set_aside"]


def active_model_file(instance: str) -> Path:
    """Where instance ``instance`` keeps the model it serves (its id checked: a path chunk)."""
    validate_id("instance", instance)
    return state_dir(os.environ) / f"error-predict-{instance}.onnx"


def save_active(path: Path, candidate: Candidate) -> None:
    """Keep ``candidate`` (just accepted) as the model to serve after a restart."""
    write_atomic(path, candidate.data)
    write_atomic(path.with_suffix(".source"), candidate.label.encode()[:400] + b"\n")


def saved_active(path: Path) -> Candidate | None:
    """The saved model as a candidate, or None when there is none; ModelRefused when the file
    is there but cannot be what was saved (too large). Called at start: the temporary files
    of a save cut short by a kill are deleted first."""
    for leftover in (path, path.with_suffix(".source")):
        remove_leftovers(leftover)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return None
    if size > MAX_MODEL_BYTES:
        raise ModelRefused(f"{path}: {size} bytes, over the limit of {MAX_MODEL_BYTES}")
    try:
        source = path.with_suffix(".source").read_text(errors="replace").strip()
    except FileNotFoundError:
        source = "a model of an earlier run"
    return Candidate(path.read_bytes(), f"{path} (saved at a swap: {source[:200]})")


def set_aside(path: Path) -> Path:
    """Move a saved model that was refused out of the way (never deleted): ``NAME.onnx.refused``
    (``-2``, ``-3``, ... beside an earlier one)."""
    aside = free_name(path.with_suffix(".onnx.refused"))
    os.replace(path, aside)
    return aside
