"""The NTU RGB+D .skeleton reader, on small files written here in the dataset's layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusionkit.formats.ntu import (
    NtuFormatError,
    frame_time_ns,
    parse_ntu_name,
    read_ntu_skeleton,
    read_ntu_skeleton_detailed,
    write_ntu_skeleton,
)

BODY_IDS = [72057594037931101, 2**64 - 1, 0]


def _make_body(rng: np.random.Generator, body_id: int) -> dict:
    """One body's values, rounded to what an NTU file holds (7 significant digits or so)."""
    q = rng.normal(size=(25, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[[15, 19, 21, 22, 23, 24]] = 0.0  # the SDK gives end joints no orientation
    return {
        "id": body_id,
        "header": [0, 1, 2, 0, 3, 0],  # clipedEdges, hand conf/state left, right, isResticted
        "lean": [round(float(rng.uniform(-1, 1)), 6), round(float(rng.uniform(-1, 1)), 6)],
        "body_state": 2,
        "xyz": np.round(rng.normal([0.0, 0.2, 3.2], 0.5, size=(25, 3)), 7),
        "depth": np.round(rng.uniform(0, 512, size=(25, 2)), 4),
        "color": np.round(rng.uniform(0, 1920, size=(25, 2)), 3),
        "q": np.round(q, 7),
        "states": rng.integers(0, 3, size=25),
    }


def _ntu_lines(frames: list[list[dict]]) -> tuple[list[str], dict]:
    """The file's lines and where things are: layout[("joint", f, b, j)] = 1-based line."""
    lines = [str(len(frames))]
    layout: dict = {}
    for f, bodies in enumerate(frames):
        lines.append(str(len(bodies)))
        layout[("body_count", f)] = len(lines)
        for b, body in enumerate(bodies):
            vals = [str(body["id"]), *map(str, body["header"]), *map(repr, body["lean"])]
            lines.append(" ".join([*vals, str(body["body_state"])]))
            layout[("header", f, b)] = len(lines)
            lines.append("25")
            layout[("joint_count", f, b)] = len(lines)
            for j in range(25):
                nums = [*body["xyz"][j], *body["depth"][j], *body["color"][j], *body["q"][j]]
                lines.append(" ".join([*(repr(float(v)) for v in nums), str(body["states"][j])]))
                layout[("joint", f, b, j)] = len(lines)
    return lines, layout


@pytest.fixture
def sample() -> tuple[list[list[dict]], list[str], dict]:
    rng = np.random.default_rng(7)
    frames = [
        [],
        [_make_body(rng, BODY_IDS[0])],
        [_make_body(rng, BODY_IDS[1]), _make_body(rng, BODY_IDS[2])],
    ]
    lines, layout = _ntu_lines(frames)
    return frames, lines, layout


def _write(tmp_path: Path, lines: list[str], name: str = "S001C002P003R001A004.skeleton") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_reads_values_exactly(tmp_path: Path, sample) -> None:
    frames, lines, _ = sample
    path = _write(tmp_path, lines)
    got = read_ntu_skeleton(path, sensor_id="C002", start_ns=5_000)
    assert [len(f.bodies) for f in got] == [0, 1, 2]
    assert [f.seq for f in got] == [0, 1, 2]
    assert [f.t_capture_ns for f in got] == [5_000, 5_000 + 33_333_333, 5_000 + 66_666_667]
    assert {f.sensor_id for f in got} == {"C002"}
    for frame, bodies in zip(got, frames, strict=True):
        for body, want in zip(frame.bodies, bodies, strict=True):
            assert body.tracking_id == want["id"] and type(body.tracking_id) is int
            np.testing.assert_array_equal(body.positions, want["xyz"])
            np.testing.assert_array_equal(body.orientations, want["q"])
            np.testing.assert_array_equal(body.states, want["states"])
    assert got[2].bodies[0].tracking_id == 2**64 - 1


def test_detailed_keeps_pixels_and_body_fields(tmp_path: Path, sample) -> None:
    frames, lines, _ = sample
    got = read_ntu_skeleton_detailed(_write(tmp_path, lines))
    assert [len(f.info) for f in got] == [0, 1, 2]
    info, want = got[1].info[0], frames[1][0]
    np.testing.assert_array_equal(info.depth_xy, want["depth"])
    np.testing.assert_array_equal(info.color_xy, want["color"])
    np.testing.assert_array_equal(info.lean, want["lean"])
    assert [
        info.clipped_edges,
        info.hand_left_confidence,
        info.hand_left_state,
        info.hand_right_confidence,
        info.hand_right_state,
        info.is_restricted,
    ] == want["header"]
    assert info.tracking_state == 2
    assert got[1].frame.bodies[0].tracking_id == BODY_IDS[0]


def test_crlf_and_blank_lines_are_accepted(tmp_path: Path, sample) -> None:
    frames, lines, _ = sample
    path = tmp_path / "x.skeleton"
    path.write_bytes(("\r\n".join(lines) + "\r\n\r\n\n").encode())
    got = read_ntu_skeleton(path)
    np.testing.assert_array_equal(got[2].bodies[1].positions, frames[2][1]["xyz"])


def test_empty_sequence(tmp_path: Path) -> None:
    assert read_ntu_skeleton(_write(tmp_path, ["0"])) == []


def test_frame_times_are_exact_30_fps() -> None:
    assert [frame_time_ns(i) for i in range(4)] == [0, 33_333_333, 66_666_667, 100_000_000]
    assert frame_time_ns(30, start_ns=7) == 1_000_000_007
    assert frame_time_ns(299) == 9_966_666_667


def test_parse_ntu_name() -> None:
    n = parse_ntu_name("/data/nturgb+d_skeletons/S017C003P020R002A060.skeleton")
    assert (n.setup, n.camera, n.performer, n.replication, n.action) == (17, 3, 20, 2, 60)
    with pytest.raises(ValueError, match="not an NTU"):
        parse_ntu_name("walk.skeleton")


def _replace_value(line: str, index: int, value: str) -> str:
    vals = line.split()
    vals[index] = value
    return " ".join(vals)


def _drop_value(line: str) -> str:
    return " ".join(line.split()[:-1])


# (what to break, how, the line it is on, message fragment)
MALFORMED = [
    (("joint", 1, 0, 4), _drop_value, "expected 12 values for a joint (joint 5 of frame 2, body 1"),
    (("joint", 2, 1, 24), lambda s: s + " 0", "expected 12 values for a joint"),
    (("joint", 2, 0, 3), lambda s: _replace_value(s, 1, "abc"), "expected a number for y"),
    (("joint", 2, 0, 3), lambda s: _replace_value(s, 0, "nan"), "expected a finite number for x"),
    (("joint", 1, 0, 0), lambda s: _replace_value(s, 11, "3"), "expected a tracking state 0..2"),
    (("joint", 1, 0, 0), lambda s: _replace_value(s, 11, "2.0"), "expected an integer for"),
    (
        ("joint_count", 1, 0),
        lambda s: "24",
        "expected joint count 25 (frame 2, body 1 of 1), got 24",
    ),
    (("joint_count", 2, 1), lambda s: "x", "expected an integer for the joint count"),
    (("header", 2, 0), _drop_value, "expected 10 values for a body header"),
    (("header", 2, 0), lambda s: _replace_value(s, 0, "-5"), "is not an unsigned 64-bit"),
    (("header", 2, 0), lambda s: _replace_value(s, 0, str(2**64)), "is not an unsigned 64-bit"),
    (("header", 1, 0), lambda s: _replace_value(s, 3, "open"), "an integer for handLeftState"),
    (("header", 1, 0), lambda s: _replace_value(s, 8, "?"), "expected a number for lean"),
    (("body_count", 2), lambda s: "two", "expected an integer for body count of frame 3"),
    (("body_count", 0), lambda s: "-1", "expected a non-negative body count"),
    (("body_count", 0), lambda s: "0 0", "expected the body count of frame 1 of 3 (one integer)"),
]


@pytest.mark.parametrize(("where", "breaker", "fragment"), MALFORMED)
def test_malformed_line_is_named(tmp_path: Path, sample, where, breaker, fragment) -> None:
    _, lines, layout = sample
    assert read_ntu_skeleton(_write(tmp_path, lines))  # the untouched file is valid
    line = layout[where]
    lines[line - 1] = breaker(lines[line - 1])
    path = _write(tmp_path, lines)
    with pytest.raises(NtuFormatError) as info:
        read_ntu_skeleton(path)
    assert info.value.line == line
    assert str(info.value).startswith(f"{path}: line {line}: ")
    assert fragment in str(info.value)


def test_bad_frame_count(tmp_path: Path, sample) -> None:
    _, lines, _ = sample
    lines[0] = "3 frames"
    with pytest.raises(NtuFormatError, match=r"line 1: expected the frame count \(one integer\)"):
        read_ntu_skeleton(_write(tmp_path, lines))


@pytest.mark.parametrize("keep", [84, 60, 30, 4, 2, 1])
def test_truncated_file(tmp_path: Path, sample, keep: int) -> None:
    _, lines, _ = sample
    assert len(lines) == 85
    path = _write(tmp_path, lines[:keep])
    with pytest.raises(NtuFormatError, match="unexpected end of file: expected") as info:
        read_ntu_skeleton(path)
    assert info.value.line == keep + 1
    assert f"line {keep + 1}:" in str(info.value)


def test_more_frames_than_declared(tmp_path: Path, sample) -> None:
    _, lines, _ = sample
    lines[0] = "2"  # the third frame's lines are left over
    with pytest.raises(NtuFormatError, match="expected the end of file after 2 frames") as info:
        read_ntu_skeleton(_write(tmp_path, lines))
    assert info.value.line == 31


def test_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "x.skeleton"
    path.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(NtuFormatError, match="not a text file"):
        read_ntu_skeleton(path)


def test_written_frames_read_back_as_they_were(tmp_path: Path) -> None:
    """write_ntu_skeleton is the reader's inverse for what a Body holds (positions to 1e-7 m,
    orientations, states, 64-bit ids); an untracked (NaN) joint comes back as the SDK writes
    one: at 0 with state 0."""
    from fusionkit.frames import Body, BodyFrame

    rng = np.random.default_rng(11)

    def body(tid: int, lost_joint: int | None = None) -> Body:
        q = rng.normal(size=(25, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        P = rng.normal([0, 0.2, 3], 0.5, (25, 3))
        if lost_joint is not None:
            P[lost_joint] = np.nan
        return Body(tid, P, rng.integers(1, 3, 25), q)

    frames = [
        BodyFrame("x", 0, 0, ()),
        BodyFrame("x", 1, 0, (body(2**64 - 1),)),
        BodyFrame("x", 2, 0, (body(5), body(7, lost_joint=4))),
    ]
    path = tmp_path / "S001C001P001R001A001.skeleton"
    assert write_ntu_skeleton(path, frames) == 3
    back = read_ntu_skeleton(path, "x")
    assert [len(f.bodies) for f in back] == [0, 1, 2]
    for f0, f1 in zip(frames, back, strict=True):
        for b0, b1 in zip(f0.bodies, f1.bodies, strict=True):
            assert b1.tracking_id == b0.tracking_id
            ok = np.isfinite(b0.positions).all(axis=1)
            np.testing.assert_allclose(b1.positions[ok], b0.positions[ok], atol=1e-7)
            np.testing.assert_allclose(b1.orientations, b0.orientations, atol=1e-7)
            np.testing.assert_array_equal(b1.states[ok], b0.states[ok])
    assert (back[2].bodies[1].positions[4] == 0).all() and back[2].bodies[1].states[4] == 0
