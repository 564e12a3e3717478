"""The UDP JSON output on real sockets: several people (one with NaN joints) and a small MTU
to two listening targets and one where nobody listens."""

from __future__ import annotations

import asyncio
import json
import socket
from collections import defaultdict

import pytest

from fusionkit.skeleton import JOINT_NAMES, JointType
from fusionkit_services.exporter.outputs_udp import UdpOutput, check_options, parse_target
from tests.integration.exporter_datagrams import FRAME_NS, open_receiver, posed_frame, posed_user
from tests.integration.meshutil import async_wait_until

pytestmark = [pytest.mark.integration]

J = JointType
MTU = 600
PEOPLE = 5
#: Person 2 has no position for these (NaN in the frame).
MISSING = (J.Head, J.HandTipLeft, J.FootRight)
FRAMES = 45


def _strict(packet: bytes) -> dict:
    def refuse(name):
        raise AssertionError(f"a bare {name} in {packet[:80]!r}")

    return json.loads(packet, parse_constant=refuse)


def _closed_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _stream() -> tuple[UdpOutput, list]:
    """FRAMES frames at 30 Hz to two receivers and a closed port; (output, receivers)."""
    opened = [await open_receiver() for _ in range(2)]
    targets = [addr for _, _, addr in opened] + [("127.0.0.1", _closed_udp_port())]
    out = UdpOutput(targets, mtu=MTU, joint_set="kinect")
    await out.start()
    try:
        for seq in range(FRAMES):
            users = [
                posed_user(uid, seq, x=0.8 * uid, missing=MISSING if uid == 2 else ())
                for uid in range(PEOPLE)
            ]
            out.offer(posed_frame(seq, users))
            await asyncio.sleep(1 / 30)

        def done() -> bool:  # every datagram sent to a live target arrived (loopback)
            per_target = out.stats()["datagrams_sent"] / len(targets)
            return all(len(rx.datagrams) >= per_target for _, rx, _ in opened) and (
                out.stats()["frames_sent"] + out.stats()["frames_dropped"] == FRAMES
            )

        await async_wait_until(
            done, 10, what="every datagram", progress=lambda: len(opened[0][1].datagrams)
        )
        return out, [rx for _, rx, _ in opened]
    finally:
        await out.stop()
        for t, _, _ in opened:
            t.close()


@pytest.fixture(scope="module")
def streamed():
    return asyncio.run(_stream())


def test_every_packet_parses_as_strict_json_within_the_mtu_one_person_each(streamed):
    _out, receivers = streamed
    for rx in receivers:
        assert rx.datagrams
        for d in rx.datagrams:
            assert len(d) <= MTU
            doc = _strict(d)
            if "pose_tracks" in doc:  # one person (or part of one) per datagram
                assert len(doc["pose_tracks"]) == 1


def test_every_sent_frame_carries_every_person_whole_and_nan_joints_left_out(streamed):
    out, receivers = streamed
    for rx in receivers:
        joints: dict[int, dict[int, set]] = defaultdict(lambda: defaultdict(set))
        for d in rx.datagrams:
            doc = _strict(d)
            for track in doc.get("pose_tracks", []):
                joints[doc["header"]["seq"]][track["id"]] |= set(track["joints"])
        assert len(joints) == out.stats()["frames_sent"]
        for seq, people in joints.items():
            assert sorted(people) == list(range(PEOPLE)), seq
            for uid, names in people.items():
                gone = {JOINT_NAMES[j] for j in MISSING} if uid == 2 else set()
                assert names == set(JOINT_NAMES) - gone, (seq, uid)


def test_heartbeats_say_who_is_alive_every_quarter_second(streamed):
    _out, receivers = streamed
    docs = [_strict(d) for d in receivers[0].datagrams]
    beats = [d for d in docs if d["header"]["frame_id"] == "heartbeat"]
    # one on the first frame sent, then on the first frame sent 0.25 s of mesh time after
    expected, last = [], None
    for seq in sorted({d["header"]["seq"] for d in docs}):
        if last is None or (seq - last) * FRAME_NS >= 0.25e9:
            expected.append(seq)
            last = seq
    assert [b["header"]["seq"] for b in beats] == expected
    assert len(expected) >= (FRAMES - 1) * FRAME_NS // 250_000_000
    assert all(b["alive_IDs"] == list(range(PEOPLE)) and b["max_ID"] == PEOPLE - 1 for b in beats)


def test_a_target_nobody_listens_on_is_counted_and_does_not_stop_the_others(streamed):
    out, receivers = streamed
    stats = out.stats()
    assert stats["send_errors"] > 0  # the closed port's ICMP "port unreachable"
    assert stats["encode_errors"] == 0
    assert len(receivers[0].datagrams) == len(receivers[1].datagrams) == stats["datagrams_sent"] / 3


def test_bad_options_are_refused_naming_the_option():
    assert parse_target("[::1]:21234", "f") == ("::1", 21234)
    for bad in ("localhost", ":80", "host:0", "host:x", "host:70000"):
        with pytest.raises(ValueError, match="--udp-target"):
            check_options([bad], 1472, "opt")
    with pytest.raises(ValueError, match="--udp-mtu"):
        check_options(["127.0.0.1:9"], 100, "opt")
    with pytest.raises(ValueError, match="--udp-joints"):
        check_options(["127.0.0.1:9"], 1472, "coco")


def test_a_target_that_cannot_be_resolved_fails_the_start_naming_it():
    async def main() -> UdpOutput:
        _t, _rx, good = await open_receiver()
        out = UdpOutput([good, ("no-such-host.invalid", 21234)])
        try:
            with pytest.raises(OSError, match=r"no-such-host.invalid:21234 \(--udp-target\)"):
                await out.start()
        finally:
            _t.close()
        return out

    out = asyncio.run(main())
    assert not any(s.is_open for s in out.senders)  # the good one closed again
