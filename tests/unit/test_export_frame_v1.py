"""The v1 frame model (fusionkit.export.frame_v1): the exact shape the viewer reads, nulls for
joints the fuser could not give (never NaN in the JSON), and the stream's query filter."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from fusionkit.export.frame_v1 import (
    FrameFilter,
    Marker,
    RigidBody,
    frame_v1,
    fused_markers,
    rigid_body,
    user_v1,
)
from fusionkit.mesh.messages import FusedFrameMsg, FusedMarkersMsg, FusedUserMsg, RigidBodyMsg
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, JointType


def _user(uid: int, missing=()) -> FusedUserMsg:
    p = np.arange(JOINT_COUNT * 3, dtype=float).reshape(JOINT_COUNT, 3) / 100 + uid
    e = np.full(JOINT_COUNT, 1.5)
    c = np.full(JOINT_COUNT, 2, dtype=np.int64)
    for j in missing:
        p[j], e[j], c[j] = np.nan, np.nan, 0
    q = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))
    return FusedUserMsg(uid, 10, 7, p, q, e, c, ("kinect-0",))


def _frame(*users: FusedUserMsg) -> FusedFrameMsg:
    return FusedFrameMsg(
        10, 7, 20, 35_000_000, 30.0, "bone", "weighted", True, ("kinect-0",), users
    )


def test_the_frame_has_exactly_the_contracts_members():
    d = frame_v1(_frame(_user(1)))
    assert list(d) == [
        "v", "t_ns", "seq", "rate_hz", "delay_ns", "registered", "approach", "data_model",
        "sensors", "users", "markers", "rigid_bodies",
    ]  # fmt: skip
    assert (d["v"], d["t_ns"], d["seq"], d["delay_ns"]) == (1, 10, 7, 35_000_000)
    (u,) = d["users"]
    assert u["user_id"] == 1 and u["sensors"] == ["kinect-0"]
    assert list(u["joints"]) == list(JOINT_NAMES)
    head = u["joints"]["Head"]
    assert head == {
        "position": pytest.approx([1.09, 1.10, 1.11]),
        "orientation": [1.0, 0.0, 0.0, 0.0],
        "error_cm": 1.5,
        "contributors": 2,
    }


def test_joints_not_fused_are_null_and_nan_never_reaches_the_json():
    user = _user(3, missing=(JointType.HandTipLeft, JointType.Head))
    text = orjson.dumps(frame_v1(_frame(user))).decode()
    assert "NaN" not in text and "nan" not in text.lower().replace("data_model", "")
    joints = orjson.loads(text)["users"][0]["joints"]
    for name in ("HandTipLeft", "Head"):
        assert joints[name]["position"] is None and joints[name]["error_cm"] is None
        assert joints[name]["contributors"] == 0
    assert joints["Neck"]["position"] is not None


def test_a_filter_keeps_users_and_joints_in_jointtype_order():
    f = FrameFilter.parse({"users": "3,1", "joints": "HandLeft,Head"})
    assert f.users == frozenset({1, 3}) and f.joints == (JointType.Head, JointType.HandLeft)
    d = frame_v1(_frame(_user(1), _user(2), _user(3)), f)
    assert [u["user_id"] for u in d["users"]] == [1, 3]
    assert all(list(u["joints"]) == ["Head", "HandLeft"] for u in d["users"])
    assert FrameFilter.parse({}) == FrameFilter()
    assert list(user_v1(_user(1), [JointType.SpineBase])["joints"]) == ["SpineBase"]


@pytest.mark.parametrize(
    "query, words",
    [
        ({"users": ""}, "users"),
        ({"users": "1,,2"}, "users"),
        ({"users": "-1"}, "users"),
        ({"users": "1e3"}, "users"),
        ({"users": "9" * 30}, "users"),
        ({"users": ",".join(map(str, range(65)))}, "at most 64"),
        ({"joints": "Nose"}, "Nose"),
        ({"joints": "head"}, "head"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_a_bad_filter_is_refused_naming_the_option(query, words):
    with pytest.raises(ValueError, match=words):
        FrameFilter.parse(query)


def test_markers_and_rigid_bodies_have_their_shapes():
    m = Marker(4, (0.1, 0.2, 0.3), math.nan)
    b = RigidBody("wand", (0.0, 1.0, 2.0), (1.0, 0.0, 0.0, 0.0), 0.8, 0.9, (4, 5, 6))
    d = frame_v1(_frame(), markers=[m], rigid_bodies=[b])
    assert d["markers"] == [{"id": 4, "position": [0.1, 0.2, 0.3], "error_cm": None}]
    assert d["rigid_bodies"] == [
        {
            "name": "wand",
            "position": [0.0, 1.0, 2.0],
            "orientation": [1.0, 0.0, 0.0, 0.0],
            "error_cm": 0.8,
            "confidence": 0.9,
            "markers": [4, 5, 6],
        }
    ]


def test_the_fusers_markers_and_rigid_bodies_convert():
    m = FusedMarkersMsg(
        1,
        2,
        3,
        ("kinect-0",),
        ids=np.array([5, 8], dtype=np.int64),
        positions=np.array([[0.0, 1.0, 2.0], [0.5, 1.5, 2.5]]),
        errors_cm=np.array([0.3, 0.4]),
        contributors=np.array([2, 1], dtype=np.int64),
    )
    assert fused_markers(m) == [Marker(5, (0.0, 1.0, 2.0), 0.3), Marker(8, (0.5, 1.5, 2.5), 0.4)]
    b = RigidBodyMsg(
        "wand",
        1,
        2,
        position=np.array([0.1, 0.2, 0.3]),
        orientation=np.array([0.0, 1.0, 0.0, 0.0]),
        error_cm=0.5,
        marker_ids=np.array([5, -1, 8, 9], dtype=np.int64),
        confidence=0.75,
    )
    assert rigid_body(b) == RigidBody(
        "wand", (0.1, 0.2, 0.3), (0.0, 1.0, 0.0, 0.0), 0.5, 0.75, (5, -1, 8, 9)
    )
