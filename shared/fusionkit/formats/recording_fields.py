"""Field validation of the recording's JSON objects, and the SensorInfo / Intrinsics codecs.

A validator raises `_FieldError` naming the dotted field; the reader turns it into a
`RecordingError` with the file and line, and the mesh's messages reuse the sensor codecs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fusionkit.frames import Intrinsics, SensorInfo
from fusionkit.skeleton import JOINT_COUNT


class _FieldError(ValueError):
    """A value failed validation; ``field`` is its dotted path inside the JSON object."""

    def __init__(self, field: str, msg: str):
        self.field = field
        self.msg = msg
        super().__init__(f"{field}: {msg}")


def _get(d: Mapping, key: str, where: str) -> Any:
    if not isinstance(d, Mapping):
        raise _FieldError(where or "record", f"expected an object, got {type(d).__name__}")
    try:
        return d[key]
    except KeyError:
        raise _FieldError(_join(where, key), "missing") from None


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _int(v: Any, name: str, lo: int | None = None, hi: int | None = None) -> int:
    if type(v) is not int:  # excludes bool and float
        raise _FieldError(name, f"expected an integer, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        allowed = f">= {lo}" if hi is None else f"<= {hi}" if lo is None else f"in {lo}..{hi}"
        raise _FieldError(name, f"must be {allowed}, got {v}")
    return v


def _opt_int(d: Mapping, key: str) -> int | None:
    """An optional integer field: None when absent or null."""
    v = d.get(key)
    return None if v is None else _int(v, key)


def _float(v: Any, name: str) -> float:
    if type(v) not in (int, float):
        raise _FieldError(name, f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise _FieldError(name, f"non-finite number {v!r}")
    return float(v)


def _str(v: Any, name: str) -> str:
    if not isinstance(v, str):
        raise _FieldError(name, f"expected a string, got {v!r}")
    return v


def _array(v: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` from nested JSON lists (-1 = any length)."""
    if not isinstance(v, list):
        raise _FieldError(name, f"expected an array of shape {_shape_str(shape)}, got {v!r:.40}")
    if len(v) == 0 and shape[0] in (0, -1):
        return np.zeros((0, *shape[1:]), dtype=np.float64)
    try:
        a = np.asarray(v)
    except (ValueError, TypeError, OverflowError):
        raise _FieldError(name, f"expected shape {_shape_str(shape)}, got a ragged array") from None
    if a.dtype.kind not in "iuf":
        raise _FieldError(name, "expected numbers only (no strings, booleans or nulls)")
    if a.ndim != len(shape) or any(e not in (-1, g) for e, g in zip(shape, a.shape, strict=True)):
        raise _FieldError(name, f"expected shape {_shape_str(shape)}, got {a.shape}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise _FieldError(name, "contains non-finite numbers")
    return a


def _shape_str(shape: tuple[int, ...]) -> str:
    dims = ["N" if s == -1 else str(s) for s in shape]
    return f"({dims[0]},)" if len(dims) == 1 else "(" + ", ".join(dims) + ")"


def _states(v: Any, name: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != JOINT_COUNT:
        n = len(v) if isinstance(v, list) else type(v).__name__
        raise _FieldError(name, f"expected {JOINT_COUNT} tracking states, got {n}")
    for j, s in enumerate(v):
        if type(s) is not int or not 0 <= s <= 2:
            raise _FieldError(f"{name}[{j}]", f"tracking state must be an integer 0..2, got {s!r}")
    return np.asarray(v, dtype=np.int8)


def intrinsics_to_dict(intr: Intrinsics) -> dict:
    """Intrinsics -> a JSON-ready dict (pixels; ``dist`` = OpenCV k1, k2, p1, p2, k3)."""
    return {
        "fx": float(intr.fx),
        "fy": float(intr.fy),
        "cx": float(intr.cx),
        "cy": float(intr.cy),
        "dist": [float(k) for k in intr.dist],
        "width": int(intr.width),
        "height": int(intr.height),
    }


def intrinsics_from_dict(d: Mapping, where: str = "intrinsics") -> Intrinsics:
    """Inverse of :func:`intrinsics_to_dict`; raises ValueError naming the bad field."""
    vals = {k: _float(_get(d, k, where), _join(where, k)) for k in ("fx", "fy", "cx", "cy")}
    for k in ("fx", "fy"):
        if vals[k] <= 0:
            raise _FieldError(_join(where, k), f"focal length must be positive, got {vals[k]}")
    dist = _array(_get(d, "dist", where), (5,), _join(where, "dist"))
    width = _int(_get(d, "width", where), _join(where, "width"), lo=1)
    height = _int(_get(d, "height", where), _join(where, "height"), lo=1)
    k1, k2, p1, p2, k3 = (float(k) for k in dist)  # shape (5,), checked by _array
    return Intrinsics(**vals, dist=(k1, k2, p1, p2, k3), width=width, height=height)


def sensor_info_to_dict(info: SensorInfo) -> dict:
    """SensorInfo -> a JSON-ready dict. ``extra`` must itself be JSON-serialisable."""
    return {
        "sensor_id": info.sensor_id,
        "serial": info.serial,
        "intrinsics": intrinsics_to_dict(info.intrinsics),
        "fps": float(info.fps),
        "source": info.source,
        "extra": dict(info.extra),
    }


def sensor_info_from_dict(d: Mapping, where: str = "sensor") -> SensorInfo:
    """Inverse of :func:`sensor_info_to_dict`; raises ValueError naming the bad field.

    ``source`` and ``extra`` may be absent (defaults ``"sim"`` and ``{}``).
    """
    sensor_id = _str(_get(d, "sensor_id", where), _join(where, "sensor_id"))
    if not sensor_id:
        raise _FieldError(_join(where, "sensor_id"), "must not be empty")
    serial = _str(_get(d, "serial", where), _join(where, "serial"))
    intr = intrinsics_from_dict(_get(d, "intrinsics", where), _join(where, "intrinsics"))
    fps = _float(_get(d, "fps", where), _join(where, "fps"))
    if fps <= 0:
        raise _FieldError(_join(where, "fps"), f"must be positive, got {fps}")
    source = _str(d.get("source", "sim"), _join(where, "source"))
    extra = d.get("extra", {})
    if not isinstance(extra, dict):
        raise _FieldError(_join(where, "extra"), f"expected an object, got {extra!r:.40}")
    return SensorInfo(sensor_id, serial, intr, fps=fps, source=source, extra=dict(extra))
