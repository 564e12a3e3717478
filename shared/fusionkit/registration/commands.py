"""The registrar's commands: reset, set (by hand), main, freeze, unfreeze.

Each changes the state, then recomposes every registration and returns the sensors whose
registration changed (stamped ``t_ns``); a command it refuses raises :class:`CommandError`
saying why, and changes nothing.
"""

from __future__ import annotations

from dataclasses import replace

from fusionkit.geometry import RigidTransform
from fusionkit.registration.graph import recompose
from fusionkit.registration.state import (
    CommandError,
    RegistrarState,
    SensorRegistration,
    too_far,
)

__all__ = ["reset", "set_transform", "freeze", "unfreeze", "set_main"]


def _known(state: RegistrarState, sensor: str) -> None:
    if sensor not in state.current:
        raise CommandError(
            f"sensor {sensor!r} is unknown to the registrar; known: {list(state.sensors)}"
        )


def reset(state: RegistrarState, sensor: str | None, t_ns: int) -> list[str]:
    """Forget the registration of ``sensor`` (None: of every sensor) and its clouds."""
    targets = list(state.sensors) if sensor is None else [sensor]
    if sensor is not None:
        _known(state, sensor)
    for s in targets:
        state.fixed.pop(s, None)
        state.restored.pop(s, None)
        for key in [k for k in state.pairs if s in k]:
            del state.pairs[key]
    if sensor is None:
        state.frozen = False
    return recompose(state, t_ns)


def set_transform(
    state: RegistrarState, sensor: str, transform: RigidTransform, t_ns: int
) -> list[str]:
    """Set ``sensor``'s transform to the main sensor by hand; it is frozen until unfrozen."""
    if state.main_sensor is None:
        raise CommandError(
            "no main sensor yet: configure one (--main-sensor) or wait for a sensor to be heard"
        )
    _known(state, sensor)
    if sensor == state.main_sensor:
        raise CommandError(f"sensor {sensor!r} is the main sensor; its transform is identity")
    why = too_far(transform)
    if why is not None:
        raise CommandError(f"translation: {why}")
    T = replace(transform, source=sensor, target=state.main_sensor)
    state.fixed[sensor] = SensorRegistration(
        sensor,
        state.main_sensor,
        "registered",
        T,
        "manual",
        (sensor, state.main_sensor),
        frozen=True,
        notes=("set by hand; unfreeze to let the registrar refine it",),
    )
    return recompose(state, t_ns)


def freeze(state: RegistrarState, sensor: str | None, t_ns: int) -> list[str]:
    """Stop refining ``sensor`` (None: every sensor): its transform stays as it is."""
    targets = [s for s in state.sensors if s != state.main_sensor]
    if sensor is not None:
        _known(state, sensor)
        targets = [sensor] if sensor != state.main_sensor else []
    else:
        state.frozen = True
    for s in targets:
        cur = state.current[s]
        if s not in state.fixed and cur.transform is not None:
            state.fixed[s] = replace(cur, frozen=True)
    return recompose(state, t_ns)


def unfreeze(state: RegistrarState, sensor: str | None, t_ns: int) -> list[str]:
    """Let the registrar refine ``sensor`` (None: every sensor) again."""
    if sensor is not None:
        _known(state, sensor)
    else:
        state.frozen = False
    for s in list(state.fixed) if sensor is None else [sensor]:
        fixed = state.fixed.pop(s, None)
        if fixed is not None and fixed.transform is not None:
            # Keep it as the starting point until the data confirm a registration.
            state.restored[s] = replace(fixed, frozen=False, source="restored", notes=())
    return recompose(state, t_ns)


def set_main(state: RegistrarState, sensor: str, t_ns: int) -> list[str]:
    """Make ``sensor`` the main sensor; fixed transforms are re-expressed in its frame."""
    _known(state, sensor)
    if sensor == state.main_sensor:
        return []
    new_main = state.current[sensor].transform  # new_main -> old main
    if new_main is None:
        raise CommandError(
            f"sensor {sensor!r} is not registered yet, so the other sensors' transforms "
            "cannot be re-expressed in its frame; wait for it to register or reset all"
        )
    old2new = new_main.inverse()
    for store in (state.fixed, state.restored):
        for s, reg in list(store.items()):
            assert reg.transform is not None  # fixed and restored registrations have one
            T = replace(old2new, source="old", target=sensor).compose(
                replace(reg.transform, target="old")
            )
            store[s] = replace(reg, transform=replace(T, source=s), main_sensor=sensor)
    old_main = state.main_sensor
    state.main_sensor = sensor
    state.fixed.pop(sensor, None)
    state.restored.pop(sensor, None)
    if old_main is not None and old_main not in state.fixed:
        state.restored[old_main] = SensorRegistration(
            old_main,
            sensor,
            "registered",
            replace(old2new, source=old_main),
            "restored",
            (old_main, sensor),
        )
    return recompose(state, t_ns)
