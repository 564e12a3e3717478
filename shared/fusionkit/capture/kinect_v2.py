"""A physical Kinect v2 through pykinect2 (Windows + Kinect for Windows SDK 2.0).

UNTESTED WITHOUT HARDWARE: this adapter is written against the pykinect2 API as published
(github.com/Kinect/PyKinect2, ``pykinect2/PyKinectRuntime.py`` and ``PyKinectV2.py``) and its
conversion is tested here only on stand-in objects of that shape; it has not run against a
real sensor. The API it uses:

* ``PyKinectRuntime.PyKinectRuntime(PyKinectV2.FrameSourceTypes_Body)`` opens the default
  sensor and starts pykinect2's own frame thread;
* ``runtime.has_new_body_frame()`` / ``runtime.get_last_body_frame()`` (a copy with
  ``.bodies``: ``runtime.max_body_count`` (6) body slots);
* per body: ``is_tracked``, ``tracking_id`` (unsigned 64-bit), ``joints[j].Position.x/y/z``
  (camera space, metres), ``joints[j].TrackingState`` (0..2),
  ``joint_orientations[j].Orientation.w/x/y/z`` (the SDK's Vector4 is x, y, z, w; stored here
  scalar first), for ``j`` in the SDK's ``JointType`` order, which is
  :class:`fusionkit.skeleton.JointType`'s;
* ``runtime.close()``.

pykinect2 is imported only when a source is opened, never at module import, so this module
imports anywhere. ``t_capture_ns`` is the host clock (``time.time_ns``) sampled when the frame
is taken from pykinect2 (within ``poll_s`` of its arrival); the SDK's own ``relative_time`` is
not used, as it has no known relation to the host clock.
"""

from __future__ import annotations

import platform
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from fusionkit.capture.base import (
    NOMINAL_KINECT2_SERIAL,
    CapturedFrame,
    CaptureSourceError,
    OneStream,
    check_sensor_id,
    nominal_kinect2_intrinsics,
    unknown_sensor,
)
from fusionkit.frames import Body, BodyFrame, SensorInfo
from fusionkit.skeleton import JOINT_COUNT, TrackingState

__all__ = ["KinectV2Source", "bodies_from_pykinect2", "NEEDS"]

#: What the Kinect v2 source needs, the start of every CaptureSourceError it raises.
NEEDS = (
    "the Kinect v2 source needs Windows with the Kinect for Windows SDK 2.0 (its runtime, "
    "kinect20.dll) and `pip install pykinect2` (with comtypes; on Python 3 a current build from "
    "github.com/Kinect/PyKinect2), and a Kinect v2 plugged in over USB 3"
)


def _open_runtime() -> Any:
    """Import pykinect2 and open the default sensor's body stream; CaptureSourceError if not."""
    if sys.platform != "win32":
        raise CaptureSourceError(
            f"{NEEDS}; here: {platform.system() or sys.platform} (sys.platform {sys.platform!r}), "
            "which has no Kinect for Windows SDK — use the sim, replay or ntu source instead"
        )
    try:
        from pykinect2 import PyKinectRuntime, PyKinectV2
    except Exception as e:  # ImportError, or OSError/AttributeError from its ctypes set-up
        raise CaptureSourceError(
            f"{NEEDS}; here: importing pykinect2 failed: {type(e).__name__}: {e}"
        ) from e
    try:
        return PyKinectRuntime.PyKinectRuntime(PyKinectV2.FrameSourceTypes_Body)
    except Exception as e:  # OSError when kinect20.dll is missing, COMError without a sensor
        raise CaptureSourceError(
            f"{NEEDS}; here: pykinect2 loaded but opening the sensor failed: "
            f"{type(e).__name__}: {e}"
        ) from e


def bodies_from_pykinect2(bodies: Iterable[Any] | None) -> tuple[Body, ...]:
    """pykinect2 body slots (``get_last_body_frame().bodies``) -> the tracked :class:`Body`s.

    Untracked slots are skipped. positions (25, 3) metres, states (25,), orientations (25, 4)
    (w, x, y, z). A joint with a non-finite position (JSON has no NaN) is reported as
    NotTracked at the origin; a non-finite orientation as all zeros (as the SDK gives end
    joints).
    """
    out = []
    for body in bodies if bodies is not None else ():
        if body is None or not body.is_tracked:
            continue
        positions = np.empty((JOINT_COUNT, 3))
        states = np.empty(JOINT_COUNT, dtype=np.int8)
        orientations = np.empty((JOINT_COUNT, 4))
        for j in range(JOINT_COUNT):
            joint = body.joints[j]
            p = joint.Position
            positions[j] = (p.x, p.y, p.z)
            states[j] = int(joint.TrackingState)
            q = body.joint_orientations[j].Orientation
            orientations[j] = (q.w, q.x, q.y, q.z)
        lost = ~np.isfinite(positions).all(axis=1)
        positions[lost] = 0.0
        states[lost] = TrackingState.NotTracked
        orientations[~np.isfinite(orientations).all(axis=1)] = 0.0
        out.append(Body(int(body.tracking_id), positions, states, orientations))
    return tuple(out)


class KinectV2Source(OneStream):
    """The body stream of a real Kinect v2 (the default sensor of this Windows host).

    sensor_id: the id to publish under. poll_s: how often to ask pykinect2 for a new body frame
    (it offers no blocking wait), seconds; it bounds the added latency.
    wall_clock: the host clock, int ns.

    Raises :class:`CaptureSourceError` saying what is missing where pykinect2, the SDK or the
    sensor is unavailable. ``blocking``: ``next()`` waits for the sensor, so the shell calls it
    in a thread; :meth:`close` (from any thread) ends the stream within ``poll_s``. Frames are
    yielded as they come (``due_ns`` None), ``seq`` 0, 1, 2, ... (a body frame every 1/30 s,
    with no bodies when nobody is tracked). Intrinsics are nominal (the SDK's own calibration is
    not read), as ``SensorInfo.extra`` says.
    """

    kind = "kinect"
    blocking = True

    def __init__(
        self,
        sensor_id: str = "kinect-1",
        *,
        poll_s: float = 0.002,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self._sensor_id = check_sensor_id(sensor_id)
        if isinstance(poll_s, bool) or not isinstance(poll_s, int | float) or not 0 < poll_s < 1:
            raise ValueError(f"poll_s: must be a number of seconds in (0, 1), got {poll_s!r}")
        self._poll_s = float(poll_s)
        self._wall_clock = wall_clock
        self._closed = threading.Event()
        self._close_lock = threading.Lock()
        self._runtime = _open_runtime()
        self.sensors: tuple[SensorInfo, ...] = (
            SensorInfo(
                sensor_id,
                serial="unknown",
                intrinsics=nominal_kinect2_intrinsics(),
                fps=30.0,
                source="kinect",
                extra={
                    "intrinsics": (
                        "nominal: the calibration of Kinect v2 unit "
                        f"{NOMINAL_KINECT2_SERIAL} (fusionkit.sim.intrinsics), not this sensor's"
                    ),
                    "driver": "pykinect2 (Kinect for Windows SDK 2.0)",
                },
            ),
        )

    def local_clock(self, sensor_id: str) -> Callable[[], int]:
        """The host clock: frames are stamped with it when they are read."""
        if sensor_id != self._sensor_id:
            raise unknown_sensor(sensor_id, [self._sensor_id])
        return self._wall_clock

    def close(self) -> None:
        """Stop the stream and release the sensor (idempotent, any thread)."""
        with self._close_lock:
            if self._closed.is_set():
                return
            self._closed.set()
            self._runtime.close()

    def _generate(self) -> Iterator[CapturedFrame]:
        runtime, seq = self._runtime, 0
        while not self._closed.is_set():
            if not runtime.has_new_body_frame():
                self._closed.wait(self._poll_s)
                continue
            t_read = self._wall_clock()
            data = runtime.get_last_body_frame()
            if data is None:
                continue
            bodies = bodies_from_pykinect2(data.bodies)
            yield CapturedFrame(BodyFrame(self._sensor_id, seq, t_read, bodies), None)
            seq += 1
