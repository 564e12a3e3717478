"""Capture sources: where the kinect-capture service's body frames (and simulated truth) come from.

Pure library code (no Zenoh, no asyncio). A source gives ``sensors`` (their SensorInfo), a
``local_clock(sensor_id)`` and an event stream ``events()`` of :class:`CapturedFrame` and
:class:`CapturedTruth` in due order; the service publishes each at its ``due_ns``
(host wall time, ``time.time_ns``; None = at once), converting ``t_capture_ns`` from the local
clock to mesh time.

* :class:`SimulatedRigSource` (``sim``): the simulated rig, paced as it would arrive;
* :class:`ReplaySource` (``replay``): a FusionKit recording;
* :class:`NtuSource` (``ntu``): NTU RGB+D ``.skeleton`` files at 30 fps;
* :class:`KinectV2Source` (``kinect``): a real Kinect v2 via pykinect2 (Windows);
* :func:`open_source`: any of them by name and options.
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

from fusionkit.capture import base
from fusionkit.capture.base import *  # noqa: F403 - its __all__, extended below
from fusionkit.capture.factory import SOURCE_KINDS, SOURCE_OPTIONS, open_source
from fusionkit.capture.sim import SimulatedRigSource

if TYPE_CHECKING:
    from fusionkit.capture.kinect_v2 import KinectV2Source
    from fusionkit.capture.ntu import NtuSource
    from fusionkit.capture.replay import ReplaySource

#: Sources imported on first use (PEP 562): a capture process loads only the one it opens.
_LAZY = {
    "ReplaySource": "fusionkit.capture.replay",
    "NtuSource": "fusionkit.capture.ntu",
    "KinectV2Source": "fusionkit.capture.kinect_v2",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "SimulatedRigSource",
    "ReplaySource",
    "NtuSource",
    "KinectV2Source",
    "open_source",
    "SOURCE_KINDS",
    "SOURCE_OPTIONS",
]
#: ...and what every source shares: `fusionkit.capture.base`'s surface, listed there once.
__all__ += base.__all__
