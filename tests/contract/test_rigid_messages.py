"""The contract of the fused markers, rigid bodies and the rigid-body command messages."""

from __future__ import annotations

import copy

import numpy as np
import orjson
import pytest

from fusionkit.mesh.messages import (
    FusedMarkersMsg,
    MessageError,
    RigidBodyMsg,
    RigidCommandMsg,
    RigidDefinition,
    RigidDefinitionsMsg,
    decode_message,
    message_to_jsonable,
)


def sample_markers(k: int = 3) -> FusedMarkersMsg:
    rng = np.random.default_rng(k)
    return FusedMarkersMsg(
        t_ns=2_000_000,
        seq=7,
        t_published_ns=2_040_000,
        sensors=("kinect-0", "kinect-1"),
        ids=np.arange(k, dtype=np.int64) + 4,
        positions=rng.uniform(-1, 3, (k, 3)),
        errors_cm=rng.uniform(0.2, 3, k),
        contributors=rng.integers(1, 3, k),
    )


def sample_body() -> RigidBodyMsg:
    return RigidBodyMsg(
        "wand",
        2_000_000,
        7,
        np.array([0.1, 1.2, 2.5]),
        np.array([0.5, 0.5, -0.5, 0.5]),
        0.63,
        np.array([4, -1, 6, 5]),
        0.93,
    )


SAMPLES = {
    FusedMarkersMsg: sample_markers,
    RigidBodyMsg: sample_body,
    RigidCommandMsg: lambda: RigidCommandMsg(
        "define", "wand", np.array([[0, 0, 1.0], [0.1, 0, 1.0], [0, 0.13, 1.0]])
    ),
    RigidDefinitionsMsg: lambda: RigidDefinitionsMsg(
        0.015,
        (RigidDefinition("wand", np.array([[0, 0, 0.0], [0.1, 0, 0.0], [0, 0.13, 0.01]])),),
    ),
}


def wire(cls) -> dict:
    return orjson.loads(SAMPLES[cls]().encode())


def test_golden_rigid_body() -> None:
    assert wire(RigidBodyMsg) == {
        "type": "rigid_body",
        "v": 1,
        "name": "wand",
        "t_ns": 2_000_000,
        "seq": 7,
        "position": [0.1, 1.2, 2.5],
        "orientation": [0.5, 0.5, -0.5, 0.5],
        "error_cm": 0.63,
        "marker_ids": [4, -1, 6, 5],
        "markers_used": 3,
        "confidence": 0.93,
    }


def test_golden_fused_markers() -> None:
    msg = FusedMarkersMsg(
        5, 1, 9, ("k1",), np.array([3]), np.array([[0.1, 0.2, 2.0]]), np.array([0.5]), np.array([2])
    )
    assert orjson.loads(msg.encode()) == {
        "type": "fused_markers",
        "v": 1,
        "t_ns": 5,
        "seq": 1,
        "t_published_ns": 9,
        "sensors": ["k1"],
        "markers": [{"id": 3, "position": [0.1, 0.2, 2.0], "error_cm": 0.5, "contributors": 2}],
    }
    assert orjson.loads(FusedMarkersMsg(5, 1, 9).encode())["markers"] == []


@pytest.mark.parametrize("cls", list(SAMPLES), ids=lambda c: c.__name__)
def test_round_trips_within_the_roundings(cls) -> None:
    msg = SAMPLES[cls]()
    back = cls.decode(msg.encode())
    assert isinstance(decode_message(msg.encode()), cls)
    assert message_to_jsonable(msg.encode()) == orjson.loads(msg.encode())
    assert back.encode() == msg.encode()


def test_fused_markers_keep_their_arrays() -> None:
    msg = sample_markers(5)
    back = FusedMarkersMsg.decode(msg.encode())
    assert np.array_equal(back.ids, msg.ids) and np.array_equal(back.contributors, msg.contributors)
    assert np.abs(back.positions - msg.positions).max() <= 0.5e-4
    assert np.abs(back.errors_cm - msg.errors_cm).max() <= 0.005
    assert back.sensors == msg.sensors and len(back) == 5


def test_list_and_remove_commands() -> None:
    assert RigidCommandMsg.decode(RigidCommandMsg("list").encode()).name is None
    back = RigidCommandMsg.decode(RigidCommandMsg("remove", "wand").encode())
    assert (back.command, back.name, back.markers.shape) == ("remove", "wand", (0, 3))


def _set(d: dict, path: list, value) -> dict:
    d = copy.deepcopy(d)
    at = d
    for k in path[:-1]:
        at = at[k]
    if value is _DEL:
        del at[path[-1]]
    else:
        at[path[-1]] = value
    return d


_DEL = object()

CASES = [
    (FusedMarkersMsg, ["t_ns"], 1.5, "t_ns"),
    (FusedMarkersMsg, ["seq"], -1, "seq"),
    (FusedMarkersMsg, ["t_published_ns"], _DEL, "t_published_ns"),
    (FusedMarkersMsg, ["sensors"], ["a/b"], "sensors[0]"),
    (FusedMarkersMsg, ["markers"], {}, "markers"),
    (FusedMarkersMsg, ["markers", 0], 3, "markers[0]"),
    (FusedMarkersMsg, ["markers", 0, "id"], -2, "markers[0].id"),
    (FusedMarkersMsg, ["markers", 1, "id"], 4, "markers[1].id"),  # a duplicate
    (FusedMarkersMsg, ["markers", 0, "position"], [0, 0], "markers[0].position"),
    (FusedMarkersMsg, ["markers", 0, "position", 2], "1", "markers[0].position[2]"),
    (FusedMarkersMsg, ["markers", 0, "error_cm"], -0.1, "markers[0].error_cm"),
    (FusedMarkersMsg, ["markers", 0, "contributors"], 0, "markers[0].contributors"),
    (RigidBodyMsg, ["name"], "*", "name"),
    (RigidBodyMsg, ["t_ns"], None, "t_ns"),
    (RigidBodyMsg, ["seq"], "1", "seq"),
    (RigidBodyMsg, ["position"], [0, 1, float("nan")], "position[2]"),
    (RigidBodyMsg, ["orientation"], [1, 1, 0, 0], "orientation"),
    (RigidBodyMsg, ["error_cm"], -1, "error_cm"),
    (RigidBodyMsg, ["marker_ids"], [1, 2], "marker_ids"),
    (RigidBodyMsg, ["marker_ids", 1], -2, "marker_ids[1]"),
    (RigidBodyMsg, ["marker_ids", 2], 4, "marker_ids[2]"),  # a duplicate
    (RigidBodyMsg, ["markers_used"], 4, "markers_used"),
    (RigidBodyMsg, ["confidence"], 1.5, "confidence"),
    (RigidCommandMsg, ["command"], "rename", "command"),
    (RigidCommandMsg, ["name"], None, "name"),
    (RigidCommandMsg, ["markers"], [[0, 0, 1]], "markers"),
    (RigidCommandMsg, ["markers", 0], [0, 0], "markers[0]"),
    (RigidDefinitionsMsg, ["threshold_m"], 0, "threshold_m"),
    (RigidDefinitionsMsg, ["bodies"], None, "bodies"),
    (RigidDefinitionsMsg, ["bodies", 0], [], "bodies[0]"),
    (RigidDefinitionsMsg, ["bodies", 0, "name"], "", "bodies[0].name"),
    (RigidDefinitionsMsg, ["bodies", 0, "markers"], [[0, 0, 0]], "bodies[0].markers"),
]


@pytest.mark.parametrize(
    ("cls", "path", "value", "field"), CASES, ids=[f"{c[0].__name__}-{c[3]}" for c in CASES]
)
def test_malformed_field_is_refused_naming_it(cls, path, value, field) -> None:
    d = wire(cls)
    if cls is FusedMarkersMsg and path[:2] == ["markers", 1]:
        d["markers"][1]["id"] = d["markers"][0]["id"]
    else:
        d = _set(d, path, value)
    with pytest.raises(MessageError) as err:
        cls.decode(orjson.dumps(d))
    assert err.value.field == field, str(err.value)
    assert str(err.value).startswith(f"{field}: ")


def test_every_field_has_a_malformed_case() -> None:
    tested = {(c[0], c[3]) for c in CASES}
    for cls in SAMPLES:
        d = wire(cls)
        for k in d:
            if k in ("type", "v"):
                continue
            assert any(c == cls and (f == k or f.startswith(k + "[")) for c, f in tested), (
                cls,
                k,
            )


def test_only_a_define_carries_markers() -> None:
    d = wire(RigidCommandMsg)
    d["command"] = "remove"
    with pytest.raises(MessageError, match="^markers: only a define carries markers"):
        RigidCommandMsg.decode(orjson.dumps(d))


def test_encode_refuses_what_decode_would() -> None:
    with pytest.raises(MessageError, match="^positions: expected shape"):
        FusedMarkersMsg(
            1, 1, 1, (), np.array([1]), np.zeros((2, 3)), np.zeros(1), np.ones(1)
        ).encode()
    with pytest.raises(MessageError, match="^markers_used"):
        RigidBodyMsg(
            "w", 1, 1, np.zeros(3), np.array([1.0, 0, 0, 0]), 1.0, np.array([1, -1, -1]), 0.5
        ).encode()
