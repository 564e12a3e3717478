"""marker-extract on real Zenoh sessions: rendered IR + depth frames in, marker candidates out.

The test plays kinect-capture: it answers the sensor's info query (the intrinsics of a real
Kinect v2 calibration) and puts image frames rendered by the simulator; the service runs in
this event loop with its own session (``meshutil.run_service``). Each frame is put only once
the previous one came back, so nothing is dropped for speed and every frame is accounted for.
"""

from __future__ import annotations

import asyncio
import contextlib
from functools import partial

import numpy as np
import pytest
import zenoh

from fusionkit.frames import SensorInfo
from fusionkit.mesh.bridge import AsyncQueryable, AsyncSubscriber, aget, stream_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import MarkerFrameMsg, SensorInfoMsg, ServiceStatsMsg
from fusionkit.mesh.messages.images import ImageFrameMsg
from fusionkit.mesh.session import close_session, open_session
from fusionkit.sim.ir_images import SensorImager
from fusionkit.sim.rig import default_rig
from fusionkit_services.marker_extract.service import ExtractConfig
from fusionkit_services.marker_extract.service import main as extract_main
from tests.integration.meshutil import async_wait_until, loopback_pair, run_service

pytestmark = [pytest.mark.integration]

KEYS = KeySpace()
SENSOR = "kinect-0"
#: Seconds a wait may go without progress before it fails (a hang guard, not a speed claim).
STALL_S = 20.0
MARKER = np.array([0.15, -0.05, 2.2, 0.02])  # camera space (m) and diameter
SPOT = np.array([-0.4, 0.2, 3.0, 0.02])  # a static shiny fitting


@pytest.fixture(scope="module")
def imager():
    spec = default_rig(1, 1).sensors[0]
    return SensorImager(spec.intrinsics, spec.cam2world, seed=5)


class _Capture:
    """The capture side of the test: the info queryable and the image publisher."""

    def __init__(self, session: zenoh.Session, imager: SensorImager):
        self.imager, self.seq = imager, 0
        info = SensorInfoMsg(SensorInfo(SENSOR, "sim-serial", imager.intr)).encode()

        async def answer(_q):
            return [(KEYS.sensor_info(SENSOR), info)]

        self.info = AsyncQueryable(session, KEYS.sensor_info(SENSOR), answer)
        self.pub = stream_publisher(
            session, KEYS.sensor_images(SENSOR), encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM
        )

    def frame(self, reflectors: np.ndarray) -> bytes:
        ir, depth, _ = self.imager.render(reflectors)
        self.seq += 1
        return ImageFrameMsg(SENSOR, self.seq, 1_000_000 * self.seq, ir, depth).encode()

    def close(self) -> None:
        self.pub.undeclare()
        self.info.close()


async def _stats(session) -> dict[str, int]:
    for r in await aget(session, KEYS.stats("marker-extract", "t")):
        if r.ok:
            return dict(ServiceStatsMsg.decode(r.payload).counters)
    return {}


async def _read(sub: AsyncSubscriber, got: list) -> None:
    async for r in sub:
        got.append(MarkerFrameMsg.decode(r.payload))


async def _exchange(cap: _Capture, payload: bytes, got: list) -> None:
    """Put one good frame until its markers come back (the first ones wait for the info)."""
    want = cap.seq

    async def back():
        if got and got[-1].seq == want:
            return True
        cap.pub.put(payload)
        await asyncio.sleep(0.2)
        return False

    await async_wait_until(back, STALL_S, what=f"markers of frame {want}")


@contextlib.asynccontextmanager
async def _capture_side(settings, imager):
    """The test's session: the capture side and a reader of the markers."""
    session = await open_session(settings)
    cap = _Capture(session, imager)
    sub = AsyncSubscriber(session, KEYS.sensor_markers(SENSOR), maxlen=64)
    got: list[MarkerFrameMsg] = []
    reader = asyncio.ensure_future(_read(sub, got))
    try:
        yield session, cap, got
    finally:
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await reader
        sub.close()
        cap.close()
        await close_session(session)


def test_candidates_come_back_and_bad_frames_are_counted_and_dropped(imager):
    async def run():
        peer_a, peer_b = loopback_pair()
        cfg = ExtractConfig(marker_radius_m=0.01)
        async with (
            run_service("marker-extract", peer_b, partial(extract_main, cfg=cfg)),
            _capture_side(peer_a, imager) as (session, cap, got),
        ):
            await _exchange(cap, cap.frame(MARKER[None]), got)
            # hostile input: junk, a truncated frame, a frame of the wrong size
            good = cap.frame(MARKER[None])
            cap.pub.put(b"not an image")
            cap.pub.put(good[:-10])
            small = ImageFrameMsg(
                SENSOR, 999, 1, np.zeros((100, 80), np.uint16), np.zeros((100, 80), np.uint16)
            )
            cap.pub.put(small.encode())
            await async_wait_until(
                _counted(session, "decode_errors", 2), STALL_S, what="2 decode errors"
            )
            await async_wait_until(
                _counted(session, "frames_wrong_size", 1), STALL_S, what="a wrong-size frame"
            )
            # the service keeps running: the next good frames come back
            for _ in range(3):
                await _exchange(cap, cap.frame(MARKER[None]), got)
            # the debug image, on request: the last frame as the extraction saw it
            replies = await aget(session, KEYS.markers_debug(SENSOR))
            debug = ImageFrameMsg.decode(replies[0].payload)
            return list(got), await _stats(session), debug

    got, stats, debug = asyncio.run(run())
    assert all(len(m) == 1 for m in got)
    assert debug.seq == got[-1].seq and set(np.unique(debug.ir)) <= {0, 8191}
    u, v = np.round(got[-1].blob_uv[0]).astype(int)
    assert debug.ir[v, u] == 8191 and (debug.ir > 0).sum() == got[-1].blob_area[0]
    for m in got:
        assert np.linalg.norm(m.positions[0] - MARKER[:3]) < 0.01
        assert m.errors_cm[0] > 0 and m.corona_samples[0] >= 4
    assert stats["decode_errors"] >= 2 and stats["frames_wrong_size"] >= 1
    assert stats.get("frames_refused", 0) == 0


def test_the_mask_learned_at_start_hides_a_stray_reflection(imager):
    async def run():
        peer_a, peer_b = loopback_pair()
        cfg = ExtractConfig(learn_mask_frames=5)
        async with (
            run_service("marker-extract", peer_b, partial(extract_main, cfg=cfg)),
            _capture_side(peer_a, imager) as (session, cap, got),
        ):
            # the learning frames: only the stray spot in view (put until all 5 were used)
            async def learned():
                stats = await _stats(session)
                if stats.get("mask_frames", 0) >= 5:
                    return True
                cap.pub.put(cap.frame(SPOT[None]))
                await asyncio.sleep(0.1)
                return False

            await async_wait_until(learned, STALL_S, what="5 mask frames")
            both = np.stack([SPOT, MARKER])
            for _ in range(3):
                await _exchange(cap, cap.frame(both), got)
            return list(got)

    got = asyncio.run(run())
    frames = [m for m in got if len(m)]
    assert frames, "no marker frame after the mask was learned"
    for m in got:
        assert len(m) == 1  # the marker, never the spot
        assert np.linalg.norm(m.positions[0] - MARKER[:3]) < 0.02


def _counted(session, name: str, n: int):
    async def check():
        return (await _stats(session)).get(name, 0) >= n

    return check


def test_from_simulated_capture_images_to_marker_candidates():
    """kinect-capture (sim, one sensor, ``images``) -> marker-extract, with the mesh clock."""
    from fusionkit_services.kinect_capture.service import CaptureConfig
    from fusionkit_services.kinect_capture.service import main as capture_main
    from fusionkit_services.mesh_clock.service import main as clock_main

    async def run():
        clock, peer = loopback_pair()
        # every image sent however late (max_lateness_s None): the path from the images to the
        # candidates is under test, not the pacing, and a loaded machine renders late
        cap = CaptureConfig(
            sensors=1,
            people=1,
            seed=3,
            clock_samples=4,
            truth=False,
            images=True,
            max_lateness_s=None,
        )
        async with (
            run_service("mesh-clock", clock, clock_main),
            run_service("marker-extract", peer, partial(extract_main, cfg=ExtractConfig())),
            run_service("kinect-capture", peer, partial(capture_main, cfg=cap)),
        ):
            session = await open_session(peer)
            sub = AsyncSubscriber(session, KEYS.sensor_markers(SENSOR), maxlen=256)
            got: list[MarkerFrameMsg] = []
            reader = asyncio.ensure_future(_read(sub, got))
            try:
                await async_wait_until(
                    lambda: len(got) >= 30, STALL_S, what="30 marker frames", progress=got.__len__
                )
            finally:
                reader.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await reader
                sub.close()
                await close_session(session)
            return got

    got = asyncio.run(run())
    seqs = [m.seq for m in got]
    assert seqs == sorted(seqs)  # in capture order, one message per image frame
    # the person carries the wand and wears the headset: markers in most frames, in the room
    assert sum(len(m) >= 2 for m in got) >= len(got) // 2
    for m in got:
        assert ((m.positions[:, 2] > 0.4) & (m.positions[:, 2] < 6.0)).all()
        assert (m.errors_cm > 0).all()


def test_a_mask_learned_on_command_hides_a_stray_and_clear_brings_it_back(imager):
    from fusionkit.mesh.messages import MarkerMaskMsg

    async def command(session, msg: MarkerMaskMsg) -> list[MarkerMaskMsg]:
        replies = await aget(session, KEYS.markers_mask(), payload=msg.encode())
        assert all(r.ok for r in replies), [r.error for r in replies]
        return [MarkerMaskMsg.decode(r.payload) for r in replies]

    async def run():
        peer_a, peer_b = loopback_pair()
        async with (
            run_service("marker-extract", peer_b, partial(extract_main, cfg=ExtractConfig())),
            _capture_side(peer_a, imager) as (session, cap, got),
        ):
            both = np.stack([SPOT, MARKER])
            await _exchange(cap, cap.frame(both), got)
            before = got[-1]
            # a bad command is refused, naming what is wrong; the service goes on
            bad = await aget(session, KEYS.markers_mask(), payload=b'{"type":"marker_mask"}')
            assert bad and not bad[0].ok and "v: missing" in (bad[0].error or "")
            states = await command(session, MarkerMaskMsg("learn", SENSOR, 5))
            assert states[0].frames == 5

            async def learned():
                (state,) = await command(session, MarkerMaskMsg("state", SENSOR))
                if state.frames == 0:
                    return state
                cap.pub.put(cap.frame(SPOT[None]))
                await asyncio.sleep(0.1)
                return None

            state = await async_wait_until(learned, STALL_S, what="the mask learned")
            await _exchange(cap, cap.frame(both), got)
            masked = got[-1]
            (cleared,) = await command(session, MarkerMaskMsg("clear", SENSOR))
            await _exchange(cap, cap.frame(both), got)
            return before, state, masked, cleared, got[-1]

    before, state, masked, cleared, after = asyncio.run(run())
    assert len(before) == 2  # the spot looks like a marker
    assert state.masked_px > 0
    assert len(masked) == 1 and np.linalg.norm(masked.positions[0] - MARKER[:3]) < 0.02
    assert cleared.masked_px == 0
    assert len(after) == 2
