"""Each record type to and from its JSON object: rounding and checks on write, validation on
read (a `_FieldError` naming the field). The writer and the reader frame these objects as lines.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fusionkit.frames import Body, BodyFrame, TruthFrame
from fusionkit.geometry import RigidTransform
from fusionkit.skeleton import JOINT_COUNT

from .recording_fields import (
    _array,
    _FieldError,
    _float,
    _get,
    _int,
    _opt_int,
    _states,
    _str,
    sensor_info_from_dict,
)
from .recording_types import (
    _COUNTED_TYPES,
    _UINT64_MAX,
    FORMAT_NAME,
    FORMAT_VERSION,
    POSITION_DECIMALS,
    QUAT_DECIMALS,
    BodyRecord,
    RecordingHeader,
    SensorTruth,
    TruthExtrinsics,
)

# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def _round(a: np.ndarray, decimals: int) -> np.ndarray:
    r = np.round(np.asarray(a, dtype=np.float64), decimals)
    r += 0.0  # turn -0.0 into 0.0: same value, one byte shorter
    return r


def _check_finite(a: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values; a recording stores finite numbers")


def _encode_body(body: Body, where: str) -> dict:
    tid = body.tracking_id
    is_int = isinstance(tid, int | np.integer) and not isinstance(tid, bool)
    if not is_int or not 0 <= tid <= _UINT64_MAX:
        raise ValueError(f"{where}.tracking_id: expected an unsigned 64-bit integer, got {tid!r}")
    _check_finite(body.positions, f"{where}.positions")
    _check_finite(body.orientations, f"{where}.orientations")
    if np.any((body.states < 0) | (body.states > 2)):
        bad = body.states.tolist()
        raise ValueError(f"{where}.states: tracking states must be 0..2, got {bad}")
    return {
        "id": int(tid),
        "p": _round(body.positions, POSITION_DECIMALS),
        "s": body.states,
        "q": _round(body.orientations, QUAT_DECIMALS),
    }


def _encode_sensor_truth(sensor_id: str, st: SensorTruth) -> dict:
    if not isinstance(st, SensorTruth):
        raise TypeError(f"truth_extrinsics[{sensor_id!r}]: expected SensorTruth, got {st!r:.60}")
    d: dict[str, Any] = {"cam2world": st.cam2world.to_dict()}
    if st.offset_ns is not None:
        d["offset_ns"] = int(st.offset_ns)
    if st.drift_ppm is not None:
        if not math.isfinite(st.drift_ppm):
            raise ValueError(f"truth_extrinsics[{sensor_id!r}].drift_ppm: non-finite")
        d["drift_ppm"] = float(st.drift_ppm)
    if st.epoch_ns is not None:
        d["epoch_ns"] = int(st.epoch_ns)
    return d


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


def _decode_header(d: Mapping) -> RecordingHeader:
    fmt = _get(d, "format", "")
    if fmt != FORMAT_NAME:
        raise _FieldError("format", f"expected {FORMAT_NAME!r}, got {fmt!r}")
    version = _int(_get(d, "version", ""), "version")
    if version != FORMAT_VERSION:
        raise _FieldError(
            "version", f"unsupported version {version} (this reader reads {FORMAT_VERSION})"
        )
    created = _str(_get(d, "created_utc", ""), "created_utc")
    rig = _get(d, "rig", "")
    raw_sensors = _get(rig, "sensors", "rig")
    if not isinstance(raw_sensors, list):
        raise _FieldError("rig.sensors", f"expected an array, got {raw_sensors!r:.40}")
    sensors = tuple(
        sensor_info_from_dict(s, f"rig.sensors[{i}]") for i, s in enumerate(raw_sensors)
    )
    ids = [s.sensor_id for s in sensors]
    if len(set(ids)) != len(ids):
        raise _FieldError("rig.sensors", f"duplicate sensor ids in {ids}")
    description = _str(rig.get("description", ""), "rig.description")
    meta = d.get("meta", {})
    if not isinstance(meta, dict):
        raise _FieldError("meta", f"expected an object, got {meta!r:.40}")
    return RecordingHeader(version, created, sensors, description, meta)


def _decode_bodies(d: Mapping, sensor_ids: frozenset[str]) -> BodyRecord:
    sensor = _str(_get(d, "sensor", ""), "sensor")
    if sensor not in sensor_ids:
        raise _FieldError("sensor", f"{sensor!r} is not a sensor of the header's rig")
    seq = _int(_get(d, "seq", ""), "seq", lo=0)
    t_capture = _int(_get(d, "t_capture_ns", ""), "t_capture_ns")
    t_arrival = _opt_int(d, "t_arrival_ns")
    raw_bodies = _get(d, "bodies", "")
    if not isinstance(raw_bodies, list):
        raise _FieldError("bodies", f"expected an array, got {raw_bodies!r:.40}")
    bodies = []
    for i, b in enumerate(raw_bodies):
        w = f"bodies[{i}]"
        tid = _int(_get(b, "id", w), f"{w}.id", lo=0, hi=_UINT64_MAX)
        p = _array(_get(b, "p", w), (JOINT_COUNT, 3), f"{w}.p")
        s = _states(_get(b, "s", w), f"{w}.s")
        q = _array(_get(b, "q", w), (JOINT_COUNT, 4), f"{w}.q")
        bodies.append(Body(tid, p, s, q))
    return BodyRecord(BodyFrame(sensor, seq, t_capture, tuple(bodies)), t_arrival)


def _decode_truth(d: Mapping) -> TruthFrame:
    t_ns = _int(_get(d, "t_ns", ""), "t_ns")
    ids = _get(d, "ids", "")
    if not isinstance(ids, list):
        raise _FieldError("ids", f"expected an array of person ids, got {ids!r:.40}")
    for i, pid in enumerate(ids):
        _int(pid, f"ids[{i}]", lo=-(2**63), hi=2**63 - 1)
    p = _array(_get(d, "p", ""), (len(ids), JOINT_COUNT, 3), "p")
    return TruthFrame(t_ns, np.asarray(ids, dtype=np.int64), p)


def _decode_truth_extrinsics(d: Mapping, sensor_ids: frozenset[str]) -> TruthExtrinsics:
    t_ns = _opt_int(d, "t_ns")
    raw = _get(d, "sensors", "")
    if not isinstance(raw, dict):
        raise _FieldError("sensors", f"expected an object, got {raw!r:.40}")
    out: dict[str, SensorTruth] = {}
    for sid, st in raw.items():
        w = f"sensors.{sid}"
        if sid not in sensor_ids:
            raise _FieldError(w, f"{sid!r} is not a sensor of the header's rig")
        c2w = _get(st, "cam2world", w)
        try:
            transform = RigidTransform.from_dict(c2w)
        except (ValueError, TypeError) as e:
            raise _FieldError(f"{w}.cam2world", str(e)) from None
        offset, drift, epoch = (st.get(k) for k in ("offset_ns", "drift_ppm", "epoch_ns"))
        out[sid] = SensorTruth(
            transform,
            None if offset is None else _int(offset, f"{w}.offset_ns"),
            None if drift is None else _float(drift, f"{w}.drift_ppm"),
            None if epoch is None else _int(epoch, f"{w}.epoch_ns"),
        )
    return TruthExtrinsics(out, t_ns)


def _check_end_counts(d: Mapping, counts: Mapping[str, int]) -> None:
    raw = _get(d, "counts", "")
    if not isinstance(raw, dict):
        raise _FieldError("counts", f"expected an object, got {raw!r:.40}")
    for k in _COUNTED_TYPES:
        want = _int(raw.get(k, 0), f"counts.{k}", lo=0)
        if want != counts[k]:
            raise _FieldError(f"counts.{k}", f"end record says {want}, the file holds {counts[k]}")
