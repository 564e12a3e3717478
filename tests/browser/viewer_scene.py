"""The scene the viewer's browser test shows: a fake fuser and registrar on a real session.

One user standing 2.6 m in front of the main sensor (its camera space: y up, floor 1 m below
the sensor), most joints rated 1.5 cm, the left hand 12 cm, ThumbRight not fused; a wand of 3
markers in the right hand (one rated 12 cm) and its rigid body; four sensors around the user,
registered, registered, converging, unregistered. :class:`FakeFuser` publishes them at 30 Hz in
the fuser's order, :func:`registration_state` is the registrar's latched state.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
from scipy.spatial.transform import Rotation

from fusionkit.geometry import RigidTransform
from fusionkit.mesh.bridge import LatchedPublisher, stream_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import (
    Diversity,
    FusedFrameMsg,
    FusedMarkersMsg,
    FusedUserMsg,
    RegistrationMsg,
    RegistrationStateMsg,
    RigidBodyMsg,
)
from fusionkit.skeleton import JOINT_COUNT, JointType
from tests.bodyutil import standing

__all__ = [
    "KEYS",
    "RATE_HZ",
    "SENSORS",
    "WAND",
    "WAND_OFFSETS",
    "FakeFuser",
    "frame",
    "markers",
    "registration_state",
    "user",
]

KEYS = KeySpace()
RATE_HZ = 30.0
#: The user stands this far in front of the main sensor, which is this high above the floor.
USER_Z_M, SENSOR_HEIGHT_M = 2.6, 1.0
#: Joints drawn red (12 cm, over the scale's 10 cm top) and one the fuser could not give.
RED_JOINTS = ("HandLeft", "HandTipLeft", "ThumbLeft", "WristLeft")
MISSING_JOINT = "ThumbRight"


def user(seq: int, t_ns: int) -> FusedUserMsg:
    """One standing user facing the main sensor, in its camera space (y up, floor at -1 m)."""
    pos = standing((0.0, USER_Z_M), heading=math.pi) - [0.0, SENSOR_HEIGHT_M, 0.0]
    err = np.full(JOINT_COUNT, 1.5)
    for name in RED_JOINTS:
        err[JointType[name]] = 12.0
    missing = JointType[MISSING_JOINT]
    pos[missing], err[missing] = np.nan, np.nan
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    contributors = np.where(np.isnan(err), 0, 2)
    return FusedUserMsg(7, t_ns, seq, pos, quats, err, contributors, ("kinect-0", "kinect-1"))


def frame(seq: int) -> FusedFrameMsg:
    t = time.time_ns()
    return FusedFrameMsg(
        t_ns=t - 100_000_000,
        seq=seq,
        t_published_ns=t,
        delay_ns=100_000_000,
        rate_hz=RATE_HZ,
        data_model="joint",
        approach="weighted",
        registered=True,
        sensors=("kinect-0", "kinect-1"),
        users=(user(seq, t - 100_000_000),),
    )


#: The rig: sensor id -> status; sensor k sits at 90 k degrees around the user, facing them.
SENSORS = {
    "kinect-0": "registered",
    "kinect-1": "registered",
    "kinect-2": "converging",
    "kinect-3": "unregistered",
}


def registration_state() -> RegistrationStateMsg:
    centre = np.array([0.0, 0.0, USER_Z_M])
    regs = []
    for k, (sid, status) in enumerate(SENSORS.items()):
        # sensor2main: turned k * 90 deg about y around the user, p = c + R (0 - c)
        R = Rotation.from_euler("y", 90 * k, degrees=True).as_matrix()
        t = centre + R @ (-centre)
        regs.append(
            RegistrationMsg(
                sensor_id=sid,
                main_sensor="kinect-0",
                status=status,
                transform=None
                if status == "unregistered"
                else RigidTransform(R, t, sid, "kinect-0"),
                source="main" if k == 0 else "none" if status == "unregistered" else "skeleton",
                path=() if status == "unregistered" else (sid,) if k == 0 else (sid, "kinect-0"),
                rms_cm=None if k == 0 or status == "unregistered" else 1.8,
                samples=0 if k == 0 else 500,
                diversity=Diversity((0.5, 0.3, 0.1), 6, False),
                frozen=False,
                revision=1,
                t_updated_ns=time.time_ns(),
            )
        )
    return RegistrationStateMsg(
        main_sensor="kinect-0",
        user_mode="pose",
        frozen=False,
        sensors=tuple(regs),
        t_ns=time.time_ns(),
        service="registrar",
        instance="t",
    )


#: A wand of 3 markers held in the user's right hand (offsets from the hand, m, world), one
#: of them rated 12 cm; the rigid body they define, turned 30 degrees about y.
WAND_OFFSETS = np.array([[0.0, 0.06, 0.0], [0.09, 0.12, 0.0], [-0.07, 0.15, 0.02]])
WAND_ERRORS_CM = np.array([1.0, 1.2, 12.0])
WAND = "wand"


def markers(seq: int, t_ns: int) -> tuple[FusedMarkersMsg, RigidBodyMsg]:
    hand = user(seq, t_ns).positions[JointType.HandRight]
    points = hand + WAND_OFFSETS
    fused = FusedMarkersMsg(
        t_ns=t_ns,
        seq=seq,
        t_published_ns=time.time_ns(),
        sensors=("kinect-0",),
        ids=np.array([4, 5, 6]),
        positions=points,
        errors_cm=WAND_ERRORS_CM,
        contributors=np.array([2, 2, 1]),
    )
    w, x, y, z = Rotation.from_euler("y", 30, degrees=True).as_quat(scalar_first=True)
    body = RigidBodyMsg(
        name=WAND,
        t_ns=t_ns,
        seq=seq,
        position=points.mean(axis=0),
        orientation=np.array([w, x, y, z]),
        error_cm=1.5,
        marker_ids=np.array([4, 5, 6]),
        confidence=0.9,
    )
    return fused, body


class FakeFuser:
    """Publishes, every 1/RATE_HZ s, a fused frame on ``{p}/fused/frame``, the fused markers
    on ``{p}/fused/markers`` and the wand's pose on ``{p}/fused/rigid/wand`` (latched), all of
    one tick; ``seq`` counts the ticks."""

    def __init__(self, session):
        self.frame_pub = stream_publisher(session, KEYS.fused_frame())
        self.markers_pub = stream_publisher(session, KEYS.fused_markers())
        self.wand_pub = LatchedPublisher(session, KEYS.fused_rigid(WAND))
        self.seq = 0
        self._task = asyncio.ensure_future(self._run())

    async def _run(self) -> None:
        while True:
            f = frame(self.seq)
            m, body = markers(self.seq, f.t_ns)
            # the fuser's order: the frame, then the tick's markers and rigid bodies
            self.frame_pub.put(f.encode())
            self.markers_pub.put(m.encode())
            self.wand_pub.put(body.encode())
            self.seq += 1
            await asyncio.sleep(1 / RATE_HZ)

    async def close(self) -> None:
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)
        self.frame_pub.undeclare()
        self.markers_pub.undeclare()
        self.wand_pub.close()
