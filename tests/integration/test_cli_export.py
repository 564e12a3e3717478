"""``fusionkit export RECORDING --bvh DIR --json DIR``: a simulated recording (2 sensors, one
person, 4 s) fused offline through the mesh's pipeline into the capture files. The fused
skeleton's bone lengths vary frame to frame (tracker noise), which a BVH's fixed offsets
cannot follow, so the BVH is held to what it promises: the root where the fused SpineBase is,
every bone pointing where the fused bone points, one frame per fused frame from the user's
first."""

from __future__ import annotations

import numpy as np
import pytest

from fusionkit.cli import main
from fusionkit.export.capture_json import read_capture
from fusionkit.formats.bvh import read_bvh
from fusionkit.sim.record import write_simulation
from fusionkit.sim.rig import default_rig
from fusionkit.skeleton import BONES, JOINT_NAMES, JointType

J = JointType
#: The joints a BVH joint with several children takes its twist from (bvh_writer).
TWIST = {
    J.SpineBase: (J.HipLeft, J.HipRight),
    J.SpineShoulder: (J.ShoulderLeft, J.ShoulderRight),
    J.WristLeft: (J.ThumbLeft,),
    J.WristRight: (J.ThumbRight,),
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    rec = d / "take.jsonl.gz"
    write_simulation(default_rig(n_sensors=2, n_people=1, motion="natural", seed=4), 4.0, rec)
    assert main(["export", str(rec), "--bvh", str(d / "bvh"), "--json", str(d / "json")]) == 0
    return d


def _positions(frame: dict, uid: int) -> np.ndarray | None:
    user = next((u for u in frame["users"] if u["user_id"] == uid), None)
    if user is None:
        return None
    return np.array([user["joints"][n]["position"] or [np.nan] * 3 for n in JOINT_NAMES])


def test_export_writes_the_capture_files(exported, capsys):
    cap = read_capture(exported / "json" / "frames.jsonl")
    assert cap.header["rate_hz"] == 30.0 and cap.header["name"] == "take.jsonl"
    # one fused frame per tick over the 4 s, ticks one period apart
    assert len(cap.frames) == pytest.approx(4 * 30, abs=3)
    t = np.array([f["t_ns"] for f in cap.frames])
    assert np.abs(np.diff(t) - 1e9 / 30).max() <= 1
    bvhs = sorted((exported / "bvh").glob("user-*.bvh"))
    assert bvhs, "no BVH written"
    compared = 0
    for path in bvhs:
        uid = int(path.stem.removeprefix("user-"))
        motion = read_bvh(path)
        first = next(k for k, f in enumerate(cap.frames) if _positions(f, uid) is not None)
        assert motion.n_frames == len(cap.frames) - first
        assert motion.frame_time == pytest.approx(1 / 30)
        P = motion.global_positions()[:, [motion.names.index(n) for n in JOINT_NAMES]]
        for k, frame in enumerate(cap.frames[first:]):
            X = _positions(frame, uid)
            if X is None:
                continue  # the user is absent: held
            finite = np.isfinite(X).all(-1)
            if finite[0]:
                np.testing.assert_allclose(P[k, 0], X[0], atol=2e-5)  # the root
            for parent, child in BONES:
                # a bone is exact when its joints (and its parent's twist pair) are fused
                if not finite[[parent, child, *TWIST.get(parent, ())]].all():
                    continue
                a, b = X[child] - X[parent], P[k, child] - P[k, parent]
                cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
                assert np.degrees(np.arccos(min(1.0, cos))) < 0.01, (k, JOINT_NAMES[child])
                compared += 1
    assert compared > 1000  # bones compared over the take
