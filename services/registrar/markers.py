"""The registrar's marker input (paper, "Extrinsic Registration": one marker captured over time).

Each sensor's marker candidates (``{p}/sensors/{sensors}/markers``, MarkerFrameMsg) go to the
core's ``Registrar.add_markers``: a marker seen by two sensors at one instant is a point pair of
their cloud, like a joint of a skeleton. Only frames with **exactly one** marker are used: with
several, which is which needs a registration first (the paper allows one marker at a time);
they are counted in ``marker_frames_refused`` and dropped, as are frames with none
(``marker_frames_empty``: nothing to pair).

Which input registers which sensor is chosen per sensor: ``method`` (``skeleton``, ``marker`` or
``both``, the default) for every sensor, ``methods`` ("kinect-2=marker,kinect-3=skeleton") for
some. A pair is fed by what both of its sensors take; a sensor's rated frames are not used when
its method is ``marker`` (``frames_unused``), its marker frames not when it is ``skeleton``
(``marker_frames_unused``). Counters: ``marker_frames_in`` (used).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Mapping

from fusionkit.mesh.keys import validate_id
from fusionkit.mesh.messages import MarkerFrameMsg
from fusionkit.mesh.service import ServiceContext
from fusionkit.registration.registrar import Registrar

__all__ = ["MARKER_BUFFER", "REGISTRATION_METHODS", "parse_methods", "takes", "consume_markers"]

REGISTRATION_METHODS = ("skeleton", "marker", "both")
#: Marker frames buffered while a solve's ends run on the loop: 30 s of 4 sensors at 30 fps.
MARKER_BUFFER = 4096


def _check_method(method: str, field: str) -> str:
    if method not in REGISTRATION_METHODS:
        raise ValueError(
            f"{field}: expected one of {', '.join(REGISTRATION_METHODS)}, got {method!r}"
        )
    return method


def parse_methods(text: str) -> dict[str, str]:
    """``"kinect-2=marker,kinect-3=skeleton"`` -> ``{"kinect-2": "marker", ...}``; ValueError
    naming the bad item."""
    out: dict[str, str] = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        sensor, sep, method = (x.strip() for x in item.partition("="))
        if not sep:
            raise ValueError(f"methods: expected SENSOR=METHOD, got {item!r}")
        validate_id("methods", sensor)
        out[sensor] = _check_method(method, f"methods[{sensor}]")
    return out


def takes(methods: Mapping[str, str], default: str, sensor: str, what: str) -> bool:
    """Whether ``sensor`` is registered from ``what`` ("skeleton" or "marker")."""
    return methods.get(sensor, default) in (what, "both")


async def consume_markers(
    ctx: ServiceContext,
    registrar: Registrar,
    sub,
    methods: Mapping[str, str],
    default: str,
    seen: Callable[[str, int], Awaitable[None]],
) -> None:
    """Feed the single-marker frames to the core (see the module docstring); ``await
    seen(sensor, t_capture_ns)`` after each frame used (the service's clock, first heard of)."""
    async for _rec, msg in ctx.decoded(sub, MarkerFrameMsg.decode):
        if not takes(methods, default, msg.sensor_id, "marker"):
            ctx.stats.count("marker_frames_unused")
            continue
        if len(msg) == 0:
            ctx.stats.count("marker_frames_empty")
            continue
        if len(msg) > 1:
            ctx.stats.count("marker_frames_refused")
            continue
        try:
            registrar.add_markers(msg.sensor_id, msg.t_capture_ns, msg.positions)
        except ValueError as exc:
            ctx.stats.count("errors")
            ctx.log.warning("could not use markers of %s seq %d: %s", msg.sensor_id, msg.seq, exc)
            continue
        ctx.stats.count("marker_frames_in")
        await seen(msg.sensor_id, msg.t_capture_ns)
