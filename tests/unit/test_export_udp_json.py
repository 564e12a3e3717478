"""OpenPTrack-style UDP JSON: layout, axes, NaN handling and the MTU bound of every packet."""

import json
import math

import numpy as np
import pytest

from fusionkit.export.humanoid import T_POSE, unity_to_kinect
from fusionkit.export.udp_json import (
    JOINT_SETS,
    MIN_MTU,
    OPT_JOINTS,
    heartbeat_packet,
    pose_packets,
    pose_track,
    to_opt_axes,
)
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, JointType

J = JointType


def _no_constants(name: str):
    raise AssertionError(f"a bare {name} in the JSON")


def _parse(packet: bytes) -> dict:
    """Strict JSON: NaN / Infinity refused."""
    return json.loads(packet, parse_constant=_no_constants)


def user(uid: int, seq: int = 5, x: float = 0.0, missing=()) -> FusedUserMsg:
    """A T-posed person facing the sensor 2.5 m away, ``missing`` joints NaN."""
    p = unity_to_kinect(np.array(T_POSE) + [x, -0.9, -2.5])
    errors = np.full(JOINT_COUNT, 5.0)
    p[list(missing)] = np.nan
    errors[list(missing)] = np.nan
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    contributors = np.full(JOINT_COUNT, 2, dtype=np.int64)
    return FusedUserMsg(uid, 1_700_000_000_123_456_789, seq, p, quats, errors, contributors)


def frame(users, seq: int = 5) -> FusedFrameMsg:
    return FusedFrameMsg(
        t_ns=1_700_000_000_123_456_789,
        seq=seq,
        t_published_ns=1_700_000_000_200_000_000,
        delay_ns=35_000_000,
        rate_hz=30.0,
        data_model="bone",
        approach="weighted",
        registered=True,
        users=tuple(users),
    )


def test_axes_are_openptracks_z_up_and_a_proper_rotation():
    assert np.allclose(to_opt_axes([[1.0, 2.0, 3.0]]), [[3.0, 1.0, 2.0]])
    m = to_opt_axes(np.eye(3))
    assert np.linalg.det(m) == pytest.approx(1.0)


def test_a_track_has_openptracks_fields_joints_and_units():
    t = pose_track(user(4), age_s=1.25)
    assert set(t) == {"id", "height", "orientation", "age", "joints"}
    assert t["id"] == 4 and t["age"] == 1.25
    assert set(t["joints"]) == set(OPT_JOINTS)
    head = t["joints"]["HEAD"]
    # Kinect (x, y, z) -> (z, x, y): 2.5 m ahead of the sensor, head 0.72 m above it
    assert (head["x"], head["y"], head["z"]) == pytest.approx((2.5, 0.0, 0.72), abs=1e-3)
    assert head["confidence"] == pytest.approx(0.5)  # 5 cm of predicted error
    assert t["height"] == pytest.approx(T_POSE[J.Head, 1] - T_POSE[J.FootLeft, 1], abs=1e-3)
    # facing the sensor: forward is -x in OpenPTrack's axes
    assert abs(t["orientation"]) == pytest.approx(math.pi, abs=1e-3)
    kinect = pose_track(user(4), 0.0, joint_set="kinect")
    assert set(kinect["joints"]) == set(JOINT_NAMES)


def test_nan_joints_are_left_out_and_unknowable_numbers_are_null():
    gone = (J.Head, J.HandTipLeft, J.FootLeft, J.FootRight, J.AnkleLeft, J.AnkleRight)
    t = pose_track(user(1, missing=gone), 0.0, joint_set="kinect")
    assert {"Head", "HandTipLeft", "FootLeft"}.isdisjoint(t["joints"])
    assert len(t["joints"]) == JOINT_COUNT - len(gone)
    assert t["height"] is None  # no head, no feet
    everything = pose_track(user(2, missing=range(JOINT_COUNT)), 0.0)
    assert everything["joints"] == {} and everything["orientation"] is None
    _parse(b"".join(pose_packets(frame([user(1, missing=gone)]), {})))


def test_the_header_carries_seq_stamp_and_frame():
    (packet,) = pose_packets(frame([user(0)], seq=77), {})
    header = _parse(packet)["header"]
    assert header == {
        "seq": 77,
        "stamp": {"sec": 1_700_000_000, "nsec": 123_456_789},
        "frame_id": "world",
    }


def test_no_people_no_packet_and_the_heartbeat_lists_who_is_alive():
    assert pose_packets(frame([]), {}) == []
    hb = _parse(heartbeat_packet(frame([user(3), user(8)]), max_id=9))
    assert hb["header"]["frame_id"] == "heartbeat"
    assert hb["alive_IDs"] == [3, 8] and hb["max_ID"] == 9


@pytest.mark.parametrize("joint_set", sorted(JOINT_SETS))
@pytest.mark.parametrize("mtu", [MIN_MTU, 700, 1000, 1472, 9000])
def test_packets_never_exceed_the_mtu_and_carry_every_joint_of_everyone(mtu, joint_set):
    people = [
        user(uid, x=0.7 * uid, missing=(J.HandTipLeft,) if uid == 2 else ()) for uid in range(6)
    ]
    packets = pose_packets(frame(people), {uid: 0.5 * uid for uid in range(6)}, mtu, joint_set)
    assert packets and all(len(p) <= mtu for p in packets)
    joints: dict[int, dict] = {}
    parts: dict[int, set] = {}
    for p in packets:
        doc = _parse(p)
        assert doc["header"]["seq"] == 5
        for t in doc["pose_tracks"]:
            joints.setdefault(t["id"], {}).update(t["joints"])
            if "parts" in t:
                parts.setdefault(t["id"], set()).add((t["part"], t["parts"]))
    assert sorted(joints) == list(range(6))
    names = set(JOINT_SETS[joint_set])
    for uid, got in joints.items():
        expected = names - ({"HandTipLeft"} if uid == 2 else set())
        assert set(got) == expected, uid
    for uid, seen in parts.items():  # a split person's parts are numbered 1..n, all sent
        n = {total for _, total in seen}
        assert len(n) == 1 and {k for k, _ in seen} == set(range(1, n.pop() + 1)), uid


def test_one_person_per_packet_and_split_only_when_too_big():
    people = [user(uid) for uid in (4, 1, 2)]
    packets = pose_packets(frame(people), {}, mtu=60_000)
    tracks = [_parse(p)["pose_tracks"] for p in packets]
    assert [[t["id"] for t in ts] for ts in tracks] == [[1], [2], [4]]  # as OpenPTrack sends
    assert all("parts" not in ts[0] for ts in tracks)
    split = pose_packets(frame(people[:1]), {}, mtu=MIN_MTU)
    assert len(split) > 1 and all(len(_parse(p)["pose_tracks"]) == 1 for p in split)


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="mtu"):
        pose_packets(frame([user(0)]), {}, mtu=MIN_MTU - 1)
    with pytest.raises(ValueError, match="joint_set"):
        pose_packets(frame([user(0)]), {}, joint_set="coco")
