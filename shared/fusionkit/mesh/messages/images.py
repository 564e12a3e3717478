"""One exposure's IR and depth images on ``{p}/sensors/{sensor}/images`` (binary, not JSON).

The Kinect v2 delivers IR and depth from the same time-of-flight capture; they travel together,
so a consumer never pairs frames. 2 x 512 x 424 x 2 bytes = 848 kB of pixels: JSON would triple
that and cost far more to parse, so the payload is a fixed little-endian header and the raw
pixels::

    offset size  field
    0      4     magic b"FKIM"
    4      1     version (1)
    5      1     sensor id length n (1..64)
    6      2     width  W (uint16)
    8      2     height H (uint16)
    10     2     reserved (0)
    12     8     seq (uint64)
    20     8     t_capture_ns (int64, mesh time)
    28     8     t_sent_ns (int64, mesh time; -2**63 = none)
    36     n     sensor id (ASCII, an id of fusionkit.mesh.keys)
    36+n   2WH   IR, uint16 row-major (13 bits used: values <= 8191)
    ..     2WH   depth, uint16 row-major, millimetres (0 = no valid depth)

Decoding checks every field and that the payload is exactly that long; a wrong one is a
:class:`MessageError` naming the field. The decoded images are read-only views of the payload
(no copy). ``decode_message`` and ``fusionkit sub`` do not read this message (it is not JSON).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar, Self

import numpy as np

from fusionkit.mesh.keys import ID_RE, ID_RULE
from fusionkit.mesh.messages.wire import MessageError

__all__ = ["IMAGE_MAGIC", "IR_MAX", "MAX_IMAGE_SIDE", "ImageFrameMsg"]

IMAGE_MAGIC = b"FKIM"
_VERSION = 1
_HEADER = struct.Struct("<4sBBHHHQqq")
_NO_TIME = -(2**63)
#: The IR image's 13 bits of range.
IR_MAX = 8191
#: Images are at most this many pixels wide or high.
MAX_IMAGE_SIDE = 2048


@dataclass(frozen=True)
class ImageFrameMsg:
    """ir, depth: (H, W) uint16 of the same exposure; t_capture_ns mesh time."""

    TYPE: ClassVar[str] = "images"

    sensor_id: str
    seq: int
    t_capture_ns: int
    ir: np.ndarray
    depth: np.ndarray
    t_sent_ns: int | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.ir.shape[0]), int(self.ir.shape[1]))

    def encode(self) -> bytes:
        """The payload; MessageError naming the field if the frame breaks a rule."""
        sid = self.sensor_id
        if not isinstance(sid, str) or ID_RE.fullmatch(sid) is None:
            raise MessageError("sensor", f"invalid id {sid!r}; an id is {ID_RULE}")
        for name, img in (("ir", self.ir), ("depth", self.depth)):
            if not isinstance(img, np.ndarray) or img.dtype != np.uint16 or img.ndim != 2:
                raise MessageError(name, "expected a 2-D uint16 array")
        if self.ir.shape != self.depth.shape:
            raise MessageError("depth", f"shape {self.depth.shape} differs from ir {self.ir.shape}")
        h, w = self.ir.shape
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            raise MessageError("width", f"images are 1..{MAX_IMAGE_SIDE} px a side, got {w}x{h}")
        if int(self.ir.max(initial=0)) > IR_MAX:
            raise MessageError("ir", f"values must be <= {IR_MAX} (13 bits)")
        if not 0 <= self.seq < 2**64:
            raise MessageError("seq", f"must be 0..2**64-1, got {self.seq}")
        t_sent = _NO_TIME if self.t_sent_ns is None else self.t_sent_ns
        head = _HEADER.pack(
            IMAGE_MAGIC, _VERSION, len(sid), w, h, 0, self.seq, self.t_capture_ns, t_sent
        )
        return b"".join(
            (
                head,
                sid.encode("ascii"),
                np.ascontiguousarray(self.ir, "<u2").tobytes(),
                np.ascontiguousarray(self.depth, "<u2").tobytes(),
            )
        )

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Parse and check a payload; MessageError naming the first bad field."""
        buf = memoryview(payload).cast("B") if not isinstance(payload, bytes) else payload
        n = len(buf)
        if n < _HEADER.size:
            raise MessageError("payload", f"{n} bytes, shorter than the {_HEADER.size}-byte header")
        magic, version, id_len, w, h, _res, seq, t_cap, t_sent = _HEADER.unpack_from(buf, 0)
        if magic != IMAGE_MAGIC:
            raise MessageError("magic", f"expected {IMAGE_MAGIC!r}, got {bytes(magic)!r}")
        if version != _VERSION:
            raise MessageError("version", f"this reader reads version {_VERSION}, got {version}")
        if not 1 <= id_len <= 64:
            raise MessageError("sensor", f"id length must be 1..64, got {id_len}")
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            raise MessageError("width", f"images are 1..{MAX_IMAGE_SIDE} px a side, got {w}x{h}")
        start = _HEADER.size + id_len
        want = start + 4 * w * h
        if n != want:
            raise MessageError("payload", f"{n} bytes; a {w}x{h} IR + depth frame is {want} bytes")
        try:
            sid = bytes(buf[_HEADER.size : start]).decode("ascii")
        except UnicodeDecodeError:
            raise MessageError("sensor", "not ASCII") from None
        if ID_RE.fullmatch(sid) is None:
            raise MessageError("sensor", f"invalid id {sid!r}; an id is {ID_RULE}")
        px = w * h
        ir = np.frombuffer(buf, "<u2", px, start).reshape(h, w)
        depth = np.frombuffer(buf, "<u2", px, start + 2 * px).reshape(h, w)
        return cls(sid, seq, t_cap, ir, depth, None if t_sent == _NO_TIME else t_sent)
