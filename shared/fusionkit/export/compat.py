"""The JSON replies of the original FusionKit's WebSocket and REST interfaces.

Clients written for the original toolkit poll with single-letter text requests and get one
JSON text message back, tagged with a numeric ``type``:

==========  ======  ===================================================================
request     type    reply
==========  ======  ===================================================================
``"s"``     32      ``{"type": 32, "Skeletons": [{"absoluteRawSkeleton": {"<JointName>":
                    {"position": {"X", "Y", "Z"}, "orientation": {"W", "X", "Y", "Z"},
                    "error_cm": float | null, "trackingState": 2 | 1 | 0}, ...},
                    "userId": int}]}`` (the 25 Kinect SDK 2.0 JointType names, metres)
``"m"``     4       ``{"type": 4, "Markers": [{"Position": {"X", "Y", "Z"}, "Id": int,
                    "error_cm": float}]}``
``"b"``     1024    ``{"type": 1024, "Blobs": [{"Position": {"X", "Y"},
                    "Dimensions": {"X", "Y"}}]}`` (per sensor, IR image pixels; the
                    dimensions are the side of a square of the blob's area)
``"t"``     768     ``{"type": 768, "Frame": "<base64 PNG>"}`` threshold image (per sensor)
``"d"``     8       ``{"type": 8, "Frame": "<base64 PNG>"}`` depth image (per sensor)
other       -1      ``{"type": -1, "error": "..."}`` (an addition of ours: the original
                    ignored what it did not know)
==========  ======  ===================================================================

Fields beyond the original's (``orientation``, ``error_cm``, ``trackingState``, ``userId``,
``Id``) are extra members that old clients ignore. Fused joints carry no tracking state of
their own: ``trackingState`` is 2 (tracked) when at least one sensor contributed, 1 (inferred)
when the fuser gives a position without a contributing sensor, and 0 (not tracked) when it has
none; a joint without a position is sent as ``X = Y = Z = 0`` with state 0 (as the Kinect SDK
sends joints it does not track), so old clients never see a null where they expect a number.
Per-sensor raw skeletons keep the SDK's own states and positions. Pure conversions: no I/O.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusionkit.export.frame_v1 import Marker
from fusionkit.frames import BodyFrame
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg, MarkerFrameMsg
from fusionkit.skeleton import JOINT_NAMES

__all__ = [
    "BLOBS",
    "DEPTH_IMAGE",
    "ERROR",
    "MARKERS",
    "SKELETONS",
    "THRESHOLD_IMAGE",
    "Blob",
    "blobs_reply",
    "depth_png",
    "error_reply",
    "image_reply",
    "markers_reply",
    "raw_skeletons_reply",
    "sensor_blobs",
    "sensor_markers",
    "skeletons_reply",
    "threshold_png",
]

SKELETONS = 32
MARKERS = 4
BLOBS = 1024
THRESHOLD_IMAGE = 768
DEPTH_IMAGE = 8
ERROR = -1

_TRACKED, _INFERRED, _NOT_TRACKED = 2, 1, 0


@dataclass(frozen=True)
class Blob:
    """An IR blob in one sensor's image: centre and size in pixels."""

    x: float
    y: float
    width: float
    height: float


def _xyz(p: Sequence[float]) -> dict[str, float]:
    return {"X": p[0], "Y": p[1], "Z": p[2]}


def _wxyz(q: Sequence[float]) -> dict[str, float]:
    return {"W": q[0], "X": q[1], "Y": q[2], "Z": q[3]}


def _joints(
    positions: np.ndarray,
    orientations: np.ndarray,
    states: Sequence[int] | np.ndarray,
    errors_cm: np.ndarray | None,
) -> dict[str, Any]:
    """The ``absoluteRawSkeleton`` object: JointType name -> joint (NaN positions as 0 and
    state 0, NaN errors as null)."""
    pos = np.nan_to_num(np.asarray(positions, dtype=np.float64), nan=0.0).tolist()
    quat = np.nan_to_num(np.asarray(orientations, dtype=np.float64), nan=0.0).tolist()
    err = None if errors_cm is None else np.asarray(errors_cm, dtype=np.float64).tolist()
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        e = None if err is None or not math.isfinite(err[j]) else err[j]
        out[name] = {
            "position": _xyz(pos[j]),
            "orientation": _wxyz(quat[j]),
            "error_cm": e,
            "trackingState": int(states[j]),
        }
    return out


def fused_states(user: FusedUserMsg) -> list[int]:
    """The tracking state the compatible reply gives each fused joint (see the module doc)."""
    given = np.isfinite(np.asarray(user.positions)).all(axis=1)
    seen = np.asarray(user.contributors) > 0
    return np.where(given, np.where(seen, _TRACKED, _INFERRED), _NOT_TRACKED).tolist()


def skeletons_reply(frame: FusedFrameMsg | None) -> dict[str, Any]:
    """The ``"s"`` reply (type 32) of the fused output: one skeleton per fused user (none
    before the first frame)."""
    users = () if frame is None else frame.users
    return {
        "type": SKELETONS,
        "Skeletons": [
            {
                "absoluteRawSkeleton": _joints(
                    u.positions, u.orientations, fused_states(u), u.errors_cm
                ),
                "userId": u.user_id,
            }
            for u in users
        ],
    }


def raw_skeletons_reply(
    frame: BodyFrame | None, errors_cm: np.ndarray | None = None
) -> dict[str, Any]:
    """The per-sensor ``"s"`` reply (type 32): the sensor's bodies in its own camera space
    with the SDK's states; ``errors_cm`` (B, 25) the predicted errors when the frame was
    rated. ``userId`` is the SDK's tracking id; ``sensor`` names the sensor."""
    if frame is None:
        return {"type": SKELETONS, "Skeletons": []}
    skeletons = []
    for i, b in enumerate(frame.bodies):
        err = None if errors_cm is None else np.asarray(errors_cm)[i]
        skeletons.append(
            {
                "absoluteRawSkeleton": _joints(b.positions, b.orientations, b.states, err),
                "userId": b.tracking_id,
            }
        )
    return {"type": SKELETONS, "Skeletons": skeletons, "sensor": frame.sensor_id}


def sensor_markers(frame: MarkerFrameMsg) -> list[Marker]:
    """A sensor's marker candidates as markers (camera space; ``Id``: the index in the frame,
    candidates are not tracked over time)."""
    pos, err = frame.positions.tolist(), frame.errors_cm.tolist()
    return [Marker(i, (p[0], p[1], p[2]), e) for i, (p, e) in enumerate(zip(pos, err, strict=True))]


def sensor_blobs(frame: MarkerFrameMsg) -> list[Blob]:
    """The IR blobs behind a sensor's marker candidates: centre (u, v) in pixels; the message
    has each blob's area only, so its dimensions are those of the square of that area."""
    side = np.sqrt(frame.blob_area.astype(np.float64)).tolist()
    uv = frame.blob_uv.tolist()
    return [Blob(u, v, s, s) for (u, v), s in zip(uv, side, strict=True)]


def markers_reply(markers: Iterable[Marker] = ()) -> dict[str, Any]:
    """The ``"m"`` reply (type 4): markers in metres (empty until markers are fused)."""
    return {
        "type": MARKERS,
        "Markers": [
            {
                "Position": _xyz(m.position),
                "Id": m.id,
                "error_cm": m.error_cm if math.isfinite(m.error_cm) else None,
            }
            for m in markers
        ],
    }


def blobs_reply(blobs: Iterable[Blob] = ()) -> dict[str, Any]:
    """The per-sensor ``"b"`` reply (type 1024): IR blobs in pixels."""
    return {
        "type": BLOBS,
        "Blobs": [
            {"Position": {"X": b.x, "Y": b.y}, "Dimensions": {"X": b.width, "Y": b.height}}
            for b in blobs
        ],
    }


def threshold_png(ir: np.ndarray, threshold: int = 128, gain: float = 1.0) -> bytes:
    """The threshold image of an IR frame, as the marker extraction sees it: the 13-bit IR
    (H, W) uint16 scaled to 8 bits with ``gain`` (``v8 = min(ir * gain * 255 / 8191, 255)``),
    white (255) where ``v8 >= threshold``, else black; a PNG."""
    # v8 = ir * gain * 255 / 8191, clipped to the 8-bit range
    v8 = np.minimum(np.asarray(ir, dtype=np.float32) * (gain * 255.0 / 8191.0), 255.0)
    return _png(np.where(v8 >= threshold, 255, 0).astype(np.uint8))


def depth_png(depth: np.ndarray) -> bytes:
    """A depth frame (H, W) uint16 millimetres (0: no depth) as a 16-bit grey PNG (the values
    unchanged: millimetres)."""
    return _png(np.ascontiguousarray(depth, dtype=np.uint16))


def _png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"image: cannot encode {image.dtype} {image.shape} as PNG")
    return buf.tobytes()


def image_reply(kind: int, png: bytes) -> dict[str, Any]:
    """A ``"t"`` (THRESHOLD_IMAGE) or ``"d"`` (DEPTH_IMAGE) reply: the PNG as base64."""
    if kind not in (THRESHOLD_IMAGE, DEPTH_IMAGE):
        raise ValueError(f"kind: expected {THRESHOLD_IMAGE} or {DEPTH_IMAGE}, got {kind}")
    return {"type": kind, "Frame": base64.b64encode(png).decode("ascii")}


def error_reply(message: str, request: str | None = None) -> dict[str, Any]:
    """The reply to a request that cannot be served (type -1); ``request``: what was asked
    (cut to 16 characters)."""
    out: dict[str, Any] = {"type": ERROR, "error": message}
    if request is not None:
        out["request"] = request[:16]
    return out
