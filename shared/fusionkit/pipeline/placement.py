"""Which registrations place a sensor in the world (the main sensor's frame).

The rule, written once for the fuser service and the evaluations: the main sensor is the world
(the identity); another sensor is placed by its sensor2main only while ``registered`` — a
converging, stale or unregistered estimate is not used, so a moved or half-solved sensor never
bends the fused skeleton.
"""

from __future__ import annotations

from fusionkit.geometry import RigidTransform

__all__ = ["usable_transform"]


def usable_transform(
    sensor: str, main_sensor: str, status: str, transform: RigidTransform | None
) -> RigidTransform | None:
    """The sensor2main the fuser gets for ``sensor``: the identity for the main sensor, the
    registration's ``transform`` when ``status`` is ``registered``, else None."""
    if sensor == main_sensor:
        return RigidTransform.identity(sensor, main_sensor)
    if status == "registered" and transform is not None:
        return transform
    return None
