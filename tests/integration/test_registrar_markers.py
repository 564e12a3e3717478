"""The registrar registers from markers (paper, "Extrinsic Registration": one marker captured
over time) on real Zenoh sessions: single-marker frames of two sensors register the second;
frames with several markers are counted and refused; a sensor whose method is ``skeleton``
takes no marker frame.

The test's session is the seed and plays two sensors that both see one marker waved through
the room (a new place every frame, both sensors' frames at the same instants, 2 mm of noise),
paced by the registrar's progress. kinect-1's true pose is known to the test only.
"""

from __future__ import annotations

import asyncio
from functools import partial

import numpy as np
import pytest

from fusionkit.evaluation.registration import transform_error
from fusionkit.geometry import RigidTransform, look_at
from fusionkit.mesh.bridge import aget, control_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import MarkerFrameMsg, RegistrationMsg, ServiceStatsMsg
from fusionkit.mesh.session import close_session, open_session
from fusionkit_services.registrar.markers import parse_methods
from fusionkit_services.registrar.service import SERVICE, RegistrarConfig
from fusionkit_services.registrar.service import main as registrar_main
from tests.integration.meshutil import (
    async_wait_until,
    loopback_pair,
    run_service,
    wait_subscribed,
)

pytestmark = [pytest.mark.integration]

KEYS = KeySpace()
#: kinect-1 -> kinect-0's camera (the world): 2.5 m to the side, looking at the room's centre.
CENTRE = np.array([0.0, 0.0, 2.5])
K1 = RigidTransform(look_at([2.5, 0.3, 2.5], CENTRE), [2.5, 0.3, 2.5], "kinect-1", "kinect-0")
#: Frames of each sensor at most before kinect-1 must be registered (2,000 are enough quiet).
MAX_FRAMES = 8000


def marker_frame(sensor: str, seq: int, t_ns: int, positions) -> MarkerFrameMsg:
    P = np.asarray(positions, dtype=float).reshape(-1, 3)
    m = len(P)
    ones = np.ones(m, np.int64)
    return MarkerFrameMsg(sensor, seq, t_ns, P, np.full(m, 0.5), np.zeros((m, 2)), ones, ones)


def frames(n: int, seed: int = 0):
    """n instants of one marker in the room seen by both sensors: [(t_ns, p0 (3,), p1 (3,))]."""
    rng = np.random.default_rng(seed)
    W = rng.uniform([-1.2, -0.8, 1.5], [1.2, 1.0, 3.5], (n, 3))
    P1 = (W - K1.translation) @ K1.rotation  # p_cam = R^T (p_world - t)
    noise = rng.normal(0, 0.002, (2, n, 3))
    return [
        (1_000_000_000 + k * 33_333_333, W[k] + noise[0, k], P1[k] + noise[1, k]) for k in range(n)
    ]


async def _counters(session) -> dict[str, int]:
    for r in await aget(session, KEYS.stats(SERVICE, "t"), timeout_s=2):
        if r.ok:
            return ServiceStatsMsg.decode(r.payload).counters
    return {}


def test_markers_register_a_sensor_and_several_markers_are_refused(tmp_path):
    cfg = RegistrarConfig(
        main_sensor="kinect-0",
        state_file=str(tmp_path / "registration.json"),
        methods="kinect-9=skeleton",
    )

    async def run():
        pair = loopback_pair()
        out: dict = {}
        session = await open_session(pair.a)
        try:
            async with run_service(
                SERVICE, pair.b, partial(registrar_main, cfg=cfg), stats_period_s=0.3
            ):
                await async_wait_until(lambda: _counters(session), 15, 0.05, what="the registrar")
                pubs = {
                    s: control_publisher(session, KEYS.sensor_markers(s))
                    for s in ("kinect-0", "kinect-1", "kinect-9")
                }
                for p in pubs.values():
                    await wait_subscribed(p)
                # two markers at once: refused (which is which needs a registration)
                two = marker_frame("kinect-1", 0, 1, [[0, 0, 2.0], [0.1, 0, 2.0]])
                pubs["kinect-1"].put(two.encode())
                pubs["kinect-9"].put(marker_frame("kinect-9", 0, 1, [[0, 0, 2.0]]).encode())
                sent = 0
                counters: dict[str, int] = {}

                async def taken(n):
                    counters.update(await _counters(session))
                    return counters.get("marker_frames_in", 0) >= n - 50

                async def status():
                    for r in await aget(session, KEYS.registration("kinect-1"), timeout_s=1):
                        if r.ok:
                            return RegistrationMsg.decode(r.payload)
                    return None

                # The sensors keep capturing until kinect-1 is registered, as real ones do: a
                # pair settles on two solves in a row that agree, and the registrar solves only
                # when frames came in since its last solve (a loaded machine may take the
                # first 2,000 frames in before it solves twice).
                reg = None
                for seq, (t, p0, p1) in enumerate(frames(MAX_FRAMES)):
                    for sensor, p in (("kinect-0", p0), ("kinect-1", p1)):
                        pubs[sensor].put(marker_frame(sensor, seq, t, p).encode())
                        sent += 1
                    if sent % 400 == 0:  # paced by what the registrar has taken
                        await async_wait_until(
                            partial(taken, sent),
                            10,
                            0.02,
                            progress=lambda: counters.get("marker_frames_in"),
                        )
                        reg = await status()
                        if sent >= 4000 and reg is not None and reg.status == "registered":
                            break
                assert reg is not None and reg.status == "registered", (
                    f"kinect-1 not registered after {sent // 2} frames of each sensor: "
                    f"{reg and (reg.status, reg.notes)}; counters {counters}"
                )
                out["reg"] = reg
                out["counters"] = await _counters(session)
                for p in pubs.values():
                    p.undeclare()
        finally:
            await close_session(session)
        return out

    out = asyncio.run(run())
    reg = out["reg"]
    assert reg.source == "marker"
    rot_deg, trans_cm = transform_error(reg.transform, K1)
    print(f"marker registration: {rot_deg:.3f} deg, {trans_cm:.3f} cm")
    assert rot_deg < 0.5 and trans_cm < 1.0, (rot_deg, trans_cm)
    c = out["counters"]
    assert c["marker_frames_refused"] == 1
    assert c["marker_frames_unused"] == 1  # kinect-9 registers from skeletons only
    assert c["marker_frames_in"] >= 3900


def test_methods_are_checked_naming_the_item():
    assert parse_methods("kinect-2=marker, kinect-3=skeleton") == {
        "kinect-2": "marker",
        "kinect-3": "skeleton",
    }
    with pytest.raises(ValueError, match=r"methods\[k2\]: expected one of skeleton, marker, both"):
        parse_methods("k2=icp")
    with pytest.raises(ValueError, match="expected SENSOR=METHOD"):
        parse_methods("k2")
    with pytest.raises(ValueError, match="method: expected one of"):
        RegistrarConfig(method="icp")
