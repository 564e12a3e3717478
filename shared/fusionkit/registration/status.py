"""The registrar's status policy: what a sensor's registration says, and when it has changed.

A sensor is ``registered`` when every pair on its path to the main sensor is (settled, not
stale), ``stale`` when one is stale, else ``converging``; ``unregistered`` when no solved pair
links it. Notes tell the user why (poor pose diversity, a stale pair). A change is published
only when it says something new or the transform moved by ``publish_deg`` / ``publish_m``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace

from fusionkit.geometry import RigidTransform
from fusionkit.registration.solve import PairSolution
from fusionkit.registration.state import (
    MAIN_DIVERSITY,
    POOR_DIVERSITY_NOTE,
    STALE_NOTE,
    PairState,
    RegistrarSettings,
    RegistrarState,
    SensorRegistration,
    quat_delta,
)

__all__ = [
    "see",
    "main_registration",
    "describe",
    "path_status",
    "hop_status",
    "diversity_notes",
    "with_stale_note",
    "differs",
]


def see(state: RegistrarState, sensor: str) -> None:
    """Start keeping ``sensor`` (the first one heard is the main sensor if none is set)."""
    if sensor in state.current:
        return
    if state.main_sensor is None:
        state.main_sensor = sensor
    state.history[sensor] = deque(maxlen=8)
    state.marker_history[sensor] = deque(maxlen=8)
    state.current[sensor] = describe(state, sensor)
    state.schedule.restart()  # a new sensor: solve at the base rate again


def main_registration(sensor: str) -> SensorRegistration:
    """The main sensor's registration: the world itself (identity)."""
    return SensorRegistration(
        sensor,
        sensor,
        "registered",
        RigidTransform.identity(sensor, sensor),
        "main",
        (sensor,),
        diversity=MAIN_DIVERSITY,
    )


def diversity_notes(solution: PairSolution | None) -> tuple[str, ...]:
    return (POOR_DIVERSITY_NOTE,) if solution is not None and solution.diversity.poor else ()


def describe(state: RegistrarState, s: str) -> SensorRegistration:
    """``s`` with no path to the main sensor: unregistered, with its best pair's sample count
    and notes (poor diversity; stale when one of its pairs is)."""
    main = state.main_sensor or s
    if s == main:
        return main_registration(s)
    pairs = [p for p in state.pairs.values() if s in (p.a, p.b)]
    best = max(pairs, key=lambda p: len(p.cloud), default=None)
    notes = diversity_notes(best.solution if best is not None else None)
    return SensorRegistration(
        s, main, "unregistered", samples=len(best.cloud) if best else 0, notes=notes
    )


def hop_status(pair: PairState) -> str:
    return "stale" if pair.stale else "registered" if pair.registered else "converging"


def path_status(hops: list[str]) -> str:
    """A path's status from its hops' (:func:`hop_status`): the weakest link's."""
    if "stale" in hops:
        return "stale"
    if all(x == "registered" for x in hops):
        return "registered"
    return "converging"


def differs(settings: RegistrarSettings, old: SensorRegistration, new: SensorRegistration) -> bool:
    """Whether ``new`` is worth publishing over ``old``."""
    said = ("status", "source", "path", "frozen", "main_sensor", "notes")
    if any(getattr(old, k) != getattr(new, k) for k in said):
        return True
    if (old.transform is None) != (new.transform is None):
        return True
    if old.transform is None or new.transform is None:  # both None, as checked above
        return False
    d_deg, d_m = quat_delta(old.transform, new.transform)
    return d_deg >= settings.publish_deg or d_m >= settings.publish_m


def with_stale_note(reg: SensorRegistration) -> SensorRegistration:
    return replace(reg, notes=(*reg.notes, STALE_NOTE))
