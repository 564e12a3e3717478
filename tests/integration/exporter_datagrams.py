"""Helpers for the UDP and VMC output tests: fused frames of known poses and UDP receivers.

``posed_frame`` builds a fused frame of T-posed people (optionally one arm raised, some joints
NaN) as the sensor would see them; ``Receiver`` collects datagrams on a real UDP socket bound
to a free port of 127.0.0.1 with their arrival times.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.export.humanoid import T_POSE, unity_to_kinect
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.skeleton import JOINT_COUNT, JointType

__all__ = ["FRAME_NS", "Receiver", "open_receiver", "posed_frame", "posed_user", "raised_left_arm"]

J = JointType
#: The fused frames' spacing (30 Hz).
FRAME_NS = 33_333_333
_LEFT_ARM = [J.ElbowLeft, J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft]


def raised_left_arm() -> np.ndarray:
    """The T-pose (Unity axes) with the left arm raised 90 degrees sideways: straight up."""
    p = np.array(T_POSE)
    pivot = p[J.ShoulderLeft]
    up = Rotation.from_euler("z", -90.0, degrees=True)
    p[_LEFT_ARM] = up.apply(p[_LEFT_ARM] - pivot) + pivot
    return p


def posed_user(
    uid: int, seq: int, x: float = 0.0, unity: np.ndarray | None = None, missing: Iterable[int] = ()
) -> FusedUserMsg:
    """One person (``unity``: a skeleton in Unity avatar axes, default the T-pose) facing the
    sensor 2.5 m away at lateral offset ``x``; ``missing`` joints NaN (errors too)."""
    pose = np.array(T_POSE if unity is None else unity)
    p = unity_to_kinect(pose + [x, -0.9, -2.5])
    errors = np.full(JOINT_COUNT, 3.0)
    gone = list(missing)
    p[gone] = np.nan
    errors[gone] = np.nan
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    contributors = np.where(np.isnan(p).any(axis=1), 0, 2).astype(np.int64)
    return FusedUserMsg(uid, seq * FRAME_NS, seq, p, quats, errors, contributors, ("kinect-0",))


def posed_frame(seq: int, users: Sequence[FusedUserMsg]) -> FusedFrameMsg:
    """A fused frame at ``seq * FRAME_NS`` holding ``users`` (built for that seq)."""
    return FusedFrameMsg(
        t_ns=seq * FRAME_NS,
        seq=seq,
        t_published_ns=seq * FRAME_NS + 36_000_000,
        delay_ns=35_000_000,
        rate_hz=30.0,
        data_model="bone",
        approach="weighted",
        registered=True,
        sensors=("kinect-0",),
        users=tuple(users),
    )


class Receiver(asyncio.DatagramProtocol):
    """Datagrams received, with ``time.perf_counter()`` of each arrival."""

    def __init__(self) -> None:
        self.datagrams: list[bytes] = []
        self.times: list[float] = []

    def datagram_received(self, data: bytes, addr) -> None:
        self.datagrams.append(data)
        self.times.append(time.perf_counter())


async def open_receiver() -> tuple[asyncio.DatagramTransport, Receiver, tuple[str, int]]:
    """A Receiver on a free UDP port of 127.0.0.1: (transport, receiver, (host, port))."""
    loop = asyncio.get_running_loop()
    transport, rx = await loop.create_datagram_endpoint(Receiver, local_addr=("127.0.0.1", 0))
    return transport, rx, transport.get_extra_info("sockname")[:2]
