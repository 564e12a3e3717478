"""The UDP JSON and VMC outputs inside the running exporter, on a real loopback mesh: the fused
frames published at 30 Hz (users 1 and 3, user 3 with NaN joints) come out as UDP JSON and as
VMC bundles at the feed's rate, user 1 driving the avatar."""

from __future__ import annotations

import json
import socket
import time
import urllib.request

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from fusionkit.export.humanoid import BONE_NAMES, kinect_to_unity
from fusionkit.export.vmc import BONE_POS, OK, TIME, floor_sample
from fusionkit.skeleton import JOINT_NAMES, JointType
from fusionkit_services.exporter.service import ExporterConfig
from tests.integration.exporter_mesh import MISSING, ExporterMesh, standing_joints
from tests.integration.meshutil import wait_until

pytestmark = [pytest.mark.integration]

#: Frames of the feed to collect.
FRAMES = 30


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _counters(mesh: ExporterMesh) -> dict:
    """The exporter's counters, its outputs' among them (``GET /api/v1/health``)."""
    with urllib.request.urlopen(f"{mesh.http}/api/v1/health", timeout=30) as r:
        return json.loads(r.read())["exporter"]


def _drain(s: socket.socket, into: list) -> int:
    while True:
        try:
            into.append((time.perf_counter(), s.recv(65535)))
        except BlockingIOError:
            return len(into)


@pytest.fixture(scope="module")
def received():
    udp, vmc = _socket(), _socket()
    cfg = ExporterConfig(
        captures=False,
        udp_targets=(f"127.0.0.1:{udp.getsockname()[1]}",),
        udp_joints="kinect",
        vmc_target=f"127.0.0.1:{vmc.getsockname()[1]}",
        vmc=True,
    )
    mesh = ExporterMesh(cfg).start()
    got_udp: list = []
    got_vmc: list = []
    try:

        def vmc_frames() -> int:
            _drain(udp, got_udp)
            _drain(vmc, got_vmc)
            return sum(d.count(TIME.encode()) for _, d in got_vmc)

        wait_until(
            lambda: vmc_frames() > 0,
            30,
            what="the first VMC frame",
            progress=mesh.published.__int__,
        )
        before = _counters(mesh)
        vmc_frames()  # what was sent before the read is not counted
        got_udp.clear()
        got_vmc.clear()
        wait_until(
            lambda: vmc_frames() >= FRAMES, 30, what=f"{FRAMES} VMC frames", progress=vmc_frames
        )
        after = _counters(mesh)
        vmc_frames()
        yield got_udp, got_vmc, {k: v - before.get(k, 0) for k, v in after.items()}
    finally:
        mesh.stop()
        udp.close()
        vmc.close()


def test_udp_json_of_both_users_parses_and_leaves_nan_joints_out(received):
    got_udp, _vmc, _sent = received
    tracks = {}
    for _, d in got_udp:
        assert len(d) <= 1472
        doc = json.loads(d, parse_constant=lambda c: pytest.fail(f"bare {c}"))
        for t in doc.get("pose_tracks", []):
            tracks.setdefault(t["id"], set()).update(t["joints"])
    assert sorted(tracks) == [1, 3]
    assert tracks[1] == set(JOINT_NAMES)
    assert tracks[3] == set(JOINT_NAMES) - {JOINT_NAMES[j] for j in MISSING}


def test_vmc_bundles_at_the_output_rate_with_user_1_driving(received):
    _udp, got_vmc, sent = received
    frames = []  # (arrival, bones) per /VMC/Ext/T
    for t, d in got_vmc:
        assert OscBundle.dgram_is_bundle(d)
        for m in OscBundle(d):
            if m.address == OK:
                assert list(m.params) == [1]
            elif m.address == TIME:
                frames.append((t, {}))
            elif m.address == BONE_POS and frames:
                frames[-1][1][m.params[0]] = list(m.params[1:])
    whole = [bones for _, bones in frames if set(bones) == set(BONE_NAMES)]
    assert len(whole) >= len(frames) - 1  # the first may have begun before the collection
    # what the output says it sent between the two counter reads arrived: the frames received
    # then, give or take the frames in flight at either read
    assert abs(len(frames) - sent["vmc_frames_sent"]) <= 2 + 0.1 * sent["vmc_frames_sent"]
    # it handled every frame the exporter offered it, sending or counting each as dropped
    handled = sent["vmc_frames_sent"] + sent["vmc_frames_dropped"]
    assert abs(sent["vmc_frames_offered"] - handled) <= 2
    hips = np.array(whole[-1]["Hips"][:3])
    user_1 = standing_joints(x=-0.5)  # user 1 stands at x = -0.5 m
    expected = kinect_to_unity(user_1[JointType.SpineBase]) - [0.0, floor_sample(user_1), 0.0]
    assert hips == pytest.approx(expected, abs=1e-3)  # its height above the floor under it
