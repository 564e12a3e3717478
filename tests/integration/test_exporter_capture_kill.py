"""A killed exporter mid-capture: the exporter runs as its own process (``python -m
fusionkit_services.exporter``) on a real loopback mesh, the test publishes a walking person's
fused frames at 30 Hz, starts a capture over REST, SIGKILLs the exporter, and reads what is on
disk: the BVH and the JSON are readable as they are and miss at most the last second of what
the exporter had received (its own count, read just before the kill; on a starved machine the
exporter itself may receive late, which is the mesh's lag, reported beside); the next
exporter's capture output repairs the capture and lists it as interrupted with its length."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time

import aiohttp
import numpy as np
import pytest

from fusionkit.export.capture_json import read_capture
from fusionkit.formats.bvh import read_bvh
from fusionkit.mesh.keys import KeySpace
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.mesh.session import close_session, open_session
from fusionkit.sim.body import DEFAULT_BUILDS, forward_kinematics
from fusionkit.sim.motion import MotionGenerator
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES
from fusionkit_services.exporter.capture import CaptureOutput
from tests.integration.meshutil import async_wait_until, free_port, loopback_pair

RATE_HZ = 30.0
USER = 2
#: Frames captured before the kill (2 s).
BEFORE_KILL = 60
#: What a killed exporter may lose (the issue's bound).
MAX_LOSS_S = 1.0


def _walk(n: int) -> np.ndarray:
    gen = MotionGenerator("natural", DEFAULT_BUILDS[1], np.random.default_rng(3), fs=RATE_HZ)
    X = forward_kinematics(DEFAULT_BUILDS[1], gen.take(n))
    return X - (0.0, 0.8, -2.5) - X[0, 0] * (1, 0, 1)  # in front of a camera 0.8 m up


T0_NS = time.time_ns()


def _frame(seq: int, positions: np.ndarray) -> FusedFrameMsg:
    t_ns = T0_NS + round(seq * 1e9 / RATE_HZ)  # the fuser's fused times: its tick schedule
    user = FusedUserMsg(
        USER,
        t_ns,
        seq,
        positions,
        np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1)),
        np.full(JOINT_COUNT, 2.0),
        np.full(JOINT_COUNT, 2, dtype=np.int64),
        ("kinect-0",),
    )
    return FusedFrameMsg(
        t_ns, seq, t_ns, 0, RATE_HZ, "joint", "weighted", True, ("kinect-0",), (user,)
    )


async def _run(tmp_path, motion: np.ndarray) -> dict:
    pair = loopback_pair()
    port = free_port()
    url = f"http://127.0.0.1:{port}/api/v1/captures"
    keys = KeySpace(pair.a.prefix)
    session = await open_session(pair.a)
    log = (tmp_path / "exporter.log").open("wb")
    cmd = [
        sys.executable, "-m", "fusionkit_services.exporter",
        "--connect", pair.seed, "--listen", "tcp/127.0.0.1:0", "--no-multicast",
        "--instance", "kill-test", "--http-port", str(port), "--no-compat", "--no-sensor-ws",
        "--capture-dir", str(tmp_path / "captures"),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    put_at: dict[int, float] = {}
    feeder = None
    try:
        pub = session.declare_publisher(keys.fused_frame())

        async def feed() -> None:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            for seq in range(len(motion)):
                await asyncio.sleep(max(0.0, t0 + seq / RATE_HZ - loop.time()))
                put_at[seq] = time.monotonic()
                pub.put(_frame(seq, motion[seq]).encode())

        # a guard against a hang (the exporter starts in a few s, slower on a loaded machine)
        await async_wait_until(
            lambda: pub.matching_status.matching or proc.poll() is not None, 90,
            what="the exporter's subscriber",
        )  # fmt: skip
        assert proc.poll() is None, (tmp_path / "exporter.log").read_text()
        feeder = asyncio.ensure_future(feed())
        async with aiohttp.ClientSession() as http:

            async def started() -> bool:
                try:
                    async with http.post(url, json={"name": "kill-1"}) as r:
                        assert r.status == 201, await r.text()
                        return True
                except aiohttp.ClientConnectionError:
                    return False  # not listening yet

            await async_wait_until(started, 60, interval_s=0.1, what="the capture to start")
            captured = [0, 0]

            async def enough() -> bool:
                async with http.get(f"{url}/kill-1") as r:
                    body = await r.json()
                captured[:] = body["frames"], body["frames_received"]
                return captured[0] >= BEFORE_KILL

            await async_wait_until(enough, 10, interval_s=0.05, progress=lambda: captured[0])
            # then kill between two flushes (one has just been written): 0.3 s of frames on
            target = captured[1] + round(0.3 * RATE_HZ)

            async def mid_flush() -> bool:
                await enough()
                return captured[1] >= target

            await async_wait_until(mid_flush, 10, interval_s=0.02, progress=lambda: captured[1])
        killed_at = time.monotonic()  # right after the exporter said what it had received
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if feeder is not None:
            feeder.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        log.close()
        await close_session(session)
    return {
        "killed_at": killed_at,
        "put_at": put_at,
        "code": proc.returncode,
        "received": captured[1],
    }


def test_killed_exporter_mid_capture_loses_at_most_the_last_second(tmp_path):
    motion = _walk(int(60 * RATE_HZ))
    run = asyncio.run(_run(tmp_path, motion))
    assert run["code"] == -signal.SIGKILL
    put_at, killed_at = run["put_at"], run["killed_at"]
    folder = tmp_path / "captures" / "kill-1"

    # the JSON as it is on disk: every whole line a frame, the last one recent
    cap = read_capture(folder / "frames.jsonl")
    seqs = [f["seq"] for f in cap.frames]
    assert len(seqs) >= BEFORE_KILL and seqs == sorted(seqs)
    first = seqs[0]
    # frames the exporter had received but not written, in seconds of capture
    json_loss_s = (run["received"] - len(seqs)) / RATE_HZ
    assert json_loss_s <= MAX_LOSS_S, f"the JSON lost the last {json_loss_s:.2f} s"
    mesh_lag_s = killed_at - put_at[first + run["received"] - 1]  # published -> received

    # the BVH as it is on disk: readable, its last frame recent, the joints where they were
    motion_bvh = read_bvh(folder / f"user-{USER}.bvh")
    # the user is in every frame: the BVH starts with the capture
    last = first + motion_bvh.n_frames - 1
    bvh_loss_s = (run["received"] - motion_bvh.n_frames) / RATE_HZ
    assert bvh_loss_s <= MAX_LOSS_S, f"the BVH lost the last {bvh_loss_s:.2f} s"
    P = motion_bvh.global_positions()[:, [motion_bvh.names.index(n) for n in JOINT_NAMES]]
    err = np.linalg.norm(P - motion[first : last + 1], axis=-1)
    assert err.max() < 1e-3, f"{err.max() * 1e3:.2f} mm"
    assert np.ptp(motion[first : last + 1], axis=0).max() > 0.05  # the person moved

    # the next exporter's capture output repairs it and lists it with its length
    async def restart() -> list[dict]:
        out = CaptureOutput(tmp_path / "captures")
        await out.start()
        try:
            return out.list_captures()
        finally:
            await out.stop()

    (listed,) = asyncio.run(restart())
    assert listed["state"] == "interrupted" and listed["frames"] == len(cap.frames)
    assert listed["duration_s"] == pytest.approx(cap.duration_s, abs=1e-3)
    assert listed["users"][0]["frames"] == read_bvh(folder / f"user-{USER}.bvh").n_frames
    print(
        f"lost on kill: JSON {json_loss_s:.2f} s, BVH {bvh_loss_s:.2f} s of what the exporter "
        f"had received; it received {mesh_lag_s:.2f} s behind the publisher"
    )
