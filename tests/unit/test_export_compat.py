"""The original FusionKit's replies (fusionkit.export.compat): type tags, the 25 JointType
names, X/Y/Z objects, tracking states of fused joints, raw per-sensor skeletons, blobs,
images and error replies."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import orjson
import pytest

from fusionkit.export import compat
from fusionkit.export.frame_v1 import Marker
from fusionkit.frames import Body, BodyFrame
from fusionkit.mesh.messages import FusedFrameMsg, FusedUserMsg, MarkerFrameMsg
from fusionkit.skeleton import JOINT_COUNT, JOINT_NAMES, JointType

QUAT = np.tile([1.0, 0.0, 0.0, 0.0], (JOINT_COUNT, 1))


def _frame() -> FusedFrameMsg:
    p = np.linspace(0, 1, JOINT_COUNT * 3).reshape(JOINT_COUNT, 3) + [0, 0, 2]
    e = np.full(JOINT_COUNT, 3.0)
    c = np.full(JOINT_COUNT, 2, dtype=np.int64)
    p[JointType.ThumbLeft], e[JointType.ThumbLeft], c[JointType.ThumbLeft] = np.nan, np.nan, 0
    c[JointType.Head] = 0  # given, but from no sensor this frame (e.g. predicted)
    u = FusedUserMsg(5, 1, 2, p, QUAT, e, c, ("kinect-0",))
    return FusedFrameMsg(1, 2, 3, 0, 30.0, "joint", "best", False, ("kinect-0",), (u,))


def test_skeletons_reply_has_every_joint_as_xyz_with_extras():
    r = compat.skeletons_reply(_frame())
    assert r["type"] == compat.SKELETONS == 32
    (s,) = r["Skeletons"]
    assert s["userId"] == 5
    skel = s["absoluteRawSkeleton"]
    assert list(skel) == list(JOINT_NAMES)
    base = skel["SpineBase"]
    assert set(base) == {"position", "orientation", "error_cm", "trackingState"}
    assert base["position"] == {
        "X": 0.0,
        "Y": pytest.approx(1 / 74),
        "Z": pytest.approx(2 + 2 / 74),
    }
    assert base["orientation"] == {"W": 1.0, "X": 0.0, "Y": 0.0, "Z": 0.0}
    assert (base["error_cm"], base["trackingState"]) == (3.0, 2)
    # fused joints: 2 seen by a sensor, 1 given without one, 0 (at the origin) not given
    assert skel["Head"]["trackingState"] == 1
    thumb = skel["ThumbLeft"]
    assert thumb["trackingState"] == 0 and thumb["error_cm"] is None
    assert thumb["position"] == {"X": 0.0, "Y": 0.0, "Z": 0.0}
    assert "NaN" not in orjson.dumps(r).decode()


def test_before_the_first_frame_there_are_no_skeletons():
    assert compat.skeletons_reply(None) == {"type": 32, "Skeletons": []}
    assert compat.raw_skeletons_reply(None) == {"type": 32, "Skeletons": []}


def test_raw_skeletons_keep_the_sdk_states_ids_and_errors():
    states = np.full(JOINT_COUNT, 2, dtype=np.int8)
    states[JointType.FootLeft] = 1
    p = np.full((JOINT_COUNT, 3), 0.5)
    body = Body(2**63 + 11, p, states, QUAT)
    frame = BodyFrame("kinect-2", 9, 100, (body,))
    errors = np.full((1, JOINT_COUNT), 4.25)
    r = compat.raw_skeletons_reply(frame, errors)
    assert r["sensor"] == "kinect-2"
    (s,) = r["Skeletons"]
    assert s["userId"] == 2**63 + 11
    assert orjson.loads(orjson.dumps(r))["Skeletons"][0]["userId"] == 2**63 + 11
    skel = s["absoluteRawSkeleton"]
    assert skel["FootLeft"]["trackingState"] == 1 and skel["Head"]["error_cm"] == 4.25
    assert (
        compat.raw_skeletons_reply(frame)["Skeletons"][0]["absoluteRawSkeleton"]["Head"]["error_cm"]
        is None
    )


def test_markers_blobs_images_and_errors():
    m = compat.markers_reply([Marker(2, (1.0, 2.0, 3.0), 0.5)])
    assert m == {
        "type": 4,
        "Markers": [{"Position": {"X": 1.0, "Y": 2.0, "Z": 3.0}, "Id": 2, "error_cm": 0.5}],
    }
    assert compat.markers_reply() == {"type": 4, "Markers": []}
    b = compat.blobs_reply([compat.Blob(10.0, 20.0, 3.0, 4.0)])
    assert b == {
        "type": 1024,
        "Blobs": [{"Position": {"X": 10.0, "Y": 20.0}, "Dimensions": {"X": 3.0, "Y": 4.0}}],
    }
    img = compat.image_reply(compat.DEPTH_IMAGE, b"\x89PNG")
    assert img["type"] == 8 and base64.b64decode(img["Frame"]) == b"\x89PNG"
    assert compat.image_reply(compat.THRESHOLD_IMAGE, b"")["type"] == 768
    with pytest.raises(ValueError, match="kind"):
        compat.image_reply(32, b"")
    e = compat.error_reply("unknown request 'xyz'", "x" * 100)
    assert e["type"] == -1 and e["error"] and len(e["request"]) == 16


def test_a_sensors_marker_candidates_as_markers_and_blobs():
    m = MarkerFrameMsg(
        "kinect-1",
        3,
        10,
        positions=np.array([[0.1, 0.2, 2.0], [0.5, 0.5, 3.0]]),
        errors_cm=np.array([0.5, 1.25]),
        blob_uv=np.array([[10.0, 20.0], [30.5, 40.0]]),
        blob_area=np.array([9, 25], dtype=np.int64),
        corona_samples=np.array([5, 5], dtype=np.int64),
    )
    markers = compat.sensor_markers(m)
    assert [(k.id, k.position, k.error_cm) for k in markers] == [
        (0, (0.1, 0.2, 2.0), 0.5),
        (1, (0.5, 0.5, 3.0), 1.25),
    ]
    assert compat.sensor_blobs(m) == [
        compat.Blob(10.0, 20.0, 3.0, 3.0),
        compat.Blob(30.5, 40.0, 5.0, 5.0),
    ]
    assert compat.sensor_markers(MarkerFrameMsg("kinect-1", 0, 0)) == []


def test_threshold_and_depth_images_are_pngs_of_the_frame():
    ir = np.zeros((4, 6), dtype=np.uint16)
    ir[0, 0], ir[1, 1], ir[2, 2] = 8191, 4200, 4000  # full scale, just over half, just under
    t = cv2.imdecode(np.frombuffer(compat.threshold_png(ir), np.uint8), cv2.IMREAD_UNCHANGED)
    assert t.dtype == np.uint8 and t.shape == (4, 6)
    assert (t[0, 0], t[1, 1], t[2, 2], t[3, 3]) == (255, 255, 0, 0)
    # a gain of 2 lifts 4000 over the threshold
    t2 = cv2.imdecode(np.frombuffer(compat.threshold_png(ir, gain=2.0), np.uint8), -1)
    assert t2[2, 2] == 255
    depth = np.arange(24, dtype=np.uint16).reshape(4, 6) * 1000
    d = cv2.imdecode(np.frombuffer(compat.depth_png(depth), np.uint8), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and (d == depth).all()
