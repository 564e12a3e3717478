"""The JSON capture file: frames as v1 JSON lines, readable to the last whole line after a cut."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from fusionkit.export.capture_json import (
    CAPTURE_FORMAT,
    capture_header,
    frame_line,
    parse_capture,
    read_capture,
)
from fusionkit.export.frame_v1 import Marker
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, JointType

RATE = 30.0


def _frame(seq: int) -> FusedFrameMsg:
    t_ns = 1_000_000_000 + round(seq * 1e9 / RATE)
    pos = np.linspace(0.0, 1.0, JOINT_COUNT * 3).reshape(JOINT_COUNT, 3) + seq * 0.01
    pos[JointType.ThumbLeft] = np.nan  # not fused
    errors = np.full(JOINT_COUNT, 2.0)
    errors[JointType.ThumbLeft] = np.nan
    user = FusedUserMsg(
        4,
        t_ns,
        seq,
        pos,
        np.tile([1.0, 0, 0, 0], (JOINT_COUNT, 1)),
        errors,
        np.full(JOINT_COUNT, 2, dtype=np.int64),
        ("kinect-0", "kinect-1"),
    )
    return FusedFrameMsg(
        t_ns, seq, t_ns + 40_000_000, 40_000_000, RATE, "joint", "weighted", True,
        ("kinect-0", "kinect-1"), (user,),
    )  # fmt: skip


def _capture(n: int) -> bytes:
    body = b"".join(frame_line(_frame(s), [Marker(1, (0.1, 0.2, 0.3), 0.5)]) for s in range(n))
    return capture_header("take-1", 1.7e9, RATE) + body


def test_frames_round_trip_as_v1_json():
    cap = parse_capture(_capture(30))
    assert cap.header["format"] == CAPTURE_FORMAT and cap.header["rate_hz"] == RATE
    assert not cap.truncated and len(cap.frames) == 30
    assert cap.duration_s == pytest.approx(1.0, abs=1e-6)
    first = cap.frames[0]
    assert [f["seq"] for f in cap.frames] == list(range(30))
    joints = first["users"][0]["joints"]
    assert list(joints) == list(JOINT_NAMES)
    assert joints["ThumbLeft"]["position"] is None and joints["ThumbLeft"]["error_cm"] is None
    np.testing.assert_allclose(joints["Head"]["position"], _frame(0).users[0].positions[3])
    assert first["markers"] == [{"id": 1, "position": [0.1, 0.2, 0.3], "error_cm": 0.5}]
    assert first["rigid_bodies"] == []


def test_no_nan_on_the_wire():
    line = frame_line(_frame(3))
    assert b"NaN" not in line and b"nan" not in line
    assert all(
        v is None or math.isfinite(v)
        for j in orjson.loads(line)["users"][0]["joints"].values()
        for v in (j["error_cm"], *(j["position"] or ()))
    )


def test_cut_off_capture_reads_to_its_last_whole_line(tmp_path):
    data = _capture(10)
    cut = data[: len(data) - 25]  # a write that did not finish its line
    path = tmp_path / "frames.jsonl"
    path.write_bytes(cut)
    cap = read_capture(path)
    assert cap.truncated and len(cap.frames) == 9


def test_malformed_captures_are_refused_naming_the_line():
    with pytest.raises(ValueError, match="empty"):
        parse_capture(b"")
    with pytest.raises(ValueError, match="line 1: not a fusionkit-capture"):
        parse_capture(b'{"format": "other"}\n')
    data = _capture(3).split(b"\n")
    data[2] = b"{not json"
    with pytest.raises(ValueError, match="line 3: not JSON"):
        parse_capture(b"\n".join(data), "x.jsonl")
    data[2] = b'{"seq": 1}'
    with pytest.raises(ValueError, match="line 3: a frame needs"):
        parse_capture(b"\n".join(data))
    with pytest.raises(ValueError, match="line 2: expected a JSON object"):
        parse_capture(capture_header("a", 0, RATE) + b"[1, 2]\n")
