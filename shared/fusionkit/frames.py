"""In-memory data of the pipeline: what a sensor reports, what the truth was, and the rig.

These are plain frozen dataclasses over numpy arrays, shared by the simulator, the recording
format, the services' message schemas and the offline evaluators.

Time: every timestamp is an ``int`` of nanoseconds. A sensor's ``t_capture_ns`` is read from that
sensor's *node clock* (offset and drifting against true time, see :mod:`fusionkit.sim.clock`);
truth timestamps ``t_ns`` are in true time. Positions are metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionkit.skeleton import JOINT_COUNT

__all__ = ["Body", "BodyFrame", "Intrinsics", "SensorInfo", "TruthFrame", "body_arrays"]


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Body:
    """One tracked body as the Kinect SDK reports it, in the sensor's camera space.

    tracking_id: the SDK's per-body id, new each time a body is (re)acquired.
    positions: (25, 3) float64 metres.
    states: (25,) int8 :class:`~fusionkit.skeleton.TrackingState`.
    orientations: (25, 4) float64 unit quaternions (w, x, y, z), the bone's rotation.
    """

    tracking_id: int
    positions: np.ndarray
    states: np.ndarray
    orientations: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=np.float64)
        s = np.asarray(self.states, dtype=np.int8)
        q = np.asarray(self.orientations, dtype=np.float64)
        if p.shape != (JOINT_COUNT, 3):
            raise ValueError(f"positions: expected shape (25, 3), got {p.shape}")
        if s.shape != (JOINT_COUNT,):
            raise ValueError(f"states: expected shape (25,), got {s.shape}")
        if q.shape != (JOINT_COUNT, 4):
            raise ValueError(f"orientations: expected shape (25, 4), got {q.shape}")
        object.__setattr__(self, "positions", _frozen(p))
        object.__setattr__(self, "states", _frozen(s))
        object.__setattr__(self, "orientations", _frozen(q))


@dataclass(frozen=True)
class BodyFrame:
    """One capture of one sensor: every body it tracks at ``t_capture_ns`` (its node clock)."""

    sensor_id: str
    seq: int
    t_capture_ns: int
    bodies: tuple[Body, ...] = ()


def body_arrays(frame: BodyFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A frame's bodies as arrays: (tracking ids (B,) int64, positions (B, 25, 3), states
    (B, 25) int8, orientations (B, 25, 4)), for the registrar's and the fuser's ``add_frame``.

    Tracking ids are the SDK's unsigned 64-bit ids, reinterpreted as int64 (a bijection: the
    same body keeps the same id).
    """
    bodies = frame.bodies
    return (
        np.array([b.tracking_id for b in bodies], dtype=np.uint64).view(np.int64),
        np.array([b.positions for b in bodies]).reshape(-1, JOINT_COUNT, 3),
        np.array([b.states for b in bodies], dtype=np.int8).reshape(-1, JOINT_COUNT),
        np.array([b.orientations for b in bodies]).reshape(-1, JOINT_COUNT, 4),
    )


@dataclass(frozen=True)
class TruthFrame:
    """Ground truth at ``t_ns`` (true time): the world-frame joints of every person present.

    person_ids: (P,) int. positions: (P, 25, 3) float64 metres, world frame.
    Used only by training and evaluation, never by a service.
    """

    t_ns: int
    person_ids: np.ndarray
    positions: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.person_ids, dtype=np.int64).reshape(-1)
        p = np.asarray(self.positions, dtype=np.float64).reshape(len(ids), JOINT_COUNT, 3)
        object.__setattr__(self, "person_ids", _frozen(ids))
        object.__setattr__(self, "positions", _frozen(p))


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the Kinect v2 IR/depth camera (512 x 424 px).

    fx, fy, cx, cy in pixels; dist: OpenCV (k1, k2, p1, p2, k3).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    width: int = 512
    height: int = 424

    def camera_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SensorInfo:
    """What a sensor tells about itself (no truth: no extrinsics, no clock error)."""

    sensor_id: str
    serial: str
    intrinsics: Intrinsics
    fps: float = 30.0
    source: str = "sim"
    extra: dict = field(default_factory=dict)
