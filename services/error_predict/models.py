"""Where error-predict finds its models, and the one-at-a-time validated swap."""

from __future__ import annotations

import asyncio
import hashlib
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from fusionkit.errormodel.onnx_model import (
    ErrorModel,
    ModelRefused,
    check_onnx,
    load_error_model,
)
from fusionkit.errormodel.rating import default_models_dir

#: Uploaded models above this size are refused before validation.
MAX_MODEL_BYTES = 64 * 1024 * 1024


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

    ``swap`` validates without stalling the event loop: the ONNX parse and checker (which hold
    the GIL ~10 ms per MB) run in a child process, the onnxruntime session and the numeric
    checks in a worker thread, with a short GIL switch interval so the loop gets its turns
    (docs/benchmarks.md, "swap stall"). Swaps are serialised: onnxruntime sessions are built
    one at a time.
    """

    def __init__(self, current: Serving, describe: Callable[[ErrorModel], object]):
        self.current = current
        self._describe = describe
        self._lock = asyncio.Lock()
        self._checker: ProcessPoolExecutor | None = None

    async def swap(self, candidate: Candidate) -> Serving:
        """Serve ``candidate``; ModelRefused (the old model stays) if it does not validate."""
        if len(candidate.data) > MAX_MODEL_BYTES:
            raise ModelRefused(f"{len(candidate.data)} bytes, over the limit of {MAX_MODEL_BYTES}")
        async with self._lock:
            if self._checker is None:  # spawn, not fork: this process runs Zenoh's threads
                self._checker = ProcessPoolExecutor(1, mp_context=get_context("spawn"))
            loop = asyncio.get_running_loop()
            why = await loop.run_in_executor(self._checker, check_onnx, candidate.data)
            if why is not None:
                raise ModelRefused(why)
            interval = sys.getswitchinterval()
            sys.setswitchinterval(0.001)
            try:
                model = await asyncio.to_thread(load_candidate, candidate, True)
            finally:
                sys.setswitchinterval(interval)
            # One assignment, between two frames: the loop runs one thing at a time.
            self.current = Serving(model, self._describe(model))
            return self.current

    def close(self) -> None:
        if self._checker is not None:
            self._checker.shutdown(wait=False, cancel_futures=True)
            self._checker = None


def load_candidate(candidate: Candidate, checked: bool = False) -> ErrorModel:
    """Validate and load (any thread; never touches a live session)."""
    return load_error_model(candidate.data, source=candidate.source, checked=checked)


def models_dir_from(option: str | None) -> Path:
    """The models directory from ``--models-dir`` or ``FUSIONKIT_MODELS_DIR``, or the shipped
    models (``default_models_dir``: the same whatever the current directory)."""
    return Path(option) if option else default_models_dir()
