"""The registrar's persistence: a JSON-able snapshot of the transforms (not the clouds) and
the restore from it, which checks every field before it changes anything.

The file itself is written atomically by :mod:`fusionkit.registration.store`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from fusionkit.geometry import RigidTransform
from fusionkit.registration.graph import recompose
from fusionkit.registration.solve import Diversity, float3
from fusionkit.registration.state import (
    STATUSES,
    RegistrarState,
    SensorRegistration,
    too_far,
)
from fusionkit.registration.status import see

__all__ = ["snapshot", "restore"]


def _parse_saved(s: str, d: Any, main: str) -> SensorRegistration:
    try:
        T = None if d["transform"] is None else RigidTransform.from_dict(d["transform"])
        why = None if T is None else too_far(T)
        if why is not None:
            raise ValueError(f"transform: translation {why}")
        div = d["diversity"]
        status = d["status"]
        if status not in STATUSES:
            raise ValueError(f"status {status!r} is not one of {STATUSES}")
        return SensorRegistration(
            sensor_id=str(s),
            main_sensor=main,
            status=status,
            transform=T,
            source=str(d["source"]),
            path=tuple(str(p) for p in d["path"]),
            rms_cm=None if d["rms_cm"] is None else float(d["rms_cm"]),
            samples=int(d["samples"]),
            diversity=Diversity(
                float3(div["extent_m"]),
                int(div["floor_cells"]),
                bool(div["poor"]),
            ),
            frozen=bool(d["frozen"]),
            revision=int(d["revision"]),
            t_updated_ns=None if d["t_updated_ns"] is None else int(d["t_updated_ns"]),
            notes=tuple(str(n) for n in d["notes"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"registration state: sensors.{s}: {exc}") from None


def snapshot(state: RegistrarState) -> dict:
    """JSON-able state worth keeping across a restart (transforms, not clouds)."""
    out = {}
    for s, reg in sorted(state.current.items()):
        out[s] = {
            "status": reg.status,
            "transform": None if reg.transform is None else reg.transform.to_dict(),
            "source": reg.source,
            "path": list(reg.path),
            "rms_cm": reg.rms_cm,
            "samples": reg.samples,
            "diversity": {
                "extent_m": list(reg.diversity.extent_m),
                "floor_cells": reg.diversity.floor_cells,
                "poor": reg.diversity.poor,
            },
            "frozen": reg.frozen or s in state.fixed,
            "revision": reg.revision,
            "t_updated_ns": reg.t_updated_ns,
            "notes": list(reg.notes),
        }
    return {
        "format": "fusionkit-registration",
        "version": 1,
        "main_sensor": state.main_sensor,
        "user_mode": state.user_mode,
        "frozen": state.frozen,
        "sensors": out,
    }


def restore(state: RegistrarState, snap: dict, t_ns: int) -> list[str]:
    """Resume from a :func:`snapshot`; ValueError naming the field if it is malformed (and
    then nothing changed)."""
    if not isinstance(snap, dict) or snap.get("format") != "fusionkit-registration":
        raise ValueError("registration state: not a fusionkit-registration document")
    if snap.get("version") != 1:
        raise ValueError(f"registration state: unsupported version {snap.get('version')!r}")
    main = snap.get("main_sensor")
    if main is not None and not isinstance(main, str):
        raise ValueError(f"registration state: main_sensor: expected a sensor id, got {main!r}")
    # The file's main sensor wins over the configured one: it is the more recent choice
    # (a `fusionkit registration main` command). The registrar service says so, and does not
    # restore a file that does not know the configured main sensor (another rig's).
    sensors = snap.get("sensors", {})
    if not isinstance(sensors, dict):
        raise ValueError("registration state: sensors: expected an object of sensor ids")
    # Neither the file nor the registrar has a main sensor: the first saved one becomes it (see).
    main_of = main or state.main_sensor or next((str(s) for s in sensors), "")
    parsed = [_parse_saved(s, d, main_of) for s, d in sensors.items()]
    # Everything parsed: only now change the state (a bad file changes nothing).
    if main is not None and main != state.main_sensor:
        if state.main_sensor is not None:
            state.current.pop(state.main_sensor, None)
            state.history.pop(state.main_sensor, None)
            state.marker_history.pop(state.main_sensor, None)
        state.main_sensor = main
        see(state, main)
    state.frozen = bool(snap.get("frozen", False))
    for reg in parsed:
        s = reg.sensor_id
        see(state, s)
        state.current[s] = replace(reg, status="unregistered", transform=None)
        if s == state.main_sensor or reg.transform is None:
            continue
        if reg.frozen:
            state.fixed[s] = reg
        else:
            state.restored[s] = replace(reg, source="restored")
    return recompose(state, t_ns)
