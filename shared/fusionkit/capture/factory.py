"""``open_source(kind, **options)``: a capture source by name, for the kinect-capture service.

Kinds and their options (anything else is refused with the list of valid ones):

* ``sim``: ``spec`` (a RigSpec; else one is built by :func:`fusionkit.sim.rig.default_rig` from
  ``n_sensors`` 4, ``n_people`` 1, ``motion`` "natural", ``seed`` 0), ``sensor_ids``,
  ``publish_truth``, ``chunk_s``, ``start_wall_ns``, ``wall_clock``, ``catch_up``;
* ``replay``: ``path`` (required), ``speed`` (a number, None or ``"fast"``), ``loop``,
  ``sensor_ids``, ``include_truth``, ``start_wall_ns``, ``wall_clock``;
* ``ntu``: ``paths`` (required), ``sensor_id``, ``speed`` (as for replay), ``loop``,
  ``start_wall_ns``, ``wall_clock``;
* ``kinect``: ``sensor_id``, ``poll_s``, ``wall_clock``.

``start_wall_ns`` defaults to the wall clock when the source is opened.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from fusionkit.capture.base import CaptureSource
from fusionkit.capture.sim import SimulatedRigSource
from fusionkit.sim.rig import default_rig

# The other sources are imported when they are opened: a restarted capture process publishes
# sooner (issue 17) without the recording formats it does not read.

__all__ = ["SOURCE_KINDS", "SOURCE_OPTIONS", "open_source"]

_RIG_OPTIONS = ("n_sensors", "n_people", "motion", "seed")

#: kind -> the options it accepts (and which of them are required).
SOURCE_OPTIONS: Mapping[str, tuple[str, ...]] = {
    "sim": (
        "spec",
        *_RIG_OPTIONS,
        "sensor_ids",
        "publish_truth",
        "images",
        "bodies",
        "chunk_s",
        "start_wall_ns",
        "wall_clock",
        "catch_up",
    ),
    "replay": (
        "path",
        "speed",
        "loop",
        "sensor_ids",
        "include_truth",
        "start_wall_ns",
        "wall_clock",
    ),
    "ntu": ("paths", "sensor_id", "speed", "loop", "start_wall_ns", "wall_clock"),
    "kinect": ("sensor_id", "poll_s", "wall_clock"),
}
_REQUIRED: Mapping[str, tuple[str, ...]] = {"replay": ("path",), "ntu": ("paths",)}
SOURCE_KINDS: tuple[str, ...] = tuple(SOURCE_OPTIONS)


def open_source(kind: str, **options: Any) -> CaptureSource:
    """Open the capture source ``kind`` (``sim``, ``replay``, ``ntu``, ``kinect``).

    Raises ValueError naming the valid kinds for an unknown kind, and the valid options for an
    unknown or missing option; whatever the source itself raises (CaptureSourceError when it
    cannot work here, RecordingError for a bad recording, ...) passes through.
    """
    if kind not in SOURCE_OPTIONS:
        raise ValueError(f"source: unknown kind {kind!r}; valid: {list(SOURCE_KINDS)}")
    valid = SOURCE_OPTIONS[kind]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(
            f"source {kind!r}: unknown option(s) {unknown}; valid options: {list(valid)}"
        )
    missing = [o for o in _REQUIRED.get(kind, ()) if o not in options]
    if missing:
        raise ValueError(f"source {kind!r}: missing option(s) {missing}; valid: {list(valid)}")
    opts = dict(options)
    wall_clock: Callable[[], int] = opts.get("wall_clock", time.time_ns)
    if kind != "kinect":
        opts.setdefault("start_wall_ns", wall_clock())
    if "speed" in opts and opts["speed"] == "fast":
        opts["speed"] = None
    if kind == "sim":
        rig = {k: opts.pop(k) for k in _RIG_OPTIONS if k in opts}
        spec = opts.pop("spec", None)
        if spec is not None and rig:
            raise ValueError(f"source 'sim': give either spec or {sorted(rig)}, not both")
        return SimulatedRigSource(spec if spec is not None else default_rig(**rig), **opts)
    if kind == "replay":
        from fusionkit.capture.replay import ReplaySource

        return ReplaySource(opts.pop("path"), **opts)
    if kind == "ntu":
        from fusionkit.capture.ntu import NtuSource

        return NtuSource(opts.pop("paths"), **opts)
    from fusionkit.capture.kinect_v2 import KinectV2Source

    return KinectV2Source(**opts)
