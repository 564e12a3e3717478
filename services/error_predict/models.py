"""Where error-predict finds its models, and the one-at-a-time validated swap."""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fusionkit.errormodel.onnx_model import ErrorModel, ModelRefused, load_error_model

#: Uploaded models above this size are refused before validation.
MAX_MODEL_BYTES = 64 * 1024 * 1024


def default_models_dir() -> Path:
    """``./models`` when it exists, else the checkout's ``models/`` beside ``shared/``."""
    here = Path.cwd() / "models"
    if here.is_dir():
        return here
    import fusionkit

    return Path(fusionkit.__file__).resolve().parents[2] / "models"


def resolve_model_path(models_dir: Path, name: str) -> Path:
    """The model file ``name`` inside ``models_dir``; refuses paths that leave it."""
    root = models_dir.resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise ModelRefused(f"model path {name!r} leaves the models directory {root}")
    if not path.is_file():
        raise ModelRefused(f"no model file {name!r} in {root}")
    return path


@dataclass(frozen=True)
class Candidate:
    """A model offered for serving: its bytes and a name for messages and logs."""

    data: bytes
    source: str

    @property
    def label(self) -> str:
        return f"{self.source} (sha256 {hashlib.sha256(self.data).hexdigest()[:12]})"


def read_candidate(models_dir: Path, name: str) -> Candidate:
    path = resolve_model_path(models_dir, name)
    size = path.stat().st_size
    if size > MAX_MODEL_BYTES:
        raise ModelRefused(f"{path}: {size} bytes, over the limit of {MAX_MODEL_BYTES}")
    return Candidate(path.read_bytes(), str(path))


@dataclass(frozen=True)
class Serving:
    """A model and its description, replaced together so a frame never sees a mix."""

    model: ErrorModel
    info: object  # the ModelInfoMsg the service answers with


class ModelSlot:
    """What is being served. Frames read ``slot.current`` once each; a swap replaces it whole.

    ``swap`` validates off the event loop (``load_error_model`` in a worker thread) and
    serialises swaps (onnxruntime sessions are built one at a time).
    """

    def __init__(self, current: Serving, describe: Callable[[ErrorModel], object]):
        self.current = current
        self._describe = describe
        self._lock = asyncio.Lock()

    async def swap(self, candidate: Candidate) -> Serving:
        """Serve ``candidate``; ModelRefused (the old model stays) if it does not validate."""
        if len(candidate.data) > MAX_MODEL_BYTES:
            raise ModelRefused(f"{len(candidate.data)} bytes, over the limit of {MAX_MODEL_BYTES}")
        async with self._lock:
            model = await asyncio.to_thread(load_candidate, candidate)
            # One assignment, between two frames: the loop runs one thing at a time.
            self.current = Serving(model, self._describe(model))
            return self.current


def load_candidate(candidate: Candidate) -> ErrorModel:
    """Validate and load (any thread; never touches a live session)."""
    return load_error_model(candidate.data, source=candidate.source)


def models_dir_from(option: str | None) -> Path:
    """The models directory from ``--models-dir`` or ``FUSIONKIT_MODELS_DIR``, or the default."""
    return Path(option) if option else default_models_dir()
