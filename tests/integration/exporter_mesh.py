"""A running exporter on a real loopback mesh, for the exporter's tests (any output's may reuse it).

``ExporterMesh`` runs, in a background thread with its own event loop: the test's seed session,
the exporter (``meshutil.run_service``, its own session connected to the seed) on free ports,
and a feeder that publishes fused frames on ``{p}/fused/frame`` at ``rate_hz`` (two standing
users, ids 1 and 3; user 3 has joints the fuser could not give, NaN) with the tick's fused
markers and a rigid body, and one sensor's raw
bodies, marker candidates and (small) images on ``{p}/sensors/kinect-1/...``; ``start()``
returns once the exporter has a fused frame and the sensor's bodies. The test's own clients
(aiohttp) run in the main thread, in ``asyncio.run``. Use it as a module-scoped fixture: one
mesh for many tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace
from functools import partial
from typing import Any, TypeVar

import numpy as np

from fusionkit.frames import Body, BodyFrame
from fusionkit.mesh.messages import (
    BodyFrameMsg,
    FusedFrameMsg,
    FusedMarkersMsg,
    FusedUserMsg,
    MarkerFrameMsg,
    RigidBodyMsg,
)
from fusionkit.mesh.messages.images import ImageFrameMsg
from fusionkit.sim.body import DEFAULT_BUILDS, PoseControls, forward_kinematics
from fusionkit.sim.motion import rest_state
from fusionkit.skeleton import JOINT_COUNT, JointType
from fusionkit_services.exporter.service import SERVICE, ExporterConfig
from fusionkit_services.exporter.service import main as exporter_main
from tests.integration.meshutil import async_wait_until, free_port, loopback_pair, run_service

__all__ = ["ExporterMesh", "fused_frame", "standing_joints"]

T = TypeVar("T")
SENSOR = "kinect-1"
#: Joints user 3 has no position for (NaN in the message, null on the wire).
MISSING = (JointType.HandTipLeft, JointType.ThumbLeft)


def standing_joints(x: float = 0.0, z: float = 2.5) -> np.ndarray:
    """(25, 3) metres: a person standing ``z`` m in front of a camera 0.8 m above the floor."""
    b = DEFAULT_BUILDS[0]
    rest = rest_state(b)
    one = partial(np.full, (1,), dtype=float)
    leg = np.array([[0.0, -(b.thigh + b.shank), 0.0]])
    c = PoseControls(
        root=np.array([[x, b.pelvis_height - 0.8, z]]),
        heading=one(np.pi),  # facing the camera
        lean_fwd=one(0.0),
        lean_side=one(0.0),
        twist=one(0.0),
        hand_l=rest.hand_l[None],
        hand_r=rest.hand_r[None],
        ankle_l=leg,
        ankle_r=leg,
        head_pitch=one(0.0),
    )
    return forward_kinematics(b, c)[0]


def _user(uid: int, seq: int, t_ns: int, positions: np.ndarray) -> FusedUserMsg:
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    errors = np.full(JOINT_COUNT, 2.5)
    errors[np.isnan(positions).any(axis=1)] = np.nan
    contributors = np.where(np.isnan(positions).any(axis=1), 0, 2).astype(np.int64)
    return FusedUserMsg(uid, t_ns, seq, positions, quats, errors, contributors, ("kinect-0",))


def fused_frame(seq: int, t_ns: int, n_users: int = 2) -> FusedFrameMsg:
    """Frame ``seq``: users 1 (at x = -0.5 m) and 3 (x = +0.5 m, joints MISSING are NaN)."""
    users = []
    for uid, x in ((1, -0.5), (3, 0.5))[:n_users]:
        p = standing_joints(x=x)
        if uid == 3:
            p[list(MISSING)] = np.nan
        users.append(_user(uid, seq, t_ns, p))
    return FusedFrameMsg(
        t_ns=t_ns,
        seq=seq,
        t_published_ns=t_ns + 36_000_000,
        delay_ns=35_000_000,
        rate_hz=30.0,
        data_model="bone",
        approach="weighted",
        registered=True,
        sensors=("kinect-0", "kinect-1"),
        users=tuple(users),
    )


def _bodies(seq: int) -> BodyFrameMsg:
    p = standing_joints(x=0.1, z=3.0)
    body = Body(
        tracking_id=72057594037930000 + 7,
        positions=p,
        states=np.full(JOINT_COUNT, 2, dtype=np.int8),
        orientations=np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1)),
    )
    return BodyFrameMsg(BodyFrame(SENSOR, seq, time.time_ns(), (body,)), t_sent_ns=time.time_ns())


#: The sensor's two marker candidates: camera space (m), error (cm), blob centre (px), area.
MARKERS = (((0.1, 0.2, 2.0), 0.8, (100.5, 80.25), 49), ((-0.3, 0.0, 3.1), 1.6, (300.0, 200.0), 16))
#: Its images (small: the port's behaviour does not depend on the size): IR above the marker
#: threshold in the top-left quarter, depth = 1000 + column (mm).
IMAGE_SHAPE = (48, 64)


def _markers(seq: int) -> MarkerFrameMsg:
    return MarkerFrameMsg(
        SENSOR,
        seq,
        time.time_ns(),
        positions=np.array([m[0] for m in MARKERS]),
        errors_cm=np.array([m[1] for m in MARKERS]),
        blob_uv=np.array([m[2] for m in MARKERS]),
        blob_area=np.array([m[3] for m in MARKERS], dtype=np.int64),
        corona_samples=np.array([10, 10], dtype=np.int64),
    )


def _images(seq: int) -> ImageFrameMsg:
    h, w = IMAGE_SHAPE
    ir = np.full(IMAGE_SHAPE, 100, dtype=np.uint16)
    ir[: h // 2, : w // 2] = 8000
    depth = np.tile(1000 + np.arange(w, dtype=np.uint16), (h, 1))
    return ImageFrameMsg(SENSOR, seq, time.time_ns(), ir, depth)


#: The fuser's markers of every tick: ids, positions (m, world), errors (cm).
FUSED_MARKERS = ((4, (0.0, 1.0, 2.0), 0.5), (7, (0.1, 1.0, 2.0), 0.7), (9, (0.0, 1.1, 2.0), 0.6))
#: The rigid body made of them ("wand", 4 markers), found at every tick; its 4th not seen (-1).
RIGID = "wand"


def _fused_markers(seq: int, t_ns: int) -> FusedMarkersMsg:
    return FusedMarkersMsg(
        t_ns,
        seq,
        t_ns + 36_000_000,
        ("kinect-0",),
        ids=np.array([m[0] for m in FUSED_MARKERS], dtype=np.int64),
        positions=np.array([m[1] for m in FUSED_MARKERS]),
        errors_cm=np.array([m[2] for m in FUSED_MARKERS]),
        contributors=np.array([2, 2, 1], dtype=np.int64),
    )


def _rigid(seq: int, t_ns: int) -> RigidBodyMsg:
    return RigidBodyMsg(
        RIGID,
        t_ns,
        seq,
        position=np.array([0.05, 1.0, 2.0]),
        orientation=np.array([1.0, 0.0, 0.0, 0.0]),
        error_cm=0.6,
        marker_ids=np.array([4, 7, 9, -1], dtype=np.int64),
        confidence=0.9,
    )


class ExporterMesh:
    """See the module doc. ``start()`` / ``stop()``; ``run(coro_fn)`` runs on the mesh loop.

    cfg: the exporter's config (its ports are replaced by free ones: ``http_port`` etc. say
    which). published: frames put so far; put_times: seq -> ``time.perf_counter_ns()`` of its
    put (bounded to the last 4096).
    """

    def __init__(self, cfg: ExporterConfig | None = None, rate_hz: float = 30.0):
        self.cfg = replace(
            cfg or ExporterConfig(),
            fusionkit_port=free_port(),
            sensor_port=free_port(),
            http_port=free_port(),
        )
        self.rate_hz = rate_hz
        self.published = 0
        self.put_times: dict[int, int] = {}
        self.paused = False
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._main: Any = None
        self.session: Any = None
        self.keys: Any = None

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.cfg.http_port}"

    def run(self, fn: Callable[[], Awaitable[T]], timeout_s: float = 60.0) -> T:
        return asyncio.run_coroutine_threadsafe(fn(), self._loop).result(timeout_s)

    def start(self) -> ExporterMesh:
        self._thread.start()
        self._main = asyncio.run_coroutine_threadsafe(self._serve(), self._loop)
        deadline = time.monotonic() + 60
        while not self._ready.wait(0.05):
            if self._main.done():
                self._main.result()  # raises what went wrong
                raise AssertionError("the exporter mesh ended before it was ready")
            if time.monotonic() > deadline:
                raise AssertionError("the exporter mesh did not start within 60 s")
        return self

    def stop(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        with contextlib.suppress(Exception):
            self._main.result(30)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        self._loop.close()

    async def _serve(self) -> None:
        from fusionkit.mesh.keys import KeySpace
        from fusionkit.mesh.session import close_session, open_session

        self._stop = asyncio.Event()
        pair = loopback_pair()
        self.keys = KeySpace(pair.a.prefix)
        self.session = await open_session(pair.a)
        try:
            async with run_service(
                SERVICE, pair.b, partial(exporter_main, cfg=self.cfg), stats_period_s=0.5
            ):
                pub = self.session.declare_publisher(self.keys.fused_frame())
                raw = {
                    "bodies": self.session.declare_publisher(self.keys.sensor_bodies(SENSOR)),
                    "markers": self.session.declare_publisher(self.keys.sensor_markers(SENSOR)),
                    "images": self.session.declare_publisher(self.keys.sensor_images(SENSOR)),
                    "markers_fused": self.session.declare_publisher(self.keys.fused_markers()),
                    "rigid": self.session.declare_publisher(self.keys.fused_rigid(RIGID)),
                }
                await async_wait_until(
                    lambda: pub.matching_status.matching, 30, what="the exporter's subscriber"
                )
                await self._wait_http()
                feeder = asyncio.ensure_future(self._feed(pub, raw))
                await self._wait_fed()
                self._ready.set()
                await self._stop.wait()
                feeder.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await feeder
                pub.undeclare()
                for p in raw.values():
                    p.undeclare()
        finally:
            await close_session(self.session)

    async def _wait_http(self) -> None:
        async def up() -> bool:
            try:
                _r, w = await asyncio.open_connection("127.0.0.1", self.cfg.http_port)
            except OSError:
                return False
            w.close()
            return True

        await async_wait_until(up, 30, what="the exporter's HTTP port")

    async def _wait_fed(self) -> None:
        """Until the exporter has a fused frame and the sensor's raw frames."""
        import aiohttp

        async with aiohttp.ClientSession() as http:

            async def fed() -> bool:
                async with http.get(f"{self.http}/api/v1/sensors") as r:
                    sensors = (await r.json())["sensors"]
                async with http.get(f"{self.http}/api/v1/frame") as r:
                    return r.status == 200 and any(s["sensor_id"] == SENSOR for s in sensors)

            await async_wait_until(
                fed, 30, 0.05, what="the exporter to get frames", progress=lambda: self.published
            )

    async def _feed(self, pub, raw) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        t0, k = loop.time(), 0
        while True:
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - loop.time()))
            if self.paused:
                continue
            seq = self.published
            self.put_times[seq] = time.perf_counter_ns()
            self.put_times.pop(seq - 4096, None)
            t_ns = time.time_ns()
            # the tick's markers and rigid body, then its frame
            raw["markers_fused"].put(_fused_markers(seq, t_ns).encode())
            raw["rigid"].put(_rigid(seq, t_ns).encode())
            pub.put(fused_frame(seq, t_ns).encode())
            raw["bodies"].put(_bodies(seq).encode())
            raw["markers"].put(_markers(seq).encode())
            raw["images"].put(_images(seq).encode())
            self.published += 1

    def put_raw(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` from the test's session (malformed input, ...)."""

        async def put() -> None:
            self.session.put(key, payload)

        self.run(put)
