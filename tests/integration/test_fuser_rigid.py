"""The fuser's markers and rigid bodies on real Zenoh sessions: marker candidates in, fused
markers and rigid bodies out; a body defined, refused, listed and removed at run time through
``{p}/rigid/command``; malformed candidates counted and dropped while fusing goes on.

The fuser runs in-process with its own session, hosting the mesh clock (mesh time is this
host's clock); the test's session is the seed and plays one sensor (unregistered: its camera
is the world) seeing a 4-marker body turning slowly and a stray reflection, at 30 fps.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from functools import partial

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.markers import definitions as defs_file
from fusionkit.mesh.bridge import AsyncSubscriber, aget, stream_publisher
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import (
    FusedMarkersMsg,
    MarkerFrameMsg,
    RigidBodyMsg,
    RigidCommandMsg,
    RigidDefinitionsMsg,
    ServiceStatsMsg,
)
from fusionkit.mesh.session import close_session, open_session
from fusionkit_services.fuser.service import SERVICE, FuserConfig
from fusionkit_services.fuser.service import main as fuser_main
from tests.integration.meshutil import async_wait_until, loopback_pair, run_service

pytestmark = [pytest.mark.integration]

KEYS = KeySpace()
CUBE = np.array(
    [
        [-0.161, -0.147, 0.037],
        [0.008, -0.003, -0.029],
        [0.131, 0.115, 0.034],
        [0.017, 0.057, -0.013],  # off the line of markers 1 and 2 (any three give a turn)
    ]
)
CUBE = CUBE - CUBE.mean(0)
CENTRE = np.array([0.1, 0.2, 2.4])
STRAY = np.array([[0.8, -0.3, 2.9]])


def pose(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The body's rotation (a slow turn) and its markers (4, 3) in the camera frame at t_s."""
    R = Rotation.from_rotvec([0.0, 0.3 * t_s, 0.1]).as_matrix()
    return R, CUBE @ R.T + CENTRE


async def feed(pub, stop: asyncio.Event, move: asyncio.Event, sent: list[int]) -> None:
    """The sensor: candidates of the body and the stray, 30 fps, 2 mm noise; the body is held
    still until ``move`` is set, then turns."""
    rng = np.random.default_rng(0)
    t0, seq = None, 0
    while not stop.is_set():
        if move.is_set() and t0 is None:
            t0 = time.monotonic()
        _, X = pose(0.0 if t0 is None else time.monotonic() - t0)
        P = np.vstack([X, STRAY]) + rng.normal(0, 0.002, (5, 3))
        blobs = (np.full((5, 2), 100.0), np.full(5, 30), np.full(5, 20))
        pub.put(MarkerFrameMsg("k0", seq, time.time_ns(), P, np.full(5, 0.4), *blobs).encode())
        seq += 1
        sent[0] = seq
        await asyncio.sleep(1 / 30)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fusionkit.cli", "rigid", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


async def _command(session, msg: RigidCommandMsg):
    (r,) = await aget(session, KEYS.rigid_command(), payload=msg.encode(), timeout_s=5)
    return RigidDefinitionsMsg.decode(r.payload) if r.ok else r.error


async def _counters(session) -> dict[str, int]:
    (r,) = await aget(session, KEYS.stats(SERVICE, "t"), timeout_s=2)
    return ServiceStatsMsg.decode(r.payload).counters


async def _take(sub: AsyncSubscriber, decode, into: list, timeout_s: float = 0.5) -> None:
    """Append the next message of ``sub``, decoded, if one comes within ``timeout_s``; else
    nothing (the caller's wait goes by the feed's progress: a loaded machine is slower)."""
    try:
        async with asyncio.timeout(timeout_s):
            r = await anext(aiter(sub))
    except TimeoutError:
        return
    into.append(decode(r.payload))


def test_markers_and_a_rigid_body_defined_at_run_time(tmp_path):
    path = tmp_path / "rigid.toml"
    cfg = FuserConfig(rigid_file=str(path))

    async def run():
        out: dict = {}
        pair = loopback_pair()
        session = await open_session(pair.a)
        stop, move, sent = asyncio.Event(), asyncio.Event(), [0]
        markers = AsyncSubscriber(session, KEYS.fused_markers(), maxlen=64)
        bodies = AsyncSubscriber(session, KEYS.fused_rigid(), maxlen=64)
        try:
            async with run_service(SERVICE, pair.b, partial(fuser_main, cfg=cfg)):
                await async_wait_until(
                    lambda: aget(session, KEYS.rigid_definitions(), timeout_s=1), 15, 0.05
                )
                pub = stream_publisher(session, KEYS.sensor_markers("k0"))
                task = asyncio.ensure_future(feed(pub, stop, move, sent))
                # 1) fused markers: the body's four and the stray, with stable ids
                seen: list[FusedMarkersMsg] = []

                async def five_markers():
                    await _take(markers, FusedMarkersMsg.decode, seen)
                    return len(seen) >= 10 and all(len(m) == 5 for m in seen[-10:])

                # progress: the fused frames seen, up to 300 (10 s of them without ten good
                # ones in a row fails; the feed's own count would wait forever)
                await async_wait_until(
                    five_markers, 10, 0, progress=lambda: min(len(seen), 300), what="5 markers"
                )
                out["ids"] = {tuple(m.ids) for m in seen[-10:]}
                # 2) the body defined from the markers seen now, held still: `fusionkit rigid
                # define` with the four fused ids near the body's markers (not the stray)
                last = seen[-1]
                _, X = pose(0.0)
                near = np.linalg.norm(last.positions[:, None] - X[None], axis=-1).min(1) < 0.02
                ids = ",".join(str(i) for i in last.ids[near])
                at = ("--connect", pair.seed)
                out["cli_define"] = await asyncio.to_thread(
                    _cli, "define", "cube", "--ids", ids, *at
                )
                # at once: the poses below would only time out without the body
                assert out["cli_define"].returncode == 0, out["cli_define"].stderr
                out["define"] = await _command(session, RigidCommandMsg("list"))
                out["file"] = defs_file.load_definitions(path, 0.015)
                move.set()
                # 3) an ambiguous one refused, naming the distances
                flat = np.array([[0, 0, 2.0], [0.1, 0, 2.0], [0, 0.105, 2.0]])
                out["refused"] = await _command(session, RigidCommandMsg("define", "flat", flat))
                out["unknown"] = await _command(session, RigidCommandMsg("remove", "nope"))
                # 4) the body's pose at every tick, while malformed candidates arrive too
                got: list[RigidBodyMsg] = []
                t_start = time.monotonic()
                pub.put(b'{"type":"markers","v":1,"sensor":"k0"}')

                async def poses():
                    await _take(bodies, RigidBodyMsg.decode, got)
                    return len(got) >= 20

                await async_wait_until(poses, 10, 0, progress=lambda: len(got), what="20 poses")
                out["poses"] = got
                out["t_fed"] = time.monotonic() - t_start
                out["query"] = await aget(session, KEYS.fused_rigid("*"), timeout_s=2)
                out["counters"] = await _counters(session)
                # 5) removed: the key goes away
                out["removed_now"] = await _command(session, RigidCommandMsg("remove", "cube"))
                out["cli_remove_again"] = await asyncio.to_thread(_cli, "remove", "cube", *at)
                out["removed"] = await _command(session, RigidCommandMsg("list"))

                async def gone():
                    return await aget(session, KEYS.fused_rigid("*"), timeout_s=1) == []

                await async_wait_until(gone, 10, 0.1)
                stop.set()
                await task
                pub.undeclare()
        finally:
            markers.close()
            bodies.close()
            await close_session(session)
        return out

    out = asyncio.run(run())
    assert len(out["ids"]) == 1  # the same five ids frame after frame
    assert out["cli_define"].returncode == 0, out["cli_define"].stderr
    assert "cube: 4 markers" in out["cli_define"].stdout
    assert isinstance(out["removed_now"], RigidDefinitionsMsg)
    assert out["cli_remove_again"].returncode == 1
    assert "no rigid body 'cube'" in out["cli_remove_again"].stderr
    assert isinstance(out["define"], RigidDefinitionsMsg)
    assert [b.name for b in out["define"].bodies] == ["cube"]
    assert [b.name for b in out["file"]] == ["cube"]
    assert isinstance(out["refused"], str) and "ambiguous distances" in out["refused"]
    assert isinstance(out["unknown"], str) and "no rigid body 'nope'" in out["unknown"]
    for p in out["poses"]:
        # the fused time lags the capture (delay); the body turns 0.3 rad/s: 1 cm is loose
        assert p.markers_used == 4 and p.name == "cube"
        assert np.linalg.norm(p.position - CENTRE) < 0.01
        # 1 - deviation / threshold (1.5 cm), 0 for a body held through a frame whose
        # markers were off by more (a kept body tolerates up to twice the threshold)
        assert 0 <= p.confidence <= 1
    # and well inside it at best: on a loaded machine the sensors' marker frames are
    # extrapolated apart in some frames (0.21 seen at load 15), not in all
    assert max(p.confidence for p in out["poses"]) > 0.5
    assert len(out["query"]) == 1 and out["query"][0].key == KEYS.fused_rigid("cube")
    c = out["counters"]
    assert c.get("decode_errors", 0) >= 1
    assert c["marker_frames_in"] > 0 and c["rigid_out"] >= 20
    assert out["removed"].bodies == ()
