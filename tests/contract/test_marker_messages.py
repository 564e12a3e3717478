"""The contract of the marker candidates (``markers``) and of the binary image frames."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import orjson
import pytest

from fusionkit.mesh.messages import (
    MAX_MARKERS,
    MarkerFrameMsg,
    MessageError,
    decode_message,
    message_to_jsonable,
)
from fusionkit.mesh.messages.images import ImageFrameMsg


def sample_markers(m: int = 2) -> MarkerFrameMsg:
    rng = np.random.default_rng(m)
    return MarkerFrameMsg(
        "kinect-1",
        41,
        1_000_000,
        rng.uniform(-1, 3, (m, 3)),
        rng.uniform(0.1, 5, m),
        rng.uniform(0, 500, (m, 2)),
        rng.integers(1, 90, m),
        rng.integers(0, 40, m),
        t_sent_ns=1_000_900,
    )


def test_markers_round_trip_within_the_roundings() -> None:
    msg = sample_markers(5)
    back = MarkerFrameMsg.decode(msg.encode())
    assert (back.sensor_id, back.seq, back.t_capture_ns, back.t_sent_ns) == (
        "kinect-1",
        41,
        1_000_000,
        1_000_900,
    )
    assert np.abs(back.positions - msg.positions).max() <= 0.5e-4
    assert np.abs(back.errors_cm - msg.errors_cm).max() <= 0.005
    assert np.abs(back.blob_uv - msg.blob_uv).max() <= 0.0005
    assert np.array_equal(back.blob_area, msg.blob_area)
    assert np.array_equal(back.corona_samples, msg.corona_samples)
    assert isinstance(decode_message(msg.encode()), MarkerFrameMsg)


def test_golden_markers_wire_object() -> None:
    msg = MarkerFrameMsg(
        "k1",
        3,
        5000,
        np.array([[0.1, -0.2, 2.5]]),
        np.array([0.8]),
        np.array([[256.5, 211.25]]),
        np.array([12]),
        np.array([30]),
    )
    assert message_to_jsonable(msg.encode()) == {
        "type": "markers",
        "v": 1,
        "sensor": "k1",
        "seq": 3,
        "t_capture_ns": 5000,
        "t_sent_ns": None,
        "markers": [
            {
                "position": [0.1, -0.2, 2.5],
                "error_cm": 0.8,
                "blob": {"u": 256.5, "v": 211.25, "area": 12, "samples": 30},
            }
        ],
    }


def test_a_frame_without_markers_is_a_message_too() -> None:
    back = MarkerFrameMsg.decode(MarkerFrameMsg("k1", 0, 1).encode())
    assert len(back) == 0 and back.positions.shape == (0, 3)


def _mutated(path: list, value) -> bytes:
    d = orjson.loads(sample_markers(2).encode())
    obj = d
    for k in path[:-1]:
        obj = obj[k]
    if value is KeyError:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value
    return orjson.dumps(d)


@pytest.mark.parametrize(
    "path, value, field",
    [
        (["sensor"], "a/b", "sensor"),
        (["seq"], -1, "seq"),
        (["markers"], {}, "markers"),
        (["markers", 1, "position"], [1.0, 2.0], "markers[1].position"),
        (["markers", 0, "position", 2], float("nan"), "markers[0].position"),
        (["markers", 0, "error_cm"], -0.5, "markers[0].error_cm"),
        (["markers", 0, "error_cm"], True, "markers[0].error_cm"),
        (["markers", 1, "blob", "area"], 0, "markers[1].blob.area"),
        (["markers", 1, "blob", "samples"], 2.5, "markers[1].blob.samples"),
        (["markers", 0, "blob", "u"], 1e9, "markers[0].blob.u"),
        (["markers", 0, "blob"], KeyError, "markers[0].blob"),
        (["t_capture_ns"], KeyError, "t_capture_ns"),
    ],
)
def test_malformed_markers_are_refused_naming_the_field(path, value, field) -> None:
    if isinstance(value, float) and value != value:  # NaN is not JSON: write it as text
        payload = _mutated(path, 12345.678).replace(b"12345.678", b"NaN")
    else:
        payload = _mutated(path, value)
    with pytest.raises(MessageError) as err:
        MarkerFrameMsg.decode(payload)
    assert err.value.field.startswith(field) or err.value.field == "payload"


def test_too_many_markers_are_refused() -> None:
    d = orjson.loads(sample_markers(1).encode())
    d["markers"] = d["markers"] * (MAX_MARKERS + 1)
    with pytest.raises(MessageError, match="markers"):
        MarkerFrameMsg.decode(orjson.dumps(d))


def test_encode_refuses_arrays_of_mismatched_lengths() -> None:
    msg = sample_markers(3)
    bad = dataclasses.replace(msg, errors_cm=msg.errors_cm[:2])
    with pytest.raises(MessageError, match="errors_cm"):
        bad.encode()


def _images(h: int = 424, w: int = 512) -> ImageFrameMsg:
    rng = np.random.default_rng(0)
    ir = rng.integers(0, 8192, (h, w)).astype(np.uint16)
    depth = rng.integers(0, 8000, (h, w)).astype(np.uint16)
    return ImageFrameMsg("kinect-0", 7, 123_456_789, ir, depth, t_sent_ns=123_456_999)


def test_image_frames_round_trip_bit_exact_without_a_copy() -> None:
    msg = _images()
    payload = msg.encode()
    assert len(payload) == 36 + len("kinect-0") + 4 * 512 * 424
    back = ImageFrameMsg.decode(payload)
    assert (back.sensor_id, back.seq, back.t_capture_ns, back.t_sent_ns) == (
        "kinect-0",
        7,
        123_456_789,
        123_456_999,
    )
    assert np.array_equal(back.ir, msg.ir) and np.array_equal(back.depth, msg.depth)
    assert not back.ir.flags.writeable  # a view of the payload


@pytest.mark.parametrize(
    "damage, field",
    [
        (lambda p: p[:-1], "payload"),
        (lambda p: p + b"\0\0", "payload"),
        (lambda p: p[:20], "payload"),
        (lambda p: b"XXXX" + p[4:], "magic"),
        (lambda p: p[:4] + b"\x02" + p[5:], "version"),
        (lambda p: p[:5] + b"\x00" + p[6:], "sensor"),
        (lambda p: p[:6] + struct.pack("<H", 640) + p[8:], "payload"),
        (lambda p: p[:36] + b"kinect/0" + p[44:], "sensor"),
    ],
)
def test_malformed_image_frames_are_refused_naming_the_field(damage, field) -> None:
    with pytest.raises(MessageError) as err:
        ImageFrameMsg.decode(damage(_images(8, 8).encode()))
    assert err.value.field == field


def test_image_encode_refuses_what_a_reader_would_refuse() -> None:
    msg = _images(4, 4)
    for bad, field in (
        (dict(depth=msg.depth[:3]), "depth"),
        (dict(ir=msg.ir.astype(np.int32)), "ir"),
        (dict(ir=np.full((4, 4), 9000, np.uint16)), "ir"),
        (dict(sensor_id="a b"), "sensor"),
    ):
        with pytest.raises(MessageError) as err:
            dataclasses.replace(msg, **bad).encode()
        assert err.value.field == field


def test_mask_commands_and_states_round_trip_and_refuse_what_is_wrong() -> None:
    from fusionkit.mesh.messages import MarkerMaskMsg

    for msg in (
        MarkerMaskMsg("learn", "*", 30),
        MarkerMaskMsg("clear", "kinect-2"),
        MarkerMaskMsg("state", "kinect-0", 12, 340, 2),
    ):
        assert MarkerMaskMsg.decode(msg.encode()) == msg
        assert isinstance(decode_message(msg.encode()), MarkerMaskMsg)
    good = orjson.loads(MarkerMaskMsg("learn", "*", 30).encode())
    for field, value in (
        ("action", "forget"),
        ("sensor", "a/b"),
        ("frames", 0),  # learn needs frames
        ("frames", 10_000),
        ("masked_px", -1),
        ("regions", 1.5),
    ):
        d = dict(good, **{field: value})
        with pytest.raises(MessageError) as err:
            MarkerMaskMsg.decode(orjson.dumps(d))
        assert err.value.field == field
