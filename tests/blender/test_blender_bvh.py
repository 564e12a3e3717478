"""The BVH of a capture in Debian's Blender (headless): it imports with ``import_anim.bvh``,
and the armature's joint positions per frame match the fused skeleton within 1 mm after the
documented conversion (docs/exporter.md, "Captures"): Blender (x, y, z) = Kinect (x, -z, y),
metres.

The captures are written by the exporter's own capture files (the code a running exporter
uses): a walking person (6 s of the simulator's natural motion at 30 Hz) and a second user
who has joints the fuser could not give in some frames, who leaves for a second, and whose
frames have a gap the exporter missed. One Blender process imports them all (Blender starts
slowly); its wall time is printed.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from fusionkit.formats.bvh import read_bvh
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.sim.body import DEFAULT_BUILDS, forward_kinematics
from fusionkit.sim.motion import MotionGenerator
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, PARENTS, ROOT, JointType
from fusionkit_services.exporter.capture_files import CaptureFiles

SCRIPT = Path(__file__).with_name("blender_bvh.py")
RATE_HZ = 30.0
FRAMES = int(6 * RATE_HZ)
#: Kinect camera space -> Blender world, as the importer's defaults give it (docs/exporter.md).
KINECT_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
J = JointType
#: User 5 misses these joints in frames 40..59 (the forearm and hand: held bones).
MISSING = (J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft)
ABSENT = range(100, 130)  # user 5 is not in these frames
GAP = range(150, 156)  # frames the exporter missed (no frame at all)


def _blender() -> str:
    path = shutil.which("blender")
    if path is None:
        pytest.skip("Blender is not installed (Debian: apt-get install blender; .ci/run does it)")
    return path


def _motion(build: int, seed: int, shift) -> np.ndarray:
    b = DEFAULT_BUILDS[build]
    gen = MotionGenerator("natural", b, np.random.default_rng(seed), fs=RATE_HZ)
    return forward_kinematics(b, gen.take(FRAMES)) + shift


def _user(uid: int, seq: int, t_ns: int, positions: np.ndarray) -> FusedUserMsg:
    return FusedUserMsg(
        uid,
        t_ns,
        seq,
        positions,
        np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1)),
        np.where(np.isnan(positions).any(-1), np.nan, 2.0),
        np.where(np.isnan(positions).any(-1), 0, 2).astype(np.int64),
        ("kinect-0",),
    )


@pytest.fixture(scope="module")
def captured(tmp_path_factory) -> dict:
    """The capture's folder and the fused positions each user's BVH frames stand for."""
    root = tmp_path_factory.mktemp("captures")
    walk = _motion(2, 11, (0.0, -0.8, 2.5))
    other = _motion(0, 12, (1.0, -0.8, 3.0))
    other[40:60, list(MISSING)] = np.nan
    files = CaptureFiles(root, "blender")
    frames = []
    for seq in range(FRAMES):
        if seq in GAP:
            continue
        t_ns = 1_000_000_000 + round(seq * 1e9 / RATE_HZ)
        users = [_user(2, seq, t_ns, walk[seq])]
        if seq not in ABSENT:
            users.append(_user(5, seq, t_ns, other[seq]))
        frames.append(
            FusedFrameMsg(
                t_ns,
                seq,
                t_ns,
                0,
                RATE_HZ,
                "joint",
                "weighted",
                True,
                ("kinect-0",),
                tuple(users),
            )  # fmt: skip
        )
    for k in range(0, len(frames), 12):  # as the exporter writes: a batch per flush
        files.write(frames[k : k + 12])
    summary = files.close()
    return {"folder": root / "blender", "summary": summary, "truth": {2: walk, 5: other}}


@pytest.fixture(scope="module")
def blender_run(captured, tmp_path_factory) -> dict:
    blender = _blender()
    out = tmp_path_factory.mktemp("blender") / "heads.json"
    bvhs = [str(captured["folder"] / u["bvh"]) for u in captured["summary"]["users"]]
    cmd = [blender, "-b", "--factory-startup", "--python", str(SCRIPT), "--", str(out), *bvhs]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    wall_s = time.monotonic() - t0
    assert proc.returncode == 0 and out.exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stdout[-3000:] + proc.stderr
    print(f"Blender: {len(bvhs)} BVH files imported and read back in {wall_s:.1f} s wall")
    return json.loads(out.read_text())


def _chain_ok(X: np.ndarray) -> np.ndarray:
    """(F, 25) the joint and every joint up to the root are finite (its bones not held)."""
    finite = np.isfinite(X).all(-1)
    ok = finite.copy()
    for j in range(JOINT_COUNT):
        p = j
        while p != ROOT:
            p = int(PARENTS[p])
            ok[:, j] &= finite[:, p]
    return ok


def test_documented_axis_conversion(blender_run):
    np.testing.assert_allclose(np.array(blender_run["axis_conversion"])[:3, :3], KINECT_TO_BLENDER)


def test_capture_bvh_in_blender_matches_the_fused_skeleton(captured, blender_run):
    for user in captured["summary"]["users"]:
        path = str(captured["folder"] / user["bvh"])
        got = blender_run["files"][path]
        motion = read_bvh(path)
        assert got["frames"] == motion.n_frames == user["frames"] == FRAMES - user["first_seq"]
        assert got["fps"] == pytest.approx(RATE_HZ, rel=1e-6)
        idx = [got["names"].index(n) for n in JOINT_NAMES]
        heads = np.array(got["heads"])[:, idx]  # (F, 25, 3) Blender world
        P = heads @ KINECT_TO_BLENDER  # back to Kinect camera space: p_k = M^T p_b
        X = captured["truth"][user["user_id"]][user["first_seq"] :]
        ok = _chain_ok(X)
        # frames without the user, and the gap, hold the last pose: compare those elsewhere
        held = np.zeros(len(X), dtype=bool)
        for r in (GAP, ABSENT if user["user_id"] == 5 else ()):
            held[[k - user["first_seq"] for k in r]] = True
        ok[held] = False
        err = np.linalg.norm(P - X, axis=-1)[ok]
        assert ok.sum() > 0.7 * ok.size  # most of the frames and joints are compared
        assert err.max() < 1e-3, f"user {user['user_id']}: {err.max() * 1e3:.3f} mm"
        print(f"user {user['user_id']}: Blender vs fused max {err.max() * 1e3:.4f} mm")
        # a held frame shows the pose before it
        first_held = min(GAP) - user["first_seq"]
        np.testing.assert_allclose(P[first_held], P[first_held - 1], atol=1e-6)
