"""One sensor's marker candidates per image frame, by marker-extract (paper, "Marker Tracking").

Wire format (times int nanoseconds of MESH time, positions metres in the sensor's camera
space: X left, Y up, Z forward)::

    markers  {"type":"markers","v":1,"sensor":id,"seq":int>=0,"t_capture_ns":int,
              "t_sent_ns":int|null,
              "markers":[{"position":[x,y,z],"error_cm":number>=0,
                          "blob":{"u":number,"v":number,"area":int>=1,"samples":int>=0}}]}

``position``: the marker's centre (rounded to 0.1 mm); ``error_cm``: its predicted error
(0.01 cm); ``blob``: the 2-D blob for debugging, sub-pixel centre (px, rounded to 0.001),
pixels over the threshold and the corona's depth samples kept. At most :data:`MAX_MARKERS`
markers; a frame with none is sent too (``"markers": []``: the sensor looked and saw none).

``marker_mask`` (:class:`MarkerMaskMsg`): the commands and states of marker-extract's
automatic masks on the queryable ``{p}/markers/mask``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Self

import numpy as np

from fusionkit.mesh.messages import wire
from fusionkit.mesh.messages.sensors import POSITION_DECIMALS
from fusionkit.mesh.messages.wire import ERROR_DECIMALS, SCHEMA_VERSION, MessageError

__all__ = [
    "MASK_ACTIONS",
    "MAX_MARKERS",
    "MAX_MASK_FRAMES",
    "PIXEL_DECIMALS",
    "MarkerFrameMsg",
    "MarkerMaskMsg",
]

#: At most this many candidates per frame (the extraction keeps at most 64 blobs).
MAX_MARKERS = 128
#: Blob centres are rounded to 0.001 px on the wire.
PIXEL_DECIMALS = 3
#: The largest image a blob can lie in (px); u and v are checked against it.
_MAX_PIXEL = 4096


def _empty(shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


@dataclass(frozen=True)
class MarkerFrameMsg(wire.Wire):
    """A sensor's marker candidates of one frame, on ``{p}/sensors/{sensor}/markers``.

    positions: (M, 3) m camera space; errors_cm: (M,) >= 0; blob_uv: (M, 2) px;
    blob_area: (M,) int >= 1 px; corona_samples: (M,) int >= 0.
    t_capture_ns: the image's capture time (mesh); t_sent_ns: when this was put, or None.
    """

    TYPE: ClassVar[str] = "markers"

    sensor_id: str
    seq: int
    t_capture_ns: int
    positions: np.ndarray = field(default_factory=lambda: _empty((0, 3)))
    errors_cm: np.ndarray = field(default_factory=lambda: _empty((0,)))
    blob_uv: np.ndarray = field(default_factory=lambda: _empty((0, 2)))
    blob_area: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))
    corona_samples: np.ndarray = field(default_factory=lambda: _empty((0,), np.int64))
    t_sent_ns: int | None = None

    def __len__(self) -> int:
        return len(self.positions)

    def _to_wire(self) -> dict:
        m = len(self.positions)
        arrays = {
            "positions": (self.positions, (m, 3)),
            "errors_cm": (self.errors_cm, (m,)),
            "blob_uv": (self.blob_uv, (m, 2)),
            "blob_area": (self.blob_area, (m,)),
            "corona_samples": (self.corona_samples, (m,)),
        }
        for name, (a, shape) in arrays.items():
            if np.shape(a) != shape:
                raise MessageError(name, f"expected shape {shape}, got {np.shape(a)}")
        pos = wire.rounded(self.positions, POSITION_DECIMALS).tolist()
        err = wire.rounded(self.errors_cm, ERROR_DECIMALS).tolist()
        uv = wire.rounded(self.blob_uv, PIXEL_DECIMALS).tolist()
        markers = [
            {
                "position": pos[i],
                "error_cm": err[i],
                "blob": {
                    "u": uv[i][0],
                    "v": uv[i][1],
                    "area": int(self.blob_area[i]),
                    "samples": int(self.corona_samples[i]),
                },
            }
            for i in range(m)
        ]
        return {
            **wire.sensor_frame_header(
                self.TYPE, self.sensor_id, self.seq, self.t_capture_ns, self.t_sent_ns
            ),
            "markers": markers,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        sensor, seq, t_capture, t_sent = wire.read_sensor_frame_header(d)
        raw = wire.array(wire.req(d, "markers"), "markers", MAX_MARKERS, "markers")
        m = len(raw)
        pos, err = np.zeros((m, 3)), np.zeros(m)
        uv, area, samples = np.zeros((m, 2)), np.zeros(m, np.int64), np.zeros(m, np.int64)
        for i, item in enumerate(raw):
            w = f"markers[{i}]"
            item = wire.obj(item, w)
            pos[i] = wire.float_array(wire.req(item, "position", w), (3,), f"{w}.position")
            err[i] = wire.number(wire.req(item, "error_cm", w), f"{w}.error_cm", lo=0.0)
            blob = wire.obj(wire.req(item, "blob", w), f"{w}.blob")
            b = f"{w}.blob"
            for k, name in enumerate(("u", "v")):
                val = wire.number(wire.req(blob, name, b), f"{b}.{name}", lo=-1.0)
                if val > _MAX_PIXEL:
                    raise MessageError(f"{b}.{name}", f"must be <= {_MAX_PIXEL}, got {val}")
                uv[i, k] = val
            area[i] = wire.integer(wire.req(blob, "area", b), f"{b}.area", lo=1)
            samples[i] = wire.integer(wire.req(blob, "samples", b), f"{b}.samples", lo=0)
        return cls(sensor, seq, t_capture, pos, err, uv, area, samples, t_sent)


#: What a ``marker_mask`` message asks or tells.
MASK_ACTIONS = ("learn", "clear", "state")
#: A mask is learned from at most this many frames (30 s at 30 fps).
MAX_MASK_FRAMES = 900


@dataclass(frozen=True)
class MarkerMaskMsg(wire.Wire):
    """The automatic mask of marker-extract, on the queryable ``{p}/markers/mask``.

    As a query's payload, a command: ``learn`` (learn ``sensor``'s mask afresh from its next
    ``frames`` frames, while no marker is meant to be in view; ``"*"``: every sensor) or
    ``clear`` (drop the learned mask; manual regions stay); no payload asks for the state. Each
    reply is a ``state`` per sensor: ``frames`` still to learn from (0: learned or none),
    ``masked_px`` masked pixels now (learned and manual), ``regions`` manual regions.

    Wire format::

        marker_mask  {"type":"marker_mask","v":1,"action":"learn"|"clear"|"state",
                      "sensor":id|"*","frames":int 0..900,"masked_px":int>=0,
                      "regions":int>=0}
    """

    TYPE: ClassVar[str] = "marker_mask"

    action: str
    sensor: str = "*"
    frames: int = 0
    masked_px: int = 0
    regions: int = 0

    def _to_wire(self) -> dict:
        return {
            "type": self.TYPE,
            "v": SCHEMA_VERSION,
            "action": self.action,
            "sensor": self.sensor,
            "frames": self.frames,
            "masked_px": self.masked_px,
            "regions": self.regions,
        }

    @classmethod
    def _from_wire(cls, d: dict) -> Self:
        action = wire.choice(wire.req(d, "action"), "action", MASK_ACTIONS)
        sensor = wire.req(d, "sensor")
        if sensor != "*":
            wire.ident(sensor, "sensor")
        frames = wire.integer(wire.req(d, "frames"), "frames", lo=0, hi=MAX_MASK_FRAMES)
        if action == "learn" and frames < 1:
            raise MessageError("frames", "learn needs at least 1 frame")
        return cls(
            action,
            sensor,
            frames,
            wire.integer(wire.req(d, "masked_px"), "masked_px", lo=0),
            wire.integer(wire.req(d, "regions"), "regions", lo=0),
        )
