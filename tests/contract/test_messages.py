"""The message contract: wire field names, round trips, and a refusal for every malformed field."""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson
import pytest

from fusionkit.frames import Body, BodyFrame, Intrinsics, SensorInfo, TruthFrame
from fusionkit.geometry import RigidTransform
from fusionkit.mesh.messages import (
    MAX_BODIES,
    MAX_CONFIG_ENTRIES,
    MAX_NOTES,
    MAX_PAYLOAD_BYTES,
    MAX_PERSONS,
    MAX_SENSORS,
    MAX_STATS_ENTRIES,
    MAX_TEXT_LENGTH,
    MAX_USERS,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    BodyFrameMsg,
    ClockReplyMsg,
    ClockStatus,
    Diversity,
    FusedFrameMsg,
    FusedUserMsg,
    FuserConfigMsg,
    MessageError,
    ModelInfoMsg,
    ModelRef,
    ModelStatusMsg,
    ModelSwapMsg,
    RatedFrameMsg,
    RegistrationCommandMsg,
    RegistrationMsg,
    RegistrationStateMsg,
    SensorInfoMsg,
    ServiceStatsMsg,
    TruthFrameMsg,
    decode_message,
    message_to_jsonable,
)
from fusionkit.skeleton import JOINT_COUNT

POS_TOL = 0.5e-4 + 1e-12  # rounding to 0.1 mm
QUAT_TOL = 0.5e-5 + 1e-12  # rounding to 1e-5
LEAF_JOINTS = (3, 15, 19, 21, 22, 23, 24)  # the SDK gives these no orientation (all zeros)


# --------------------------------------------------------------------------------------------
# Sample messages
# --------------------------------------------------------------------------------------------


def random_body(rng: np.random.Generator, tracking_id: int) -> Body:
    q = rng.normal(size=(JOINT_COUNT, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[list(LEAF_JOINTS)] = 0.0
    return Body(
        tracking_id,
        rng.uniform(-4.0, 8.0, (JOINT_COUNT, 3)),
        rng.integers(0, 3, JOINT_COUNT),
        q,
    )


def random_frame(seed: int) -> BodyFrameMsg:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, MAX_BODIES + 1))
    ids = rng.choice(2**62, size=n, replace=False).tolist()
    if n:
        ids[0] = 2**64 - 1  # the largest SDK tracking id
    bodies = tuple(random_body(rng, int(t)) for t in ids)
    t_capture = int(rng.integers(-(2**62), 2**62))
    t_sent = None if seed % 3 == 0 else t_capture + int(rng.integers(0, 10**8))
    return BodyFrameMsg(
        BodyFrame(f"kinect-{seed}", int(rng.integers(0, 2**40)), t_capture, bodies), t_sent
    )


def small_body(tracking_id: int) -> Body:
    positions = np.array([[0.01 * j, 0.5, 2.0] for j in range(JOINT_COUNT)])
    states = np.array([2] * 20 + [1, 1, 0, 0, 0])
    orientations = np.array([[1.0, 0.0, 0.0, 0.0]] * JOINT_COUNT)
    return Body(tracking_id, positions, states, orientations)


def sample_info() -> SensorInfo:
    intr = Intrinsics(365.5, 365.25, 256.0, 212.0, (0.09, -0.27, 0.0, 0.0, 0.09))
    return SensorInfo("k1", "SN-0042", intr, fps=30.0, source="sim", extra={"room": "lab"})


def sample_model_info() -> ModelInfoMsg:
    return ModelInfoMsg(
        name="boosting",
        kind="boosting",
        version="1.0.0",
        sha256="0123456789abcdef",
        feature_names=("joint", "state"),
        metrics={"offset_cm": 3.1, "per_joint": [1.0, 2.0]},
        source="models/error-boosting.onnx",
        t_loaded_ns=5,
        service="error-predict",
        instance="host-1",
    )


#: 90 degrees about +Y, (w, x, y, z); what the spec's example writes as [0.7071, 0, 0.7071, 0].
Q90Y = (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)
NOTE = "poor pose diversity: the user stood still; walk around the whole area"


def sample_registration(
    sensor: str = "kinect-1", status: str = "registered", **changes: Any
) -> RegistrationMsg:
    """kinect-1 registered to kinect-0 by skeletons (the spec's example, with a note)."""
    unregistered = status == "unregistered"
    msg = RegistrationMsg(
        sensor_id=sensor,
        main_sensor="kinect-0",
        status=status,
        transform=None
        if unregistered
        else RigidTransform.from_quat(Q90Y, (2.1, 0.05, 2.9), sensor, "kinect-0"),
        source="none" if unregistered else "skeleton",
        path=() if unregistered else (sensor, "kinect-0"),
        rms_cm=None if unregistered else 2.4,
        samples=0 if unregistered else 5230,
        diversity=Diversity((1.1, 0.7, 0.5), 9, False),
        frozen=False,
        revision=7,
        t_updated_ns=1_700_000_000_000_000_000,
        notes=(NOTE,),
    )
    return dataclasses.replace(msg, **changes)


def sample_main_registration() -> RegistrationMsg:
    return sample_registration(
        "kinect-0",
        transform=RigidTransform.identity("kinect-0", "kinect-0"),
        source="main",
        path=("kinect-0",),
        rms_cm=None,
        samples=0,
        diversity=Diversity((0.0, 0.0, 0.0), 0, True),
        revision=0,
        notes=(),
    )


def sample_state() -> RegistrationStateMsg:
    """kinect-0 main, kinect-1 on it, kinect-2 through kinect-1, kinect-3 not yet registered."""
    k2 = sample_registration(
        "kinect-2",
        "converging",
        transform=RigidTransform.from_quat(
            (0.5, 0.5, -0.5, 0.5), (-1.25, 0.1, 3.5), "kinect-2", "kinect-0"
        ),
        path=("kinect-2", "kinect-1", "kinect-0"),
        rms_cm=3.75,
        samples=812,
        diversity=Diversity((0.4, 0.2, 0.1), 2, True),
        frozen=True,
        t_updated_ns=None,
    )
    return RegistrationStateMsg(
        main_sensor="kinect-0",
        user_mode="single",
        frozen=False,
        sensors=(
            sample_main_registration(),
            sample_registration(),
            k2,
            sample_registration("kinect-3", "unregistered", notes=()),
        ),
        t_ns=1_700_000_000_500_000_000,
        service="registrar",
        instance="host-1",
    )


def sample_user(user_id: int = 3, t_ns: int = 1_700_000_000_000_000_000, seq: int = 42):
    """A fused user seen by two sensors, one joint (the left foot) by one only."""
    positions = np.array([[0.01 * j, 0.9 + 0.02 * j, 2.5] for j in range(JOINT_COUNT)])
    orientations = np.array([[1.0, 0.0, 0.0, 0.0]] * JOINT_COUNT)
    orientations[list(LEAF_JOINTS)] = 0.0
    contributors = np.full(JOINT_COUNT, 2)
    contributors[15] = 1
    return FusedUserMsg(
        user_id=user_id,
        t_ns=t_ns,
        seq=seq,
        positions=positions,
        orientations=orientations,
        errors_cm=np.linspace(2.0, 14.0, JOINT_COUNT),
        contributors=contributors,
        sensors=("kinect-0", "kinect-2"),
    )


def sample_fused_frame() -> FusedFrameMsg:
    t = 1_700_000_000_000_000_000
    return FusedFrameMsg(
        t_ns=t,
        seq=42,
        t_published_ns=t + 35_400_000,
        delay_ns=35_000_000,
        rate_hz=30.0,
        data_model="bone",
        approach="outlier",
        registered=True,
        sensors=("kinect-0", "kinect-1", "kinect-2"),
        users=(sample_user(3, t, 42), sample_user(7, t, 42)),
        epoch_ns=t - 120_000_000_000,
    )


def sample_fuser_config() -> FuserConfigMsg:
    return FuserConfigMsg(
        {
            "rate_hz": 60,
            "approach": "weighted",
            "delay_s": 0.05,
            "depth_bias_m": [0.025, 0.02, 0.015],
            "filters": {"kalman_output": False, "max_speed_m_s": 8.5},
        }
    )


SAMPLES: dict[type, Callable[[], Any]] = {
    BodyFrameMsg: lambda: BodyFrameMsg(
        BodyFrame("k1", 7, 1_000_000, (small_body(11), small_body(12))), 1_000_500
    ),
    SensorInfoMsg: lambda: SensorInfoMsg(sample_info(), ClockStatus(-250, 1200, 999, 8)),
    TruthFrameMsg: lambda: TruthFrameMsg(
        TruthFrame(5_000, np.array([0, 1]), np.arange(150, dtype=float).reshape(2, 25, 3) / 100)
    ),
    ClockReplyMsg: lambda: ClockReplyMsg(123_456_789),
    ServiceStatsMsg: lambda: ServiceStatsMsg(
        "kinect-capture",
        "host-1",
        42,
        12.5,
        {"frames_published": 360, "decode_errors": 0},
        {"publish.p50": 0.4, "publish.p99": 1.25},
    ),
    RatedFrameMsg: lambda: RatedFrameMsg(
        BodyFrame("k1", 7, 1_000_000, (small_body(11), small_body(12))),
        np.full((2, 25), 2.5),
        ModelRef("boosting", "1.0.0", "0123456789abcdef"),
        1_000_500,
        1_001_000,
    ),
    ModelInfoMsg: lambda: sample_model_info(),
    ModelStatusMsg: lambda: ModelStatusMsg(
        False,
        "upload",
        "refused: input width 8, expected 9",
        77,
        sample_model_info(),
        "error-predict",
        "host-1",
    ),
    ModelSwapMsg: lambda: ModelSwapMsg("error-gamma.onnx"),
    RegistrationMsg: lambda: sample_registration(),
    RegistrationStateMsg: lambda: sample_state(),
    RegistrationCommandMsg: lambda: RegistrationCommandMsg(
        "set", "kinect-1", RigidTransform.from_quat(Q90Y, (2.1, 0.05, 2.9), "kinect-1", "main")
    ),
    FusedUserMsg: lambda: sample_user(),
    FusedFrameMsg: lambda: sample_fused_frame(),
    FuserConfigMsg: lambda: sample_fuser_config(),
}


def wire(cls: type) -> dict:
    """The sample message of ``cls`` as its parsed JSON object."""
    return orjson.loads(SAMPLES[cls]().encode())


def assert_frames_close(a: BodyFrame, b: BodyFrame) -> None:
    assert (a.sensor_id, a.seq, a.t_capture_ns) == (b.sensor_id, b.seq, b.t_capture_ns)
    assert len(a.bodies) == len(b.bodies)
    for x, y in zip(a.bodies, b.bodies, strict=True):
        assert x.tracking_id == y.tracking_id
        assert type(y.tracking_id) is int
        assert np.abs(x.positions - y.positions).max() <= POS_TOL
        assert np.array_equal(x.states, y.states)
        assert y.states.dtype == np.int8
        assert np.abs(x.orientations - y.orientations).max() <= QUAT_TOL


def assert_transforms_close(a: RigidTransform | None, b: RigidTransform | None) -> None:
    if a is None or b is None:
        assert a is None and b is None
        return
    assert (a.source, a.target) == (b.source, b.target)
    assert np.abs(a.rotation - b.rotation).max() <= 1e-8  # quaternion rounded to 1e-9
    assert np.abs(a.translation - b.translation).max() <= 0.5e-6 + 1e-12  # to 1 µm


def assert_registrations_close(a: RegistrationMsg, b: RegistrationMsg) -> None:
    """Equal but for the transform, which is equal within the wire's rounding."""
    for f in dataclasses.fields(RegistrationMsg):
        if f.name != "transform":
            assert getattr(a, f.name) == getattr(b, f.name), f.name
    assert_transforms_close(a.transform, b.transform)


# --------------------------------------------------------------------------------------------
# Wire field names (user programs parse these: changing one is a schema version bump)
# --------------------------------------------------------------------------------------------


def test_golden_body_frame() -> None:
    msg = BodyFrameMsg(BodyFrame("k1", 7, 1_000_000, (small_body(11),)), 1_000_500)
    assert orjson.loads(msg.encode()) == {
        "type": "bodies",
        "v": 1,
        "sensor": "k1",
        "seq": 7,
        "t_capture_ns": 1_000_000,
        "t_sent_ns": 1_000_500,
        "bodies": [
            {
                "tracking_id": 11,
                "positions": [[round(0.01 * j, 4), 0.5, 2.0] for j in range(25)],
                "states": [2] * 20 + [1, 1, 0, 0, 0],
                "orientations": [[1.0, 0.0, 0.0, 0.0]] * 25,
            }
        ],
    }


def test_golden_bytes_of_the_smallest_messages() -> None:
    assert ClockReplyMsg(123).encode() == b'{"type":"clock","v":1,"t_ns":123}'
    empty = BodyFrameMsg(BodyFrame("k1", 0, -5, ()))
    assert empty.encode() == (
        b'{"type":"bodies","v":1,"sensor":"k1","seq":0,"t_capture_ns":-5,"t_sent_ns":null,'
        b'"bodies":[]}'
    )


def test_golden_sensor_info_truth_and_stats() -> None:
    assert wire(SensorInfoMsg) == {
        "type": "sensor_info",
        "v": 1,
        "info": {
            "sensor_id": "k1",
            "serial": "SN-0042",
            "intrinsics": {
                "fx": 365.5,
                "fy": 365.25,
                "cx": 256.0,
                "cy": 212.0,
                "dist": [0.09, -0.27, 0.0, 0.0, 0.09],
                "width": 512,
                "height": 424,
            },
            "fps": 30.0,
            "source": "sim",
            "extra": {"room": "lab"},
        },
        "clock": {"offset_ns": -250, "rtt_ns": 1200, "t_sync_ns": 999, "samples": 8},
    }
    assert SensorInfoMsg(sample_info(), None).encode().endswith(b',"clock":null}')
    truth = wire(TruthFrameMsg)
    assert list(truth) == ["type", "v", "t_ns", "person_ids", "positions"]
    assert (truth["type"], truth["v"], truth["t_ns"], truth["person_ids"]) == (
        "truth",
        1,
        5000,
        [0, 1],
    )
    assert truth["positions"][1][2] == [0.81, 0.82, 0.83]
    assert wire(ServiceStatsMsg) == {
        "type": "stats",
        "v": 1,
        "service": "kinect-capture",
        "instance": "host-1",
        "t_ns": 42,
        "uptime_s": 12.5,
        "counters": {"frames_published": 360, "decode_errors": 0},
        "latency_ms": {"publish.p50": 0.4, "publish.p99": 1.25},
    }


def test_type_tags_and_version() -> None:
    assert SCHEMA_VERSION == 1
    assert {t: c.__name__ for t, c in MESSAGE_TYPES.items()} == {
        "bodies": "BodyFrameMsg",
        "sensor_info": "SensorInfoMsg",
        "truth": "TruthFrameMsg",
        "clock": "ClockReplyMsg",
        "stats": "ServiceStatsMsg",
        "rated": "RatedFrameMsg",
        "model_info": "ModelInfoMsg",
        "model_status": "ModelStatusMsg",
        "model_swap": "ModelSwapMsg",
        "registration": "RegistrationMsg",
        "registration_state": "RegistrationStateMsg",
        "registration_command": "RegistrationCommandMsg",
        "fused_user": "FusedUserMsg",
        "fused_frame": "FusedFrameMsg",
        "fuser_config": "FuserConfigMsg",
        "markers": "MarkerFrameMsg",
        "marker_mask": "MarkerMaskMsg",
        "fused_markers": "FusedMarkersMsg",
        "rigid_body": "RigidBodyMsg",
        "rigid_command": "RigidCommandMsg",
        "rigid_definitions": "RigidDefinitionsMsg",
    }
    for cls in SAMPLES:
        assert wire(cls)["v"] == SCHEMA_VERSION
        assert wire(cls)["type"] == cls.TYPE


def test_rounding_keeps_payloads_small() -> None:
    q = np.zeros((25, 4))
    q[:, 0] = 1.0
    q[0] = [0.7071067811865476, 0.0, -0.7071067811865476, -1e-9]
    p = np.full((25, 3), 1.23456789)
    p[0] = [-1e-9, -0.00004, 2.00005]
    msg = BodyFrameMsg(BodyFrame("k1", 0, 0, (Body(1, p, np.zeros(25), q),)))
    body = orjson.loads(msg.encode())["bodies"][0]
    assert body["positions"][1] == [1.2346] * 3
    assert body["positions"][0][:2] == [0.0, 0.0]
    assert abs(body["positions"][0][2] - 2.00005) <= POS_TOL
    payload = msg.encode()
    assert b"-0.0," not in payload and b"-0.0]" not in payload  # negative zero written as 0.0
    assert body["orientations"][0] == [0.70711, 0.0, -0.70711, 0.0]


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(12))
def test_body_frames_round_trip(seed: int) -> None:
    msg = random_frame(seed)
    payload = msg.encode()
    for decoded in (BodyFrameMsg.decode(payload), decode_message(payload)):
        assert isinstance(decoded, BodyFrameMsg)
        assert decoded.t_sent_ns == msg.t_sent_ns
        assert_frames_close(msg.frame, decoded.frame)
    # decoding what we decoded and encoded again is exact (the rounding is idempotent)
    again = BodyFrameMsg.decode(payload).encode()
    assert again == payload


def test_six_bodies_round_trip() -> None:
    rng = np.random.default_rng(99)
    frame = BodyFrame("k1", 1, 2, tuple(random_body(rng, i) for i in range(MAX_BODIES)))
    decoded = BodyFrameMsg.decode(BodyFrameMsg(frame, 3).encode())
    assert_frames_close(frame, decoded.frame)


@pytest.mark.parametrize("payload_type", [bytes, bytearray, memoryview])
def test_decode_accepts_bytes_like(payload_type: type) -> None:
    payload = SAMPLES[ClockReplyMsg]().encode()
    assert ClockReplyMsg.decode(payload_type(payload)) == ClockReplyMsg(123_456_789)
    assert decode_message(payload_type(payload)) == ClockReplyMsg(123_456_789)


def test_decode_refuses_non_bytes() -> None:
    with pytest.raises(TypeError, match="^payload: expected bytes"):
        decode_message('{"type":"clock","v":1,"t_ns":1}')  # type: ignore[arg-type]


@pytest.mark.parametrize("clock", [None, ClockStatus(-(2**62), 0, 2**62, 0)])
def test_sensor_info_round_trips(clock: ClockStatus | None) -> None:
    info = SensorInfo(
        "kinect-7",
        "",
        Intrinsics(1.0, 2.0, -3.0, 4.5, (0.1, 0.2, 0.3, 0.4, 0.5), width=1, height=2),
        fps=29.97,
        source="kinect",
        extra={"nested": {"a": [1, 2.5, None, True, "x"]}},
    )
    decoded = decode_message(SensorInfoMsg(info, clock).encode())
    assert decoded == SensorInfoMsg(info, clock)


def test_sensor_info_extra_with_numpy_goes_as_lists() -> None:
    info = sample_info()
    info = SensorInfo(info.sensor_id, info.serial, info.intrinsics, extra={"a": np.arange(3)})
    assert SensorInfoMsg.decode(SensorInfoMsg(info).encode()).info.extra == {"a": [0, 1, 2]}


@pytest.mark.parametrize("persons", [0, 1, 5, MAX_PERSONS])
def test_truth_round_trips(persons: int) -> None:
    rng = np.random.default_rng(persons)
    ids = rng.choice(2**62, size=persons, replace=False) - 2**61
    frame = TruthFrame(-17, ids, rng.uniform(-10, 10, (persons, 25, 3)))
    decoded = TruthFrameMsg.decode(TruthFrameMsg(frame).encode())
    assert decoded.frame.t_ns == -17
    assert decoded.frame.person_ids.dtype == np.int64
    assert np.array_equal(decoded.frame.person_ids, frame.person_ids)
    assert decoded.frame.positions.shape == (persons, 25, 3)
    assert np.abs(decoded.frame.positions - frame.positions).max(initial=0.0) <= POS_TOL


@pytest.mark.parametrize("t_ns", [0, -(2**63), 2**63 - 1])
def test_clock_round_trips(t_ns: int) -> None:
    assert ClockReplyMsg.decode(ClockReplyMsg(t_ns).encode()) == ClockReplyMsg(t_ns)


def test_stats_round_trip() -> None:
    msg = SAMPLES[ServiceStatsMsg]()
    decoded = ServiceStatsMsg.decode(msg.encode())
    assert decoded == msg
    empty = ServiceStatsMsg("mesh-clock", "i", 0, 0, {}, {})
    assert decode_message(empty.encode()) == empty
    assert type(decode_message(empty.encode()).uptime_s) is float


def test_numpy_scalars_encode_as_plain_numbers() -> None:
    msg = ServiceStatsMsg("s", "i", np.int64(5), np.float32(1.5), {"n": np.uint32(3)}, {})
    assert orjson.loads(msg.encode())["counters"] == {"n": 3}
    frame = BodyFrame("k1", np.int64(3), np.int64(-4), (small_body(np.uint64(2**64 - 1)),))
    decoded = BodyFrameMsg.decode(BodyFrameMsg(frame).encode()).frame
    assert (decoded.seq, decoded.t_capture_ns, decoded.bodies[0].tracking_id) == (3, -4, 2**64 - 1)


def test_unknown_fields_are_ignored() -> None:
    d = wire(ClockReplyMsg)
    d["future_field"] = {"x": 1}
    assert decode_message(orjson.dumps(d)) == ClockReplyMsg(123_456_789)


def test_orientations_may_be_absent_or_slightly_off_unit() -> None:
    d = wire(BodyFrameMsg)
    d["bodies"][0]["orientations"][3] = [0, 0, 0, 0]  # no orientation (SDK end joint)
    d["bodies"][0]["orientations"][4] = [1.0099, 0, 0, 0]  # within the 1e-2 tolerance
    d["bodies"][0]["orientations"][5] = [0, 0, 0.9901, 0]
    q = BodyFrameMsg.decode(orjson.dumps(d)).frame.bodies[0].orientations
    assert q[3].tolist() == [0, 0, 0, 0]


def test_integral_floats_are_accepted_where_numbers_are() -> None:
    d = wire(BodyFrameMsg)
    d["bodies"][0]["positions"][0] = [1, 2, 3]  # JSON integers are numbers too
    d["uptime_s"] = 1
    p = BodyFrameMsg.decode(orjson.dumps(d)).frame.bodies[0].positions
    assert p.dtype == np.float64 and p[0].tolist() == [1.0, 2.0, 3.0]


def test_golden_registration() -> None:
    assert wire(RegistrationMsg) == {
        "type": "registration",
        "v": 1,
        "sensor_id": "kinect-1",
        "main_sensor": "kinect-0",
        "status": "registered",
        "transform": {
            "rotation": [0.707106781, 0.0, 0.707106781, 0.0],
            "translation": [2.1, 0.05, 2.9],
        },
        "source": "skeleton",
        "path": ["kinect-1", "kinect-0"],
        "rms_cm": 2.4,
        "samples": 5230,
        "diversity": {"extent_m": [1.1, 0.7, 0.5], "floor_cells": 9, "poor": False},
        "frozen": False,
        "revision": 7,
        "t_updated_ns": 1700000000000000000,
        "notes": [NOTE],
    }
    assert wire(RegistrationCommandMsg) == {
        "type": "registration_command",
        "v": 1,
        "command": "set",
        "sensor": "kinect-1",
        "transform": {
            "rotation": [0.707106781, 0.0, 0.707106781, 0.0],
            "translation": [2.1, 0.05, 2.9],
        },
    }
    state = wire(RegistrationStateMsg)
    assert list(state) == [
        "type",
        "v",
        "main_sensor",
        "user_mode",
        "frozen",
        "sensors",
        "t_ns",
        "service",
        "instance",
    ]
    # nested registrations go without their own type and version
    assert state["sensors"][1] == {
        k: v for k, v in wire(RegistrationMsg).items() if k not in ("type", "v")
    }
    assert state["sensors"][0]["transform"] == {
        "rotation": [1.0, 0.0, 0.0, 0.0],
        "translation": [0.0, 0.0, 0.0],
    }
    assert state["sensors"][3]["transform"] is None and state["sensors"][3]["path"] == []


def test_the_spec_example_decodes() -> None:
    payload = (
        b'{"type":"registration","v":1,"sensor_id":"kinect-1","main_sensor":"kinect-0",'
        b'"status":"registered","transform":{"rotation":[0.7071,0,0.7071,0],'
        b'"translation":[2.1,0.05,2.9]},"source":"skeleton","path":["kinect-1","kinect-0"],'
        b'"rms_cm":2.4,"samples":5230,"diversity":{"extent_m":[1.1,0.7,0.5],"floor_cells":9,'
        b'"poor":false},"frozen":false,"revision":7,"t_updated_ns":1700000000000000000,"notes":[]}'
    )
    msg = decode_message(payload)
    assert isinstance(msg, RegistrationMsg)
    assert_registrations_close(msg, sample_registration(notes=()))
    assert (msg.transform.source, msg.transform.target) == ("kinect-1", "kinect-0")
    assert np.allclose(msg.transform.apply([1.0, 0.0, 0.0]), [2.1, 0.05, 1.9], atol=1e-3)


def test_transform_rounding() -> None:
    q = np.array([1.0, 1e-4 + 3e-10, -2e-4, 1e-11])
    q /= np.linalg.norm(q)
    t = RigidTransform.from_quat(q, (1.23456789, -1e-9, 0.0000015), "kinect-1", "kinect-0")
    d = orjson.loads(sample_registration(transform=t).encode())["transform"]
    assert d["translation"] == [1.234568, 0.0, 0.000002]  # 1 µm; -0.0 written as 0.0
    assert all(round(x, 9) == x for x in d["rotation"])
    assert np.abs(np.array(d["rotation"]) - t.quat).max() <= 0.5e-9 + 1e-15


@pytest.mark.parametrize(
    "msg",
    [
        sample_registration(),
        sample_registration(status="stale", source="restored", frozen=True),
        sample_registration("kinect-3", "unregistered", notes=()),
        sample_registration(status="converging", source="marker", rms_cm=0.0, t_updated_ns=None),
        sample_registration(source="manual", notes=tuple(f"note {i}" for i in range(MAX_NOTES))),
        sample_registration(
            "kinect-5",
            transform=RigidTransform.from_quat(
                (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 6.0), "kinect-5", "kinect-0"
            ),
            path=tuple(f"k{i}" for i in range(MAX_SENSORS - 1)) + ("kinect-0",),
        ),
        sample_main_registration(),
    ],
    ids=["registered", "stale", "unregistered", "converging", "notes", "long-path", "main"],
)
def test_registrations_round_trip(msg: RegistrationMsg) -> None:
    payload = msg.encode()
    for decoded in (RegistrationMsg.decode(payload), decode_message(payload)):
        assert isinstance(decoded, RegistrationMsg)
        assert_registrations_close(msg, decoded)
        assert type(decoded.path) is tuple and type(decoded.notes) is tuple
        assert type(decoded.diversity.extent_m) is tuple
        assert all(type(x) is float for x in decoded.diversity.extent_m)
    again = RegistrationMsg.decode(payload)
    assert RegistrationMsg.decode(again.encode()).encode() == again.encode()


def test_registration_state_round_trips_with_nested_sensors() -> None:
    msg = sample_state()
    payload = msg.encode()
    for decoded in (RegistrationStateMsg.decode(payload), decode_message(payload)):
        assert isinstance(decoded, RegistrationStateMsg)
        assert (decoded.main_sensor, decoded.user_mode, decoded.frozen) == (
            "kinect-0",
            "single",
            False,
        )
        assert (decoded.t_ns, decoded.service, decoded.instance) == (
            msg.t_ns,
            "registrar",
            "host-1",
        )
        assert type(decoded.sensors) is tuple and len(decoded.sensors) == 4
        for a, b in zip(msg.sensors, decoded.sensors, strict=True):
            assert_registrations_close(a, b)
        assert decoded.sensors[2].transform.source == "kinect-2"
        assert decoded.sensors[2].path == ("kinect-2", "kinect-1", "kinect-0")
        assert decoded.sensors[3].transform is None


def test_an_empty_registration_state_round_trips() -> None:
    msg = RegistrationStateMsg(None, "pose", True, (), 0, "registrar", "i")
    assert decode_message(msg.encode()) == msg
    sensors = tuple(sample_registration(f"k{i}", "unregistered") for i in range(MAX_SENSORS))
    full = dataclasses.replace(msg, sensors=sensors)
    assert decode_message(full.encode()) == full  # no transforms: plain equality works


@pytest.mark.parametrize(
    "msg",
    [
        RegistrationCommandMsg("reset"),
        RegistrationCommandMsg("reset", "kinect-2"),
        RegistrationCommandMsg(
            "set",
            "kinect-2",
            RigidTransform.from_quat((0.5, 0.5, -0.5, 0.5), (-1.25, 0.1, 3.5), "kinect-2", "main"),
        ),
        RegistrationCommandMsg("main", "kinect-3"),
        RegistrationCommandMsg("freeze"),
        RegistrationCommandMsg("freeze", "kinect-1"),
        RegistrationCommandMsg("unfreeze"),
        RegistrationCommandMsg("unfreeze", "kinect-1"),
    ],
    ids=lambda m: f"{m.command}-{m.sensor}",
)
def test_registration_commands_round_trip(msg: RegistrationCommandMsg) -> None:
    payload = msg.encode()
    for decoded in (RegistrationCommandMsg.decode(payload), decode_message(payload)):
        assert isinstance(decoded, RegistrationCommandMsg)
        assert (decoded.command, decoded.sensor) == (msg.command, msg.sensor)
        assert_transforms_close(msg.transform, decoded.transform)


def test_a_set_command_decodes_into_the_main_frame() -> None:
    t = RigidTransform.from_quat(Q90Y, (1.0, 2.0, 3.0), "whatever", "kinect-0")
    decoded = RegistrationCommandMsg.decode(RegistrationCommandMsg("set", "kinect-4", t).encode())
    assert (decoded.transform.source, decoded.transform.target) == ("kinect-4", "main")
    assert np.allclose(decoded.transform.matrix, t.matrix, atol=1e-6)


def test_numpy_values_encode_in_a_registration() -> None:
    extent = np.array([1.5, 0.25, 0.125])
    msg = sample_registration(
        rms_cm=np.float32(2.5),
        samples=np.int64(12),
        diversity=Diversity(tuple(extent), np.int32(3), extent[2] < 0.2),
        revision=np.uint8(1),
    )
    d = orjson.loads(msg.encode())
    assert d["diversity"] == {"extent_m": [1.5, 0.25, 0.125], "floor_cells": 3, "poor": True}
    assert (d["rms_cm"], d["samples"], d["revision"]) == (2.5, 12, 1)
    decoded = RegistrationMsg.decode(msg.encode())
    assert decoded.diversity.poor is True and type(decoded.samples) is int


def assert_users_close(a: FusedUserMsg, b: FusedUserMsg) -> None:
    assert (a.user_id, a.t_ns, a.seq, a.sensors) == (b.user_id, b.t_ns, b.seq, b.sensors)
    assert type(b.user_id) is int and type(b.sensors) is tuple
    assert np.abs(a.positions - b.positions).max() <= POS_TOL
    assert np.abs(a.orientations - b.orientations).max() <= QUAT_TOL
    assert np.abs(a.errors_cm - b.errors_cm).max() <= 0.005 + 1e-12  # rounded to 0.01 cm
    assert np.array_equal(a.contributors, b.contributors) and b.contributors.dtype == np.int64


def test_golden_fused_user_frame_and_config() -> None:
    user = wire(FusedUserMsg)
    assert list(user) == [
        "type",
        "v",
        "user_id",
        "t_ns",
        "seq",
        "positions",
        "orientations",
        "errors_cm",
        "contributors",
        "sensors",
    ]
    assert (user["type"], user["user_id"], user["t_ns"], user["seq"]) == (
        "fused_user",
        3,
        1_700_000_000_000_000_000,
        42,
    )
    assert user["positions"][2] == [0.02, 0.94, 2.5]
    assert user["orientations"][3] == [0.0, 0.0, 0.0, 0.0]
    assert user["errors_cm"][:2] == [2.0, 2.5]
    assert user["contributors"][14:16] == [2, 1]
    assert user["sensors"] == ["kinect-0", "kinect-2"]
    frame = wire(FusedFrameMsg)
    assert {k: v for k, v in frame.items() if k != "users"} == {
        "type": "fused_frame",
        "v": 1,
        "t_ns": 1_700_000_000_000_000_000,
        "seq": 42,
        "t_published_ns": 1_700_000_000_035_400_000,
        "delay_ns": 35_000_000,
        "rate_hz": 30.0,
        "data_model": "bone",
        "approach": "outlier",
        "registered": True,
        "sensors": ["kinect-0", "kinect-1", "kinect-2"],
        "epoch_ns": 1_699_999_880_000_000_000,
    }
    # a sender of before epochs leaves the field out: decoded as 0, "not said"
    old = {k: v for k, v in frame.items() if k != "epoch_ns"}
    assert FusedFrameMsg.decode(orjson.dumps(old)).epoch_ns == 0
    # each user is the per-user message without what the frame already says
    assert frame["users"][0] == {
        k: v for k, v in user.items() if k not in ("type", "v", "t_ns", "seq")
    }
    assert [u["user_id"] for u in frame["users"]] == [3, 7]
    assert wire(FuserConfigMsg) == {
        "type": "fuser_config",
        "v": 1,
        "settings": {
            "rate_hz": 60,
            "approach": "weighted",
            "delay_s": 0.05,
            "depth_bias_m": [0.025, 0.02, 0.015],
            "filters": {"kalman_output": False, "max_speed_m_s": 8.5},
        },
    }


def test_fused_users_round_trip() -> None:
    msg = sample_user()
    payload = msg.encode()
    for decoded in (FusedUserMsg.decode(payload), decode_message(payload)):
        assert isinstance(decoded, FusedUserMsg)
        assert_users_close(msg, decoded)
    again = FusedUserMsg.decode(payload)
    assert again.encode() == payload  # the rounding is idempotent


def test_fused_frames_round_trip_with_their_users() -> None:
    msg = sample_fused_frame()
    payload = msg.encode()
    for decoded in (FusedFrameMsg.decode(payload), decode_message(payload)):
        assert isinstance(decoded, FusedFrameMsg)
        for name in ("t_ns", "seq", "t_published_ns", "delay_ns", "rate_hz", "data_model"):
            assert getattr(decoded, name) == getattr(msg, name), name
        assert (decoded.approach, decoded.registered, decoded.sensors) == (
            "outlier",
            True,
            ("kinect-0", "kinect-1", "kinect-2"),
        )
        assert type(decoded.users) is tuple and len(decoded.users) == 2
        for a, b in zip(msg.users, decoded.users, strict=True):
            assert_users_close(a, b)  # t_ns and seq: the frame's
    assert FusedFrameMsg.decode(payload).encode() == payload


def test_a_joint_no_sensor_gave_is_null_on_the_wire_and_nan_once_decoded() -> None:
    positions = sample_user().positions.copy()
    errors = sample_user().errors_cm.copy()
    positions[[19, 23]] = np.nan  # the left foot and the right hand tip: not fused
    errors[[19, 23]] = np.nan
    msg = dataclasses.replace(sample_user(), positions=positions, errors_cm=errors)
    d = orjson.loads(msg.encode())
    assert d["positions"][19] is None and d["positions"][23] is None
    assert d["positions"][18] == [0.18, 1.26, 2.5]
    assert d["errors_cm"][19] is None and d["errors_cm"][0] == 2.0
    decoded = FusedUserMsg.decode(msg.encode())
    assert np.isnan(decoded.positions[[19, 23]]).all() and np.isnan(decoded.errors_cm[19])
    ok = np.isfinite(positions)
    assert np.abs(decoded.positions[ok] - positions[ok]).max() <= POS_TOL
    assert decoded.encode() == msg.encode()
    partly = positions.copy()
    partly[4, 1] = np.nan  # a joint is either known or not: one bad coordinate is refused
    with pytest.raises(MessageError, match=r"^positions\[4\]\[1\]: not a finite number"):
        dataclasses.replace(msg, positions=partly).encode()


def test_a_frame_decodes_the_same_whether_its_users_are_checked_at_once_or_one_by_one() -> None:
    """The fast path (every kind of array checked once for all users) and the per-user path
    give the same users; a null joint takes the per-user path, an all-zero orientation (a
    joint without one) does not."""
    from fusionkit.mesh.messages import fusion

    base = sample_user()
    nulls = base.positions.copy()
    nulls[7] = np.nan
    zero_q = base.orientations.copy()
    zero_q[5] = 0.0
    variants = [
        tuple(sample_user(i) for i in range(4)),
        (dataclasses.replace(base, positions=nulls), sample_user(1)),
        (sample_user(0), dataclasses.replace(sample_user(1), orientations=zero_q)),
    ]
    for users, fast in zip(variants, (True, False, True), strict=True):
        msg = dataclasses.replace(sample_fused_frame(), users=users)
        d = orjson.loads(msg.encode())
        at_once = fusion._arrays_at_once(d["users"])
        one_by_one = [
            FusedUserMsg._from_content(u, f"users[{i}]", d["t_ns"], d["seq"])
            for i, u in enumerate(d["users"])
        ]
        decoded = FusedFrameMsg.decode(msg.encode())
        for a, b in zip(decoded.users, one_by_one, strict=True):
            assert a.user_id == b.user_id and a.sensors == b.sensors
            for name in ("positions", "orientations", "errors_cm", "contributors"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (at_once is not None) == fast, users
        if at_once is not None:  # the arrays each user checked on its own, exactly
            for k, name in enumerate(("positions", "orientations", "errors_cm")):
                np.testing.assert_array_equal(at_once[k], [getattr(u, name) for u in one_by_one])


def test_an_empty_fused_frame_round_trips() -> None:
    """Published at every tick, also before anyone is seen (or registered)."""
    msg = FusedFrameMsg(-5, 0, 0, 0, 120.0, "joint", "best", False)
    assert decode_message(msg.encode()) == msg
    many = dataclasses.replace(
        sample_fused_frame(),
        users=tuple(sample_user(i) for i in range(MAX_USERS)),
        sensors=tuple(f"k{i}" for i in range(MAX_SENSORS)),
    )
    assert len(FusedFrameMsg.decode(many.encode()).users) == MAX_USERS


def test_numpy_values_encode_in_fused_messages() -> None:
    u = dataclasses.replace(
        sample_user(),
        user_id=np.int64(9),
        contributors=np.arange(JOINT_COUNT, dtype=np.int8) % 5,
        errors_cm=np.full(JOINT_COUNT, 3.0, dtype=np.float32),
    )
    d = orjson.loads(u.encode())
    assert d["user_id"] == 9 and d["contributors"][:6] == [0, 1, 2, 3, 4, 0]
    f = dataclasses.replace(
        sample_fused_frame(),
        users=(dataclasses.replace(u, t_ns=sample_fused_frame().t_ns, seq=42),),
        rate_hz=np.float64(120.0),
        registered=np.bool_(False),
    )
    d = orjson.loads(f.encode())
    assert (d["rate_hz"], d["registered"], d["users"][0]["user_id"]) == (120.0, False, 9)


@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"rate_hz": 120.0},
        {"filters": {}},
        {"approach": "best", "data_model": "joint", "sensor_timeout_s": None},
        {f"n{i}": i for i in range(MAX_CONFIG_ENTRIES)},
        {"filters": {f"f{i}": True for i in range(MAX_CONFIG_ENTRIES)}},
    ],
    ids=["empty", "rate", "empty-filters", "several", "many", "many-filters"],
)
def test_fuser_configs_round_trip(settings: dict) -> None:
    msg = FuserConfigMsg(settings)
    for decoded in (FuserConfigMsg.decode(msg.encode()), decode_message(msg.encode())):
        assert decoded == msg


def test_a_fuser_config_of_tuples_and_numpy_goes_as_json() -> None:
    msg = FuserConfigMsg({"depth_bias_m": (0.1, np.float32(0.5), 0), "rate_hz": np.int64(60)})
    assert orjson.loads(msg.encode())["settings"] == {
        "depth_bias_m": [0.1, 0.5, 0.0],
        "rate_hz": 60,
    }


# --------------------------------------------------------------------------------------------
# Refusals: every field of every message
# --------------------------------------------------------------------------------------------

DELETE = object()


@dataclasses.dataclass(frozen=True)
class Raw:
    """JSON text put in verbatim (orjson cannot write integers beyond 64 bits)."""

    text: str


_RAW_MARK = "@@raw@@"


def _set(d: Any, path: tuple, value: Any) -> None:
    for k in path[:-1]:
        d = d[k]
    if value is DELETE:
        del d[path[-1]]
    else:
        d[path[-1]] = value


def _seven_bodies(d: dict) -> None:
    b = d["bodies"][0]
    d["bodies"] = [dict(b, tracking_id=i) for i in range(MAX_BODIES + 1)]


def _many(n: int, value: Any) -> dict:
    return {f"n{i}": value for i in range(n)}


B = BodyFrameMsg
S = SensorInfoMsg
T = TruthFrameMsg
C = ClockReplyMsg
ST = ServiceStatsMsg
R = RatedFrameMsg
MI = ModelInfoMsg
MS = ModelStatusMsg
SW = ModelSwapMsg
RG = RegistrationMsg
RS = RegistrationStateMsg
RC = RegistrationCommandMsg
P0 = ("bodies", 0, "positions")
Q0 = ("bodies", 0, "orientations")
S0 = ("bodies", 0, "states")
INTR = ("info", "intrinsics")
TR = ("transform",)
S2 = ("sensors", 2)


FU = FusedUserMsg
FF = FusedFrameMsg
FC = FuserConfigMsg


def _many_users(d: dict) -> None:
    u = d["users"][0]
    d["users"] = [dict(u, user_id=i) for i in range(MAX_USERS + 1)]


def _fused_user_cases(cls: type, at: tuple, f: str) -> list[tuple[type, tuple, Any, str]]:
    """A refusal for every per-user field of a fused user at path ``at`` (prefix ``f``)."""
    P, Q, E, N = (
        (*at, "positions"),
        (*at, "orientations"),
        (*at, "errors_cm"),
        (*at, "contributors"),
    )
    return [
        (cls, (*at, "user_id"), DELETE, f"{f}user_id"),
        (cls, (*at, "user_id"), -1, f"{f}user_id"),
        (cls, (*at, "user_id"), "3", f"{f}user_id"),
        (cls, (*at, "user_id"), 3.0, f"{f}user_id"),
        (cls, (*at, "user_id"), True, f"{f}user_id"),
        (cls, (*at, "user_id"), 2**63, f"{f}user_id"),
        (cls, P, DELETE, f"{f}positions"),
        (cls, P, [[0.0, 0.0, 0.0]] * 24, f"{f}positions"),
        (cls, P, None, f"{f}positions"),
        (cls, (*P, 5), [0.0, 0.0], f"{f}positions[5]"),
        (cls, (*P, 5, 1), "1", f"{f}positions[5][1]"),
        (cls, (*P, 5, 1), None, f"{f}positions[5][1]"),
        (cls, Q, DELETE, f"{f}orientations"),
        (cls, Q, [[1.0, 0.0, 0.0, 0.0]] * 26, f"{f}orientations"),
        (cls, (*Q, 4), [0.5, 0.0, 0.0, 0.0], f"{f}orientations[4]"),
        (cls, (*Q, 4), [1.0, 0.0, 0.0], f"{f}orientations[4]"),
        (cls, (*Q, 4, 0), False, f"{f}orientations[4][0]"),
        (cls, E, DELETE, f"{f}errors_cm"),
        (cls, E, [1.0] * 24, f"{f}errors_cm"),
        (cls, E, 2.5, f"{f}errors_cm"),
        (cls, (*E, 7), -0.01, f"{f}errors_cm[7]"),
        (cls, (*E, 7), "2", f"{f}errors_cm[7]"),
        (cls, (*E, 7), True, f"{f}errors_cm[7]"),
        (cls, E, [None] * 24, f"{f}errors_cm"),
        (cls, E, [None] * 24 + [-1.0], f"{f}errors_cm[24]"),
        (cls, P, [None] * 24 + [[0.0, 0.0]], f"{f}positions[24]"),
        (cls, P, [None] * 24 + [[0.0, 0.0, "0"]], f"{f}positions[24][2]"),
        (cls, N, DELETE, f"{f}contributors"),
        (cls, N, [1] * 24, f"{f}contributors"),
        (cls, N, 2, f"{f}contributors"),
        (cls, (*N, 3), -1, f"{f}contributors[3]"),
        (cls, (*N, 3), MAX_SENSORS + 1, f"{f}contributors[3]"),
        (cls, (*N, 3), 1.5, f"{f}contributors[3]"),
        (cls, (*N, 3), 2.0, f"{f}contributors[3]"),
        (cls, (*N, 3), True, f"{f}contributors[3]"),
        (cls, (*N, 3), True, f"{f}contributors[3]"),
        (cls, (*at, "sensors"), DELETE, f"{f}sensors"),
        (cls, (*at, "sensors"), "kinect-0", f"{f}sensors"),
        (cls, (*at, "sensors"), ["k"] * (MAX_SENSORS + 1), f"{f}sensors"),
        (cls, (*at, "sensors", 0), "a/b", f"{f}sensors[0]"),
        (cls, (*at, "sensors", 1), "kinect-0", f"{f}sensors[1]"),  # duplicate
        (cls, (*at, "sensors", 1), 2, f"{f}sensors[1]"),
    ]


def _many_sensors(d: dict) -> None:
    s = d["sensors"][3]  # unregistered
    d["sensors"] = [dict(s, sensor_id=f"k{i}") for i in range(MAX_SENSORS + 1)]


def _registration_cases(cls: type, at: tuple, f: str) -> list[tuple[type, tuple, Any, str]]:
    """A refusal for every field of a registration object at path ``at`` (field prefix ``f``)."""
    return [
        (cls, (*at, "sensor_id"), DELETE, f"{f}sensor_id"),
        (cls, (*at, "sensor_id"), "a/b", f"{f}sensor_id"),
        (cls, (*at, "sensor_id"), None, f"{f}sensor_id"),
        (cls, (*at, "main_sensor"), DELETE, f"{f}main_sensor"),
        (cls, (*at, "main_sensor"), "", f"{f}main_sensor"),
        (cls, (*at, "main_sensor"), None, f"{f}main_sensor"),
        (cls, (*at, "status"), DELETE, f"{f}status"),
        (cls, (*at, "status"), "REGISTERED", f"{f}status"),
        (cls, (*at, "status"), 1, f"{f}status"),
        (cls, (*at, "status"), None, f"{f}status"),
        (cls, (*at, "status"), "unregistered", f"{f}transform"),  # with a transform
        (cls, (*at, "transform"), DELETE, f"{f}transform"),
        (cls, (*at, "transform"), None, f"{f}transform"),  # registered without one
        (cls, (*at, "transform"), [1, 0, 0, 0], f"{f}transform"),
        (cls, (*at, "transform"), "identity", f"{f}transform"),
        (cls, (*at, *TR, "rotation"), DELETE, f"{f}transform.rotation"),
        (cls, (*at, *TR, "rotation"), [0.5, 0.0, 0.0, 0.0], f"{f}transform.rotation"),
        (cls, (*at, *TR, "rotation"), [1.0, 1.0, 0.0, 0.0], f"{f}transform.rotation"),
        (cls, (*at, *TR, "rotation"), [0.0, 0.0, 0.0, 0.0], f"{f}transform.rotation"),
        (cls, (*at, *TR, "rotation"), [1.0, 0.0, 0.0], f"{f}transform.rotation"),
        (cls, (*at, *TR, "rotation"), None, f"{f}transform.rotation"),
        (cls, (*at, *TR, "rotation", 2), "0", f"{f}transform.rotation[2]"),
        (cls, (*at, *TR, "rotation", 2), True, f"{f}transform.rotation[2]"),
        (cls, (*at, *TR, "translation"), DELETE, f"{f}transform.translation"),
        (cls, (*at, *TR, "translation"), [0.0, 0.0], f"{f}transform.translation"),
        (cls, (*at, *TR, "translation"), 1.0, f"{f}transform.translation"),
        (cls, (*at, *TR, "translation", 1), None, f"{f}transform.translation[1]"),
        (cls, (*at, "source"), DELETE, f"{f}source"),
        (cls, (*at, "source"), "guess", f"{f}source"),
        (cls, (*at, "source"), None, f"{f}source"),
        (cls, (*at, "path"), DELETE, f"{f}path"),
        (cls, (*at, "path"), "kinect-1", f"{f}path"),
        (cls, (*at, "path"), ["k"] * (MAX_SENSORS + 1), f"{f}path"),
        (cls, (*at, "path", 0), "a/b", f"{f}path[0]"),
        (cls, (*at, "path", 0), 5, f"{f}path[0]"),
        (cls, (*at, "rms_cm"), DELETE, f"{f}rms_cm"),
        (cls, (*at, "rms_cm"), -0.1, f"{f}rms_cm"),
        (cls, (*at, "rms_cm"), "2", f"{f}rms_cm"),
        (cls, (*at, "rms_cm"), True, f"{f}rms_cm"),
        (cls, (*at, "samples"), DELETE, f"{f}samples"),
        (cls, (*at, "samples"), -1, f"{f}samples"),
        (cls, (*at, "samples"), 1.5, f"{f}samples"),
        (cls, (*at, "samples"), None, f"{f}samples"),
        (cls, (*at, "diversity"), DELETE, f"{f}diversity"),
        (cls, (*at, "diversity"), None, f"{f}diversity"),
        (cls, (*at, "diversity"), [1.0, 0.5, 0.2], f"{f}diversity"),
        (cls, (*at, "diversity", "extent_m"), DELETE, f"{f}diversity.extent_m"),
        (cls, (*at, "diversity", "extent_m"), [1.0, 0.5], f"{f}diversity.extent_m"),
        (cls, (*at, "diversity", "extent_m"), [1.0, 0.5, 0.2, 0.1], f"{f}diversity.extent_m"),
        (cls, (*at, "diversity", "extent_m"), 1.0, f"{f}diversity.extent_m"),
        (cls, (*at, "diversity", "extent_m", 2), -0.5, f"{f}diversity.extent_m[2]"),
        (cls, (*at, "diversity", "extent_m", 0), "1", f"{f}diversity.extent_m[0]"),
        (cls, (*at, "diversity", "floor_cells"), DELETE, f"{f}diversity.floor_cells"),
        (cls, (*at, "diversity", "floor_cells"), -1, f"{f}diversity.floor_cells"),
        (cls, (*at, "diversity", "floor_cells"), 2.0, f"{f}diversity.floor_cells"),
        (cls, (*at, "diversity", "poor"), DELETE, f"{f}diversity.poor"),
        (cls, (*at, "diversity", "poor"), 0, f"{f}diversity.poor"),
        (cls, (*at, "diversity", "poor"), "false", f"{f}diversity.poor"),
        (cls, (*at, "frozen"), DELETE, f"{f}frozen"),
        (cls, (*at, "frozen"), 1, f"{f}frozen"),
        (cls, (*at, "frozen"), None, f"{f}frozen"),
        (cls, (*at, "revision"), DELETE, f"{f}revision"),
        (cls, (*at, "revision"), -1, f"{f}revision"),
        (cls, (*at, "revision"), 7.0, f"{f}revision"),
        (cls, (*at, "t_updated_ns"), DELETE, f"{f}t_updated_ns"),
        (cls, (*at, "t_updated_ns"), 1.5, f"{f}t_updated_ns"),
        (cls, (*at, "t_updated_ns"), 2**63, f"{f}t_updated_ns"),
        (cls, (*at, "notes"), DELETE, f"{f}notes"),
        (cls, (*at, "notes"), "a note", f"{f}notes"),
        (cls, (*at, "notes"), ["n"] * (MAX_NOTES + 1), f"{f}notes"),
        (cls, (*at, "notes"), [5], f"{f}notes[0]"),
        (cls, (*at, "notes"), ["ok", "x" * (MAX_TEXT_LENGTH + 1)], f"{f}notes[1]"),
    ]


#: (message, path to change, new value or DELETE or a function of the dict, expected .field)
CASES: list[tuple[type, tuple | None, Any, str]] = [
    # the envelope, for every message
    *[(cls, ("v",), DELETE, "v") for cls in SAMPLES],
    *[(cls, ("v",), bad, "v") for cls in SAMPLES for bad in ("1", 1.0, True, None, 2, 0, -1)],
    *[(cls, ("type",), DELETE, "type") for cls in SAMPLES],
    *[(cls, ("type",), bad, "type") for cls in SAMPLES for bad in (5, None, "nope", "BODIES")],
    # rated: the body frame's rules apply, plus the errors and the model
    (R, ("sensor",), "a/b", "sensor"),
    (R, ("bodies", 0, "errors_cm"), DELETE, "bodies[0].errors_cm"),
    (R, ("bodies", 0, "errors_cm"), [1.0] * 24, "bodies[0].errors_cm"),
    (R, ("bodies", 1, "errors_cm", 3), -0.5, "bodies[1].errors_cm[3]"),
    (R, ("bodies", 1, "errors_cm", 3), "x", "bodies[1].errors_cm[3]"),
    (R, ("model",), DELETE, "model"),
    (R, ("model", "sha256"), "XYZ!", "model.sha256"),
    (R, ("model", "name"), 5, "model.name"),
    (R, ("model", "version"), None, "model.version"),
    (MI, ("name",), DELETE, "name"),
    (MI, ("version",), 1, "version"),
    (MI, ("kind",), None, "kind"),
    (MI, ("source",), 5, "source"),
    (MI, ("instance",), "", "instance"),
    (MS, ("candidate",), 5, "candidate"),
    (MS, ("t_ns",), "x", "t_ns"),
    (MS, ("service",), "a/b", "service"),
    (MS, ("instance",), "", "instance"),
    (R, ("t_rated_ns",), "soon", "t_rated_ns"),
    (MI, ("feature_names",), "joint", "feature_names"),
    (MI, ("feature_names", 0), 3, "feature_names[0]"),
    (MI, ("metrics",), [1, 2], "metrics"),
    (MI, ("sha256",), "", "sha256"),
    (MI, ("service",), "a b", "service"),
    (MI, ("t_loaded_ns",), 1.5, "t_loaded_ns"),
    (MS, ("accepted",), 1, "accepted"),
    (MS, ("message",), None, "message"),
    (MS, ("serving",), 5, "serving"),
    (MS, ("serving", "kind"), DELETE, "serving.kind"),
    (MS, ("serving", "name"), 5, "serving.name"),
    (MS, ("serving", "version"), 5, "serving.version"),
    (MS, ("serving", "sha256"), "zz", "serving.sha256"),
    (MS, ("serving", "feature_names"), 5, "serving.feature_names"),
    (MS, ("serving", "metrics"), 5, "serving.metrics"),
    (MS, ("serving", "source"), 5, "serving.source"),
    (MS, ("serving", "t_loaded_ns"), "x", "serving.t_loaded_ns"),
    (MS, ("serving", "service"), "", "serving.service"),
    (MS, ("serving", "instance"), "", "serving.instance"),
    (SW, ("path",), "", "path"),
    (SW, ("path",), DELETE, "path"),
    # registration
    *_registration_cases(RG, (), ""),
    (RG, ("path", 1), "kinect 0", "path[1]"),
    (RG, ("path", 1), "", "path[1]"),
    # registration_state: its own fields, then the nested registrations'
    (RS, ("main_sensor",), DELETE, "main_sensor"),
    (RS, ("main_sensor",), "a b", "main_sensor"),
    (RS, ("main_sensor",), 0, "main_sensor"),
    (RS, ("user_mode",), DELETE, "user_mode"),
    (RS, ("user_mode",), "multi", "user_mode"),
    (RS, ("user_mode",), None, "user_mode"),
    (RS, ("frozen",), DELETE, "frozen"),
    (RS, ("frozen",), "no", "frozen"),
    (RS, ("sensors",), DELETE, "sensors"),
    (RS, ("sensors",), {}, "sensors"),
    (RS, ("sensors",), None, "sensors"),
    (RS, None, _many_sensors, "sensors"),
    (RS, ("sensors", 1), "kinect-1", "sensors[1]"),
    (RS, ("sensors", 3), None, "sensors[3]"),
    (RS, ("sensors", 2, "sensor_id"), "kinect-1", "sensors[2].sensor_id"),  # duplicate
    *_registration_cases(RS, ("sensors", 0), "sensors[0]."),
    (RS, (*S2, *TR, "rotation"), [1.0, 1.0, 0.0, 0.0], "sensors[2].transform.rotation"),
    (RS, (*S2, *TR, "rotation", 3), None, "sensors[2].transform.rotation[3]"),
    (RS, (*S2, "status"), "unregistered", "sensors[2].transform"),
    (RS, (*S2, "rms_cm"), -1.0, "sensors[2].rms_cm"),
    (RS, (*S2, "path", 2), "*", "sensors[2].path[2]"),
    (
        RS,
        ("sensors", 3, "transform"),
        {"rotation": [1, 0, 0, 0], "translation": [0, 0, 0]},
        "sensors[3].transform",
    ),
    (RS, ("sensors", 3, "status"), "stale", "sensors[3].transform"),
    (RS, ("t_ns",), DELETE, "t_ns"),
    (RS, ("t_ns",), None, "t_ns"),
    (RS, ("service",), DELETE, "service"),
    (RS, ("service",), "", "service"),
    (RS, ("instance",), DELETE, "instance"),
    (RS, ("instance",), "h 1", "instance"),
    # registration_command
    (RC, ("command",), DELETE, "command"),
    (RC, ("command",), "Set", "command"),
    (RC, ("command",), "delete", "command"),
    (RC, ("command",), None, "command"),
    (RC, ("command",), "reset", "transform"),  # with a transform
    (RC, ("command",), "main", "transform"),
    (RC, ("command",), "freeze", "transform"),
    (RC, ("command",), "unfreeze", "transform"),
    (RC, ("sensor",), DELETE, "sensor"),
    (RC, ("sensor",), None, "sensor"),  # set names a sensor
    (RC, ("sensor",), "*", "sensor"),
    (RC, ("sensor",), 3, "sensor"),
    (RC, ("transform",), DELETE, "transform"),
    (RC, ("transform",), None, "transform"),  # set without a transform
    (RC, ("transform",), [], "transform"),
    (RC, (*TR, "rotation"), DELETE, "transform.rotation"),
    (RC, (*TR, "rotation"), [0.0, 0.0, 0.0, 0.0], "transform.rotation"),
    (RC, (*TR, "rotation"), [0.9, 0.0, 0.0, 0.0], "transform.rotation"),
    (RC, (*TR, "rotation", 0), "1", "transform.rotation[0]"),
    (RC, (*TR, "translation"), DELETE, "transform.translation"),
    (RC, (*TR, "translation"), [0.0] * 4, "transform.translation"),
    (RC, (*TR, "translation", 2), False, "transform.translation[2]"),
    # fused_user
    *_fused_user_cases(FU, (), ""),
    (FU, ("t_ns",), DELETE, "t_ns"),
    (FU, ("t_ns",), 1.5, "t_ns"),
    (FU, ("t_ns",), None, "t_ns"),
    (FU, ("t_ns",), 2**63, "t_ns"),
    (FU, ("seq",), DELETE, "seq"),
    (FU, ("seq",), -1, "seq"),
    (FU, ("seq",), "42", "seq"),
    # fused_frame: its own fields, then the nested users'
    (FF, ("t_ns",), DELETE, "t_ns"),
    (FF, ("t_ns",), 1e18, "t_ns"),
    (FF, ("t_ns",), True, "t_ns"),
    (FF, ("seq",), DELETE, "seq"),
    (FF, ("seq",), -1, "seq"),
    (FF, ("seq",), 1.0, "seq"),
    (FF, ("t_published_ns",), DELETE, "t_published_ns"),
    (FF, ("t_published_ns",), None, "t_published_ns"),
    (FF, ("t_published_ns",), "now", "t_published_ns"),
    (FF, ("epoch_ns",), -1, "epoch_ns"),
    (FF, ("epoch_ns",), "1", "epoch_ns"),
    (FF, ("epoch_ns",), True, "epoch_ns"),
    (FF, ("epoch_ns",), None, "epoch_ns"),
    (FF, ("delay_ns",), DELETE, "delay_ns"),
    (FF, ("delay_ns",), -1, "delay_ns"),
    (FF, ("delay_ns",), 0.035, "delay_ns"),
    (FF, ("rate_hz",), DELETE, "rate_hz"),
    (FF, ("rate_hz",), 0, "rate_hz"),
    (FF, ("rate_hz",), -30.0, "rate_hz"),
    (FF, ("rate_hz",), "30", "rate_hz"),
    (FF, ("rate_hz",), None, "rate_hz"),
    (FF, ("data_model",), DELETE, "data_model"),
    (FF, ("data_model",), "skeleton", "data_model"),
    (FF, ("data_model",), None, "data_model"),
    (FF, ("approach",), DELETE, "approach"),
    (FF, ("approach",), "average", "approach"),
    (FF, ("approach",), 1, "approach"),
    (FF, ("registered",), DELETE, "registered"),
    (FF, ("registered",), 1, "registered"),
    (FF, ("registered",), "yes", "registered"),
    (FF, ("sensors",), DELETE, "sensors"),
    (FF, ("sensors",), "kinect-0", "sensors"),
    (FF, ("sensors",), [f"k{i}" for i in range(MAX_SENSORS + 1)], "sensors"),
    (FF, ("sensors", 1), "a b", "sensors[1]"),
    (FF, ("sensors", 2), "kinect-0", "sensors[2]"),  # duplicate
    (FF, ("users",), DELETE, "users"),
    (FF, ("users",), {}, "users"),
    (FF, ("users",), None, "users"),
    (FF, None, _many_users, "users"),
    (FF, ("users", 1), [], "users[1]"),
    (FF, ("users", 1), None, "users[1]"),
    (FF, ("users", 1, "user_id"), 3, "users[1].user_id"),  # duplicate of users[0]
    *_fused_user_cases(FF, ("users", 0), "users[0]."),
    (FF, ("users", 1, "positions", 24, 2), None, "users[1].positions[24][2]"),
    (FF, ("users", 1, "sensors", 0), "", "users[1].sensors[0]"),
    # fuser_config
    (FC, ("settings",), DELETE, "settings"),
    (FC, ("settings",), None, "settings"),
    (FC, ("settings",), [["rate_hz", 60]], "settings"),
    (FC, ("settings",), "rate_hz=60", "settings"),
    (FC, ("settings",), {"Rate": 60}, "settings"),
    (FC, ("settings",), {"rate-hz": 60}, "settings"),
    (FC, ("settings",), {"_x": 60}, "settings"),
    (FC, ("settings",), {f"n{i}": 1 for i in range(MAX_CONFIG_ENTRIES + 1)}, "settings"),
    (FC, ("settings", "rate_hz"), {"a": {"b": 1}}, "settings.rate_hz.a"),
    (FC, ("settings", "rate_hz"), Raw(str(2**63)), "settings.rate_hz"),
    (FC, ("settings", "approach"), "x" * (MAX_TEXT_LENGTH + 1), "settings.approach"),
    (FC, ("settings", "approach"), ["best"], "settings.approach[0]"),
    (FC, ("settings", "delay_s"), [[0.1]], "settings.delay_s[0]"),
    (FC, ("settings", "depth_bias_m"), [0.1] * 17, "settings.depth_bias_m"),
    (FC, ("settings", "depth_bias_m", 1), "0.02", "settings.depth_bias_m[1]"),
    (FC, ("settings", "depth_bias_m", 2), True, "settings.depth_bias_m[2]"),
    (FC, ("settings", "filters"), {"Kalman": True}, "settings.filters"),
    (
        FC,
        ("settings", "filters"),
        {f"f{i}": True for i in range(MAX_CONFIG_ENTRIES + 1)},
        "settings.filters",
    ),
    (FC, ("settings", "filters", "kalman_output"), {"on": True}, "settings.filters.kalman_output"),
    (FC, ("settings", "filters", "max_speed_m_s"), [{}], "settings.filters.max_speed_m_s[0]"),
    # bodies
    (B, ("sensor",), DELETE, "sensor"),
    (B, ("sensor",), 5, "sensor"),
    (B, ("sensor",), "", "sensor"),
    (B, ("sensor",), "a/b", "sensor"),
    (B, ("sensor",), "*", "sensor"),
    (B, ("sensor",), "k" * 65, "sensor"),
    (B, ("seq",), DELETE, "seq"),
    (B, ("seq",), -1, "seq"),
    (B, ("seq",), 1.5, "seq"),
    (B, ("seq",), 1.0, "seq"),
    (B, ("seq",), True, "seq"),
    (B, ("seq",), "1", "seq"),
    (B, ("seq",), 2**63, "seq"),
    (B, ("t_capture_ns",), DELETE, "t_capture_ns"),
    (B, ("t_capture_ns",), None, "t_capture_ns"),
    (B, ("t_capture_ns",), 1e9, "t_capture_ns"),
    (B, ("t_capture_ns",), False, "t_capture_ns"),
    (B, ("t_capture_ns",), 2**63, "t_capture_ns"),
    (B, ("t_capture_ns",), Raw(str(2**64 + 1)), "t_capture_ns"),  # parsed as a float
    (B, ("t_sent_ns",), DELETE, "t_sent_ns"),
    (B, ("t_sent_ns",), 1.5, "t_sent_ns"),
    (B, ("t_sent_ns",), True, "t_sent_ns"),
    (B, ("t_sent_ns",), "now", "t_sent_ns"),
    (B, ("bodies",), DELETE, "bodies"),
    (B, ("bodies",), {}, "bodies"),
    (B, ("bodies",), None, "bodies"),
    (B, None, _seven_bodies, "bodies"),
    (B, ("bodies", 0), [1, 2], "bodies[0]"),
    (B, ("bodies", 1), None, "bodies[1]"),
    (B, ("bodies", 0, "tracking_id"), DELETE, "bodies[0].tracking_id"),
    (B, ("bodies", 0, "tracking_id"), -1, "bodies[0].tracking_id"),
    (B, ("bodies", 0, "tracking_id"), 11.0, "bodies[0].tracking_id"),
    (B, ("bodies", 0, "tracking_id"), True, "bodies[0].tracking_id"),
    (B, ("bodies", 0, "tracking_id"), Raw(str(2**64)), "bodies[0].tracking_id"),
    (B, ("bodies", 1, "tracking_id"), 11, "bodies[1].tracking_id"),  # duplicate of bodies[0]
    (B, P0, DELETE, "bodies[0].positions"),
    (B, P0, "x", "bodies[0].positions"),
    (B, P0, None, "bodies[0].positions"),
    (B, P0, [[0.0, 0.0, 0.0]] * 24, "bodies[0].positions"),
    (B, P0, [[0.0, 0.0, 0.0]] * 26, "bodies[0].positions"),
    (B, P0, [0.0] * 75, "bodies[0].positions"),
    (B, P0, [0.0] * 25, "bodies[0].positions[0]"),
    (B, (*P0, 7), [0.0, 0.0], "bodies[0].positions[7]"),
    (B, (*P0, 7), [0.0, 0.0, 0.0, 0.0], "bodies[0].positions[7]"),
    (B, (*P0, 7), {"x": 0}, "bodies[0].positions[7]"),
    (B, (*P0, 7, 2), "1.5", "bodies[0].positions[7][2]"),
    (B, (*P0, 7, 2), True, "bodies[0].positions[7][2]"),
    (B, (*P0, 7, 2), None, "bodies[0].positions[7][2]"),
    (B, (*P0, 7, 2), [1.0], "bodies[0].positions[7][2]"),
    (B, ("bodies", 1, "positions", 24, 0), "nan", "bodies[1].positions[24][0]"),
    (B, S0, DELETE, "bodies[0].states"),
    (B, S0, 2, "bodies[0].states"),
    (B, S0, [2] * 24, "bodies[0].states"),
    (B, S0, [2] * 26, "bodies[0].states"),
    (B, (*S0, 4), 3, "bodies[0].states[4]"),
    (B, (*S0, 4), -1, "bodies[0].states[4]"),
    (B, (*S0, 4), 1.0, "bodies[0].states[4]"),
    (B, (*S0, 4), True, "bodies[0].states[4]"),
    (B, (*S0, 4), "2", "bodies[0].states[4]"),
    (B, (*S0, 4), Raw(str(2**70)), "bodies[0].states[4]"),
    (B, Q0, DELETE, "bodies[0].orientations"),
    (B, Q0, [[1.0, 0.0, 0.0, 0.0]] * 24, "bodies[0].orientations"),
    (B, (*Q0, 3), [1.0, 0.0, 0.0], "bodies[0].orientations[3]"),
    (B, (*Q0, 3), [0.5, 0.0, 0.0, 0.0], "bodies[0].orientations[3]"),
    (B, (*Q0, 3), [1.0, 1.0, 0.0, 0.0], "bodies[0].orientations[3]"),
    (B, (*Q0, 3), [1.011, 0.0, 0.0, 0.0], "bodies[0].orientations[3]"),
    (B, (*Q0, 3), [1e-9, 0.0, 0.0, 0.0], "bodies[0].orientations[3]"),
    (B, (*Q0, 3, 1), "0", "bodies[0].orientations[3][1]"),
    (B, (*Q0, 3, 1), False, "bodies[0].orientations[3][1]"),
    # sensor_info
    (S, ("info",), DELETE, "info"),
    (S, ("info",), [], "info"),
    (S, ("info", "sensor_id"), DELETE, "info.sensor_id"),
    (S, ("info", "sensor_id"), 1, "info.sensor_id"),
    (S, ("info", "sensor_id"), "a b", "info.sensor_id"),
    (S, ("info", "sensor_id"), "k" * 65, "info.sensor_id"),
    (S, ("info", "serial"), DELETE, "info.serial"),
    (S, ("info", "serial"), 42, "info.serial"),
    (S, ("info", "serial"), "s" * (MAX_TEXT_LENGTH + 1), "info.serial"),
    (S, (*INTR,), DELETE, "info.intrinsics"),
    (S, (*INTR,), 365.0, "info.intrinsics"),
    *[(S, (*INTR, k), DELETE, f"info.intrinsics.{k}") for k in ("fx", "fy", "cx", "cy")],
    *[(S, (*INTR, k), "365", f"info.intrinsics.{k}") for k in ("fx", "fy", "cx", "cy")],
    *[(S, (*INTR, k), None, f"info.intrinsics.{k}") for k in ("fx", "fy", "cx", "cy")],
    (S, (*INTR, "fx"), 0.0, "info.intrinsics.fx"),
    (S, (*INTR, "fy"), -1.0, "info.intrinsics.fy"),
    (S, (*INTR, "dist"), DELETE, "info.intrinsics.dist"),
    (S, (*INTR, "dist"), [0.0] * 4, "info.intrinsics.dist"),
    (S, (*INTR, "dist"), [0.0, 0.0, "x", 0.0, 0.0], "info.intrinsics.dist"),
    (S, (*INTR, "width"), DELETE, "info.intrinsics.width"),
    (S, (*INTR, "width"), 0, "info.intrinsics.width"),
    (S, (*INTR, "width"), 512.0, "info.intrinsics.width"),
    (S, (*INTR, "height"), DELETE, "info.intrinsics.height"),
    (S, (*INTR, "height"), True, "info.intrinsics.height"),
    (S, ("info", "fps"), DELETE, "info.fps"),
    (S, ("info", "fps"), 0, "info.fps"),
    (S, ("info", "fps"), -30.0, "info.fps"),
    (S, ("info", "fps"), "30", "info.fps"),
    (S, ("info", "source"), 5, "info.source"),
    (S, ("info", "source"), "x" * (MAX_TEXT_LENGTH + 1), "info.source"),
    (S, ("info", "extra"), [], "info.extra"),
    (S, ("info", "extra"), "x", "info.extra"),
    (S, ("clock",), DELETE, "clock"),
    (S, ("clock",), 5, "clock"),
    (S, ("clock",), [], "clock"),
    (S, ("clock", "offset_ns"), DELETE, "clock.offset_ns"),
    (S, ("clock", "offset_ns"), 1.5, "clock.offset_ns"),
    (S, ("clock", "rtt_ns"), DELETE, "clock.rtt_ns"),
    (S, ("clock", "rtt_ns"), -1, "clock.rtt_ns"),
    (S, ("clock", "t_sync_ns"), DELETE, "clock.t_sync_ns"),
    (S, ("clock", "t_sync_ns"), "x", "clock.t_sync_ns"),
    (S, ("clock", "samples"), DELETE, "clock.samples"),
    (S, ("clock", "samples"), -1, "clock.samples"),
    (S, ("clock", "samples"), True, "clock.samples"),
    # truth
    (T, ("t_ns",), DELETE, "t_ns"),
    (T, ("t_ns",), 5.0, "t_ns"),
    (T, ("person_ids",), DELETE, "person_ids"),
    (T, ("person_ids",), 0, "person_ids"),
    (T, ("person_ids",), list(range(MAX_PERSONS + 1)), "person_ids"),
    (T, ("person_ids", 0), 0.0, "person_ids[0]"),
    (T, ("person_ids", 1), "1", "person_ids[1]"),
    (T, ("person_ids", 1), 0, "person_ids[1]"),  # duplicate
    (T, ("person_ids", 0), 2**63, "person_ids[0]"),
    (T, ("positions",), DELETE, "positions"),
    (T, ("positions",), [], "positions"),
    (T, ("positions", 1), DELETE, "positions"),  # one person short
    (T, ("positions", 0, 3), [0.0, 0.0], "positions[0][3]"),
    (T, ("positions", 1, 3, 1), None, "positions[1][3][1]"),
    (T, ("positions", 1, 24, 2), "0", "positions[1][24][2]"),
    # clock
    (C, ("t_ns",), DELETE, "t_ns"),
    (C, ("t_ns",), 1.5, "t_ns"),
    (C, ("t_ns",), True, "t_ns"),
    (C, ("t_ns",), "1", "t_ns"),
    (C, ("t_ns",), None, "t_ns"),
    (C, ("t_ns",), 2**63, "t_ns"),
    (C, ("t_ns",), Raw(str(-(2**63) - 1)), "t_ns"),
    # stats
    (ST, ("service",), DELETE, "service"),
    (ST, ("service",), "kinect capture", "service"),
    (ST, ("service",), None, "service"),
    (ST, ("instance",), DELETE, "instance"),
    (ST, ("instance",), "", "instance"),
    (ST, ("instance",), "h/1", "instance"),
    (ST, ("t_ns",), DELETE, "t_ns"),
    (ST, ("t_ns",), 4.2, "t_ns"),
    (ST, ("uptime_s",), DELETE, "uptime_s"),
    (ST, ("uptime_s",), -0.5, "uptime_s"),
    (ST, ("uptime_s",), "12", "uptime_s"),
    (ST, ("uptime_s",), True, "uptime_s"),
    (ST, ("counters",), DELETE, "counters"),
    (ST, ("counters",), [], "counters"),
    (ST, ("counters",), {"bad name": 1}, "counters"),
    (ST, ("counters",), _many(MAX_STATS_ENTRIES + 1, 1), "counters"),
    (ST, ("counters", "frames_published"), -1, "counters.frames_published"),
    (ST, ("counters", "frames_published"), 1.5, "counters.frames_published"),
    (ST, ("counters", "decode_errors"), True, "counters.decode_errors"),
    (ST, ("counters", "decode_errors"), None, "counters.decode_errors"),
    (ST, ("latency_ms",), DELETE, "latency_ms"),
    (ST, ("latency_ms",), 3, "latency_ms"),
    (ST, ("latency_ms",), {"*": 1.0}, "latency_ms"),
    (ST, ("latency_ms",), _many(MAX_STATS_ENTRIES + 1, 1.0), "latency_ms"),
    (ST, ("latency_ms", "publish.p50"), -0.1, "latency_ms.publish.p50"),
    (ST, ("latency_ms", "publish.p99"), "1", "latency_ms.publish.p99"),
    (ST, ("latency_ms", "publish.p99"), False, "latency_ms.publish.p99"),
]


def _case_id(case: tuple) -> str:
    cls, path, value, field = case
    what = "DELETE" if value is DELETE else getattr(value, "__name__", None) or repr(value)
    return f"{cls.__name__}-{field}-{what[:24]}"


@pytest.mark.parametrize("case", CASES, ids=[_case_id(c) for c in CASES])
def test_malformed_field_is_refused_naming_it(case: tuple) -> None:
    cls, path, change, field = case
    d = wire(cls)
    raw = isinstance(change, Raw)
    if path is None:
        change(d)
    else:
        _set(d, path, _RAW_MARK if raw else change if change is DELETE else copy.deepcopy(change))
    payload = orjson.dumps(d)
    if raw:
        payload = payload.replace(f'"{_RAW_MARK}"'.encode(), change.text.encode())
    decoders = [decode_message, message_to_jsonable, cls.decode]
    for decode in decoders:
        with pytest.raises(MessageError) as err:
            decode(payload)
        assert err.value.field == field, f"{decode.__name__}: {err.value}"
        assert str(err.value).startswith(f"{field}: ")
        assert err.value.reason


def test_every_field_has_a_malformed_case() -> None:
    tested = {c[3] for c in CASES}
    for cls in SAMPLES:
        for field in _fields(wire(cls)):
            assert any(t == field or t.startswith(field + "[") for t in tested), (cls, field)


def _fields(d: dict, where: str = "") -> list[str]:
    """The dotted path of every field of a wire object (list elements: the first one)."""
    out = []
    for k, v in d.items():
        f = f"{where}.{k}" if where else k
        out.append(f)
        if isinstance(v, dict) and k not in {"extra", "counters", "latency_ms", "metrics"}:
            out += _fields(v, f)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            out += _fields(v[0], f"{f}[0]")
        elif k in {"counters", "latency_ms"}:
            out += [f"{f}.{name}" for name in v]
    return out


def test_wrong_type_tag_for_the_decoding_class() -> None:
    with pytest.raises(MessageError, match=r"^type: expected 'bodies', got 'clock'$") as err:
        BodyFrameMsg.decode(ClockReplyMsg(1).encode())
    assert err.value.field == "type"
    with pytest.raises(MessageError, match="unknown message type 'nope'"):
        decode_message(b'{"type":"nope","v":1}')


def test_newer_version_says_upgrade() -> None:
    d = wire(BodyFrameMsg)
    d["v"] = 2
    d["type"] = "something_new"  # the version is checked first: the hint is the useful part
    with pytest.raises(MessageError) as err:
        decode_message(orjson.dumps(d))
    assert str(err.value) == "v: schema version 2 is newer than this reader (1); upgrade fusionkit"


@pytest.mark.parametrize(
    "payload",
    [b"", b"{", b"not json", b'{"type":"clock","v":1,"t_ns":1', b"[NaN]", b'{"t_ns": Infinity}'],
)
def test_not_json_is_refused(payload: bytes) -> None:
    with pytest.raises(MessageError, match=r"^payload: not valid JSON") as err:
        decode_message(payload)
    assert err.value.field == "payload"


def test_infinite_number_literal_is_refused() -> None:
    with pytest.raises(MessageError, match=r"^payload: not valid JSON"):
        decode_message(b'{"type":"clock","v":1,"t_ns":1e999}')


@pytest.mark.parametrize("payload", [b"[]", b"1", b'"bodies"', b"null", b'[{"type":"clock"}]'])
def test_not_an_object_is_refused(payload: bytes) -> None:
    for decode in (decode_message, ClockReplyMsg.decode, message_to_jsonable):
        with pytest.raises(MessageError, match=r"^payload: expected a JSON object") as err:
            decode(payload)
        assert err.value.field == "payload"


def test_oversize_payload_is_refused_before_parsing() -> None:
    # not JSON at all: the size must be what is reported, so it was checked before parsing
    with pytest.raises(MessageError, match=r"^payload: 1048577 bytes, over the limit") as err:
        decode_message(b"x" * (MAX_PAYLOAD_BYTES + 1))
    assert err.value.field == "payload"
    big = b'{"type":"clock","v":1,"t_ns":1,"pad":"' + b" " * MAX_PAYLOAD_BYTES + b'"}'
    for decode in (decode_message, ClockReplyMsg.decode, message_to_jsonable):
        with pytest.raises(MessageError, match="over the limit"):
            decode(memoryview(big))
    at_limit = b'{"type":"clock","v":1,"t_ns":1}'.ljust(MAX_PAYLOAD_BYTES)
    assert decode_message(at_limit) == ClockReplyMsg(1)


# --------------------------------------------------------------------------------------------
# The encoder refuses what the decoder would (NaN and inf cannot even be written in JSON)
# --------------------------------------------------------------------------------------------


def _body_with(**arrays: np.ndarray) -> Body:
    b = small_body(1)
    return Body(
        1,
        arrays.get("positions", b.positions),
        arrays.get("states", b.states),
        arrays.get("orientations", b.orientations),
    )


def _positions_with(j: int, k: int, value: float) -> np.ndarray:
    p = small_body(1).positions.copy()
    p[j, k] = value
    return p


def _quats_with(j: int, q: list[float]) -> np.ndarray:
    o = small_body(1).orientations.copy()
    o[j] = q
    return o


def _frame_msg(*bodies: Body, sensor: str = "k1", seq: int = 0, t_sent: Any = None) -> BodyFrameMsg:
    return BodyFrameMsg(BodyFrame(sensor, seq, 0, bodies), t_sent)


ENCODE_CASES: list[tuple[str, Callable[[], Any], str]] = [
    (
        "nan position",
        lambda: _frame_msg(_body_with(positions=_positions_with(7, 2, math.nan))),
        "bodies[0].positions[7][2]",
    ),
    (
        "inf position",
        lambda: _frame_msg(small_body(2), _body_with(positions=_positions_with(0, 0, -math.inf))),
        "bodies[1].positions[0][0]",
    ),
    (
        "inf quaternion",
        lambda: _frame_msg(_body_with(orientations=_quats_with(5, [math.inf, 0, 0, 0]))),
        "bodies[0].orientations[5][0]",
    ),
    (
        "nan quaternion",
        lambda: _frame_msg(_body_with(orientations=_quats_with(5, [1, math.nan, 0, 0]))),
        "bodies[0].orientations[5][1]",
    ),
    (
        "non-unit quaternion",
        lambda: _frame_msg(_body_with(orientations=_quats_with(9, [2, 0, 0, 0]))),
        "bodies[0].orientations[9]",
    ),
    (
        "state 3",
        lambda: _frame_msg(_body_with(states=np.array([2] * 24 + [3]))),
        "bodies[0].states[24]",
    ),
    (
        "negative state",
        lambda: _frame_msg(_body_with(states=np.array([-1] + [2] * 24))),
        "bodies[0].states[0]",
    ),
    ("seven bodies", lambda: _frame_msg(*(small_body(i) for i in range(7))), "bodies"),
    (
        "duplicate ids",
        lambda: _frame_msg(small_body(4), small_body(5), small_body(4)),
        "bodies[2].tracking_id",
    ),
    ("negative id", lambda: _frame_msg(small_body(-1)), "bodies[0].tracking_id"),
    ("bool id", lambda: _frame_msg(small_body(True)), "bodies[0].tracking_id"),
    ("bad sensor", lambda: _frame_msg(sensor="k/1"), "sensor"),
    ("negative seq", lambda: _frame_msg(seq=-1), "seq"),
    ("float t_sent", lambda: _frame_msg(t_sent=1.0), "t_sent_ns"),
    (
        "fps nan",
        lambda: SensorInfoMsg(SensorInfo("k1", "s", sample_info().intrinsics, fps=math.nan)),
        "info.fps",
    ),
    (
        "extra set",
        lambda: SensorInfoMsg(SensorInfo("k1", "s", sample_info().intrinsics, extra={"x": {1}})),
        "info.extra",
    ),
    (
        "extra oversize",
        lambda: SensorInfoMsg(
            SensorInfo("k1", "s", sample_info().intrinsics, extra={"x": "y" * MAX_PAYLOAD_BYTES})
        ),
        "payload",
    ),
    (
        "bad sensor id",
        lambda: SensorInfoMsg(SensorInfo("k 1", "s", sample_info().intrinsics)),
        "info.sensor_id",
    ),
    (
        "negative rtt",
        lambda: SensorInfoMsg(sample_info(), ClockStatus(0, -1, 0, 0)),
        "clock.rtt_ns",
    ),
    (
        "truth nan",
        lambda: TruthFrameMsg(TruthFrame(0, [3], np.full((1, 25, 3), math.nan))),
        "positions[0][0][0]",
    ),
    (
        "truth duplicate",
        lambda: TruthFrameMsg(TruthFrame(0, [3, 3], np.zeros((2, 25, 3)))),
        "person_ids[1]",
    ),
    ("clock float", lambda: ClockReplyMsg(1.5), "t_ns"),
    ("clock overflow", lambda: ClockReplyMsg(2**63), "t_ns"),
    ("uptime nan", lambda: ServiceStatsMsg("s", "i", 0, math.nan, {}, {}), "uptime_s"),
    ("latency inf", lambda: ServiceStatsMsg("s", "i", 0, 1.0, {}, {"x": math.inf}), "latency_ms.x"),
    ("counter float", lambda: ServiceStatsMsg("s", "i", 0, 1.0, {"n": 1.5}, {}), "counters.n"),
    ("counter name", lambda: ServiceStatsMsg("s", "i", 0, 1.0, {3: 1}, {}), "counters"),
    ("service id", lambda: ServiceStatsMsg("s*", "i", 0, 1.0, {}, {}), "service"),
    (
        "unregistered with a transform",
        lambda: dataclasses.replace(sample_registration(), status="unregistered"),
        "transform",
    ),
    ("registered without a transform", lambda: sample_registration(transform=None), "transform"),
    (
        "transform in other frames",
        lambda: sample_registration(transform=RigidTransform.identity("kinect-0", "kinect-1")),
        "transform",
    ),
    ("negative rms", lambda: sample_registration(rms_cm=-0.5), "rms_cm"),
    ("nan rms", lambda: sample_registration(rms_cm=math.nan), "rms_cm"),
    ("bad id in path", lambda: sample_registration(path=("kinect-1", "k/0")), "path[1]"),
    ("bad sensor_id", lambda: sample_registration("kinect 1"), "sensor_id"),
    ("status", lambda: sample_registration(status="done"), "status"),
    ("source", lambda: sample_registration(source="magic"), "source"),
    (
        "extent",
        lambda: sample_registration(diversity=Diversity((1.0, -0.1, 0.0), 1, False)),
        "diversity.extent_m[1]",
    ),
    (
        "extent size",
        lambda: sample_registration(diversity=Diversity((1.0, 0.1), 1, False)),
        "diversity.extent_m",
    ),
    (
        "poor",
        lambda: sample_registration(diversity=Diversity((1.0, 0.1, 0.0), 1, 0)),
        "diversity.poor",
    ),
    ("too many notes", lambda: sample_registration(notes=("n",) * (MAX_NOTES + 1)), "notes"),
    (
        "nested registration",
        lambda: dataclasses.replace(
            sample_state(),
            sensors=(*sample_state().sensors[:2], sample_registration("kinect-2", rms_cm=-1.0)),
        ),
        "sensors[2].rms_cm",
    ),
    (
        "nested frames",
        lambda: dataclasses.replace(
            sample_state(),
            sensors=(sample_registration(transform=RigidTransform.identity("kinect-1", "x")),),
        ),
        "sensors[0].transform",
    ),
    (
        "duplicate sensors",
        lambda: dataclasses.replace(sample_state(), sensors=(sample_registration(),) * 2),
        "sensors[1].sensor_id",
    ),
    ("user mode", lambda: dataclasses.replace(sample_state(), user_mode="many"), "user_mode"),
    ("set without a transform", lambda: RegistrationCommandMsg("set", "kinect-1"), "transform"),
    (
        "set without a sensor",
        lambda: RegistrationCommandMsg("set", None, RigidTransform.identity()),
        "sensor",
    ),
    ("main without a sensor", lambda: RegistrationCommandMsg("main"), "sensor"),
    (
        "reset with a transform",
        lambda: RegistrationCommandMsg("reset", "kinect-1", RigidTransform.identity()),
        "transform",
    ),
    (
        "freeze with a transform",
        lambda: RegistrationCommandMsg("freeze", None, RigidTransform.identity()),
        "transform",
    ),
    ("unknown command", lambda: RegistrationCommandMsg("undo"), "command"),
    ("negative user id", lambda: sample_user(-1), "user_id"),
    (
        "nan fused position",
        lambda: dataclasses.replace(sample_user(), positions=_positions_with(2, 1, math.nan)),
        "positions[2][1]",
    ),
    (
        "negative fused error",
        lambda: dataclasses.replace(sample_user(), errors_cm=np.full(JOINT_COUNT, -1.0)),
        "errors_cm[0]",
    ),
    (
        "contributors shape",
        lambda: dataclasses.replace(sample_user(), contributors=np.ones(24, dtype=int)),
        "contributors",
    ),
    (
        "contributors over the limit",
        lambda: dataclasses.replace(sample_user(), contributors=np.full(JOINT_COUNT, 65)),
        "contributors[0]",
    ),
    (
        "user in another frame",
        lambda: dataclasses.replace(sample_fused_frame(), users=(sample_user(t_ns=1),)),
        "users[0].t_ns",
    ),
    (
        "user of another seq",
        lambda: dataclasses.replace(
            sample_fused_frame(), users=(sample_user(t_ns=sample_fused_frame().t_ns, seq=1),)
        ),
        "users[0].seq",
    ),
    (
        "duplicate users",
        lambda: dataclasses.replace(
            sample_fused_frame(), users=(sample_fused_frame().users[0],) * 2
        ),
        "users[1].user_id",
    ),
    ("zero rate", lambda: dataclasses.replace(sample_fused_frame(), rate_hz=0.0), "rate_hz"),
    ("nan rate", lambda: dataclasses.replace(sample_fused_frame(), rate_hz=math.nan), "rate_hz"),
    ("approach", lambda: dataclasses.replace(sample_fused_frame(), approach="mean"), "approach"),
    (
        "sensors twice",
        lambda: dataclasses.replace(sample_fused_frame(), sensors=("k1", "k1")),
        "sensors[1]",
    ),
    ("config name", lambda: FuserConfigMsg({"Rate": 1}), "settings"),
    ("config nan", lambda: FuserConfigMsg({"rate_hz": math.nan}), "settings.rate_hz"),
    ("config set", lambda: FuserConfigMsg({"rate_hz": {1}}), "settings.rate_hz"),
    (
        "config nested twice",
        lambda: FuserConfigMsg({"filters": {"a": {"b": 1}}}),
        "settings.filters.a",
    ),
    ("command sensor id", lambda: RegistrationCommandMsg("reset", "k*"), "sensor"),
]


@pytest.mark.parametrize(("name", "make", "field"), ENCODE_CASES, ids=[c[0] for c in ENCODE_CASES])
def test_encode_refuses_what_decode_would(name: str, make: Callable[[], Any], field: str) -> None:
    msg = make()
    with pytest.raises(MessageError) as err:
        msg.encode()
    assert err.value.field == field, str(err.value)


def test_encode_names_non_finite_numbers() -> None:
    msg = _frame_msg(_body_with(positions=_positions_with(7, 2, math.nan)))
    with pytest.raises(
        MessageError, match=r"^bodies\[0\]\.positions\[7\]\[2\]: not a finite number"
    ):
        msg.encode()


def test_encode_refuses_wrong_object_types() -> None:
    with pytest.raises(TypeError, match="^frame: expected a BodyFrame"):
        BodyFrameMsg("not a frame").encode()  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"^bodies\[0\]: expected a Body"):
        BodyFrameMsg(BodyFrame("k1", 0, 0, ("x",))).encode()  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="^info: expected a SensorInfo"):
        SensorInfoMsg({"sensor_id": "k1"}).encode()  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="^clock: expected a ClockStatus"):
        SensorInfoMsg(sample_info(), {"offset_ns": 0}).encode()  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="^counters: expected a mapping"):
        ServiceStatsMsg("s", "i", 0, 0.0, [("n", 1)], {}).encode()  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="^transform: expected a RigidTransform"):
        sample_registration(transform=np.eye(4)).encode()
    with pytest.raises(TypeError, match="^diversity: expected a Diversity"):
        sample_registration(diversity={"poor": True}).encode()
    with pytest.raises(TypeError, match=r"^sensors\[1\]: expected a RegistrationMsg"):
        dataclasses.replace(sample_state(), sensors=(sample_registration(), "k2")).encode()
    with pytest.raises(TypeError, match="^transform: expected a RigidTransform"):
        RegistrationCommandMsg("set", "k1", {"rotation": [1, 0, 0, 0]}).encode()  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"^users\[0\]: expected a FusedUserMsg"):
        dataclasses.replace(sample_fused_frame(), users=({"user_id": 1},)).encode()
    with pytest.raises(TypeError, match="^settings: expected a mapping"):
        FuserConfigMsg([("rate_hz", 60)]).encode()  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# What `fusionkit sub` prints
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.__name__)
def test_message_to_jsonable_is_the_validated_wire_object(cls: type) -> None:
    payload = SAMPLES[cls]().encode()
    out = message_to_jsonable(payload)
    assert out == orjson.loads(payload)
    assert orjson.loads(orjson.dumps(out)) == out  # JSON-ready
    assert message_to_jsonable(payload, summarise=False) == out  # nothing to summarise yet


def test_message_to_jsonable_uses_the_summarise_hook(monkeypatch: pytest.MonkeyPatch) -> None:
    def summarise(cls: type, d: dict) -> dict:
        return {"type": d["type"], "bodies": len(d["bodies"])}

    monkeypatch.setattr(BodyFrameMsg, "summarise", classmethod(summarise))
    payload = SAMPLES[BodyFrameMsg]().encode()
    assert message_to_jsonable(payload) == {"type": "bodies", "bodies": 2}
    assert message_to_jsonable(payload, summarise=False) == orjson.loads(payload)
    assert message_to_jsonable(ClockReplyMsg(5).encode()) == {"type": "clock", "v": 1, "t_ns": 5}


def test_messages_are_frozen() -> None:
    msg = ClockReplyMsg(1)
    with pytest.raises(AttributeError):
        msg.t_ns = 2  # type: ignore[misc]
