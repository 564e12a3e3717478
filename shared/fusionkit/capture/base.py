"""What every capture source gives the kinect-capture service: frames due at a wall time.

A source is pure library code (no Zenoh, no asyncio). The service's shell takes the source's
event stream, calls ``next()`` on it (in a worker thread when ``source.blocking``), sleeps until
the event's ``due_ns`` on the host's wall clock (``time.time_ns``), converts the frame's
``t_capture_ns`` from the sensor's local clock (:meth:`CaptureSource.local_clock`) to mesh time
and publishes it.

Time axes:

* ``CapturedFrame.frame.t_capture_ns``: the sensor's LOCAL clock, the one
  ``source.local_clock(sensor_id)`` reads now; ns.
* ``CapturedFrame.due_ns`` / ``CapturedTruth.due_ns``: host wall time (``time.time_ns`` axis) at
  which to publish; ``None`` = publish at once (as fast as possible).
* ``CapturedTruth.frame.t_ns``: host wall time of the true instant (simulated sources only).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from fusionkit.frames import BodyFrame, Intrinsics, SensorInfo, TruthFrame
from fusionkit.sim.intrinsics import DEFAULT_SERIALS, KINECT2_IR_INTRINSICS

__all__ = [
    "CapturedFrame",
    "CapturedImages",
    "CapturedTruth",
    "CaptureEvent",
    "CaptureSource",
    "CaptureSourceError",
    "NOMINAL_KINECT2_SERIAL",
    "nominal_kinect2_intrinsics",
    "check_sensor_id",
    "select_sensors",
    "check_speed",
    "scale_ns",
    "unknown_sensor",
]

# The mesh's id rule (a single Zenoh key chunk); a sensor id becomes part of key expressions.
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")

#: The calibrated unit whose intrinsics stand in for a Kinect v2 with unknown calibration.
NOMINAL_KINECT2_SERIAL = DEFAULT_SERIALS[0]


class CaptureSourceError(RuntimeError):
    """A capture source cannot work here; the message says what is needed to make it work."""


@dataclass(frozen=True)
class CapturedFrame:
    """A sensor frame to publish.

    frame: ``t_capture_ns`` on the sensor's LOCAL clock (``source.local_clock(sensor_id)``).
    due_ns: host wall time (``time.time_ns``) at which to publish it; None = at once.
    """

    frame: BodyFrame
    due_ns: int | None


@dataclass(frozen=True)
class CapturedTruth:
    """A ground-truth frame (simulated or recorded truth only; evaluation and training).

    frame: ``t_ns`` on the host wall-time axis (``time.time_ns``).
    due_ns: host wall time at which to publish it; None = at once.
    """

    frame: TruthFrame
    due_ns: int | None


@dataclass(frozen=True)
class CapturedImages:
    """One exposure's IR and depth images (simulated sources with images on; docs/markers.md).

    t_capture_ns: the sensor's LOCAL clock, like a frame's. render: () -> (ir, depth), each
    (H, W) uint16 (IR in 13 bits, depth in mm), rendered when called (a few ms: a shell
    renders only the images it will send, off its event loop). due_ns: host wall time at which
    to publish; None = at once.
    """

    sensor_id: str
    seq: int
    t_capture_ns: int
    render: Callable[[], tuple[np.ndarray, np.ndarray]]
    due_ns: int | None


CaptureEvent = CapturedFrame | CapturedTruth | CapturedImages


@runtime_checkable
class CaptureSource(Protocol):
    """A stream of sensor frames (and, for simulated sources, truth) in due order.

    kind: ``"sim"``, ``"replay"``, ``"ntu"`` or ``"kinect"``.
    sensors: what each published sensor tells about itself.
    blocking: True when ``next()`` on the event stream blocks (waits for hardware), so the
    shell must call it in a thread.
    """

    kind: str
    sensors: tuple[SensorInfo, ...]
    blocking: bool

    def local_clock(self, sensor_id: str) -> Callable[[], int]:
        """A callable giving ``sensor_id``'s local clock now (int ns), the clock of its
        ``t_capture_ns``."""
        ...

    def events(self) -> Iterator[CaptureEvent]:
        """The source's event stream, in non-decreasing ``due_ns``; ends or runs forever."""
        ...

    def close(self) -> None:
        """Release the source (idempotent); the event stream then ends."""
        ...


def nominal_kinect2_intrinsics() -> Intrinsics:
    """Kinect v2 IR/depth intrinsics for a sensor whose own calibration is unknown: those of the
    real unit :data:`NOMINAL_KINECT2_SERIAL` (see :mod:`fusionkit.sim.intrinsics`)."""
    return KINECT2_IR_INTRINSICS[NOMINAL_KINECT2_SERIAL]


def check_sensor_id(sensor_id: object, what: str = "sensor_id") -> str:
    """Return ``sensor_id`` if it is a valid mesh id (one key chunk), else raise ValueError."""
    if not isinstance(sensor_id, str) or not _ID_RE.match(sensor_id):
        raise ValueError(
            f"{what}: {sensor_id!r} is not a valid sensor id (1-64 characters of letters, digits, "
            "'_', '.', '-', starting with a letter or digit)"
        )
    return sensor_id


def select_sensors(
    available: Iterable[str], wanted: Iterable[str] | None, what: str = "sensor_ids"
) -> tuple[str, ...]:
    """The ids of ``wanted`` (all of ``available`` when None), in the order given.

    Raises ValueError naming the valid ids for an unknown id, and for duplicates or an empty
    selection.
    """
    available = tuple(available)
    if wanted is None:
        return available
    if isinstance(wanted, str):  # a lone string would otherwise be read as its characters
        wanted = (wanted,)
    wanted = tuple(wanted)
    if not wanted:
        raise ValueError(f"{what}: empty selection; choose from {list(available)} or pass None")
    unknown = [s for s in wanted if s not in available]
    if unknown:
        raise ValueError(f"{what}: unknown sensor(s) {unknown}; valid: {list(available)}")
    if len(set(wanted)) != len(wanted):
        raise ValueError(f"{what}: duplicate sensor ids in {list(wanted)}")
    return wanted


class OneStream:
    """A source's single event stream: ``events()`` returns the same iterator on every call,
    so the capture shell can keep calling ``next(source.events())`` and keep its place.
    Subclasses provide ``_generate()``, the generator of their events."""

    _events: Iterator[CaptureEvent] | None = None

    def _generate(self) -> Iterator[CaptureEvent]:
        raise NotImplementedError

    def events(self) -> Iterator[CaptureEvent]:
        """The event stream (one per source: every call returns the same iterator)."""
        if self._events is None:
            self._events = self._generate()
        return self._events


def unknown_sensor(sensor_id: str, available: Iterable[str]) -> ValueError:
    """The error for ``local_clock`` of a sensor the source does not publish."""
    return ValueError(f"sensor {sensor_id!r} is not published here; valid: {list(available)}")


def check_speed(speed: float | None) -> float | None:
    """``speed`` if it is None (as fast as possible) or a finite number > 0, else ValueError."""
    if speed is None:
        return None
    if isinstance(speed, bool) or not isinstance(speed, int | float):
        raise ValueError(f"speed: expected a number > 0 or None (fast), got {speed!r}")
    if not math.isfinite(speed) or speed <= 0:
        raise ValueError(f"speed: must be a finite number > 0 (or None for fast), got {speed!r}")
    return float(speed)


def scale_ns(elapsed_ns: int, speed: float | None) -> int:
    """Elapsed recording time -> elapsed playback time at ``speed`` (None counts as 1)."""
    if speed is None or speed == 1.0:
        return int(elapsed_ns)  # exact: no float round trip
    return round(elapsed_ns / speed)
