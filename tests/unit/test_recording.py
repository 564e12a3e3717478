"""The recording format: round trips, truth separation, truncation, atomicity and validation."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import orjson
import pytest

from fusionkit.formats.recording import (
    FORMAT_VERSION,
    TRUTH_RECORD_TYPES,
    BodyRecord,
    RecordingEnd,
    RecordingError,
    RecordingHeader,
    RecordingWriter,
    SensorTruth,
    TruthExtrinsics,
    intrinsics_from_dict,
    intrinsics_to_dict,
    iter_records,
    read_recording,
    sensor_info_from_dict,
    sensor_info_to_dict,
)
from fusionkit.frames import Body, BodyFrame, Intrinsics, SensorInfo, TruthFrame
from fusionkit.geometry import RigidTransform, look_at

POS_TOL = 0.5e-4 + 1e-12  # 4 decimals
QUAT_TOL = 0.5e-5 + 1e-12  # 5 decimals


@pytest.fixture
def sensors() -> list[SensorInfo]:
    return [
        SensorInfo(
            "k0",
            "001530565347",
            Intrinsics(365.1, 364.9, 256.3, 207.7, (0.09, -0.27, 0.0, 0.001, 0.09)),
            source="sim",
            extra={"site": "lab", "height_m": 1.5},
        ),
        SensorInfo("k1", "299150235147", Intrinsics(367.0, 367.0, 250.0, 210.0), fps=30.0),
    ]


def _body(rng: np.random.Generator, tracking_id: int) -> Body:
    q = rng.normal(size=(25, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Body(
        tracking_id,
        rng.normal([0.0, 0.0, 2.5], 0.6, size=(25, 3)),
        rng.integers(0, 3, size=25),
        q,
    )


def _truth_extrinsics() -> dict[str, SensorTruth]:
    c2w0 = RigidTransform(look_at([0, 1.5, -2.5], [0, 1, 0]), [0, 1.5, -2.5], "k0", "world")
    c2w1 = RigidTransform(look_at([2.5, 1.4, 0.3], [0, 1, 0]), [2.5, 1.4, 0.3], "k1", "world")
    return {
        "k0": SensorTruth(
            c2w0, offset_ns=1_234_567, drift_ppm=-12.5, epoch_ns=1_767_225_600_000_000_000
        ),
        "k1": SensorTruth(c2w1),  # clock error unknown
    }


def _write_sample(path: Path, sensors: list[SensorInfo], seed: int = 0) -> dict:
    """Write a recording with interleaved sensors, 0..3 bodies per frame, truth and extrinsics.

    Returns what was written, in order, for comparison.
    """
    rng = np.random.default_rng(seed)
    written: dict = {"bodies": [], "truth": [], "extr": [], "order": []}
    ids = [72057594037931101, 2**64 - 1, 7, 0]
    with RecordingWriter(
        path, sensors, {"seed": seed, "scenario": "unit"}, description="2 cams"
    ) as w:
        extr = _truth_extrinsics()
        w.write_truth_extrinsics(extr)
        written["extr"].append((extr, None))
        written["order"].append("truth_extrinsics")
        for i in range(12):
            sid = sensors[i % 2].sensor_id
            n_bodies = [0, 1, 3, 2][i % 4]
            frame = BodyFrame(
                sid,
                i // 2,
                10_000_000_000 + i * 16_666_667,
                tuple(_body(rng, ids[b]) for b in range(n_bodies)),
            )
            arrival = None if i % 3 == 0 else frame.t_capture_ns + 4_000_000 + i
            w.write_bodies(frame, t_arrival_ns=arrival)
            written["bodies"].append((frame, arrival))
            written["order"].append("bodies")
            if i % 4 == 0:
                n_people = [1, 0, 2][(i // 4) % 3]
                truth = TruthFrame(
                    9_000_000_000 + i * 8_333_333,
                    np.arange(n_people) + 40,
                    rng.normal(size=(n_people, 25, 3)),
                )
                w.write_truth(truth)
                written["truth"].append(truth)
                written["order"].append("truth")
        w.write_truth_extrinsics(extr, t_ns=9_500_000_000)
        written["extr"].append((extr, 9_500_000_000))
        written["order"].append("truth_extrinsics")
    return written


def _assert_frames_equal(got: BodyFrame, want: BodyFrame) -> None:
    assert (got.sensor_id, got.seq, got.t_capture_ns) == (
        want.sensor_id,
        want.seq,
        want.t_capture_ns,
    )
    assert len(got.bodies) == len(want.bodies)
    for gb, wb in zip(got.bodies, want.bodies, strict=True):
        assert gb.tracking_id == wb.tracking_id and type(gb.tracking_id) is int
        assert np.max(np.abs(gb.positions - wb.positions)) <= POS_TOL
        assert np.max(np.abs(gb.orientations - wb.orientations)) <= QUAT_TOL
        np.testing.assert_array_equal(gb.states, wb.states)
        # really rounded, not just close: the file holds 4 / 5 decimals
        np.testing.assert_allclose(gb.positions * 1e4, np.round(gb.positions * 1e4), atol=1e-6)


@pytest.mark.parametrize("name", ["rec.jsonl", "rec.jsonl.gz"])
def test_round_trip(tmp_path: Path, sensors: list[SensorInfo], name: str) -> None:
    path = tmp_path / name
    written = _write_sample(path, sensors)
    assert path.exists() and not (tmp_path / (name + ".tmp")).exists()
    assert (path.read_bytes()[:2] == b"\x1f\x8b") == name.endswith(".gz")

    rec = read_recording(path)
    assert not rec.truncated and rec.include_truth
    assert rec.header.version == FORMAT_VERSION
    assert rec.sensors == tuple(sensors)
    assert rec.meta == {"seed": 0, "scenario": "unit"}
    assert rec.header.description == "2 cams"
    assert rec.header.created_utc.endswith("Z")

    assert len(rec.body_records) == len(written["bodies"])
    for got, (frame, arrival) in zip(rec.body_records, written["bodies"], strict=True):
        assert got.t_arrival_ns == arrival
        _assert_frames_equal(got.frame, frame)
    assert [len(f.bodies) for f in rec.frames("k0")] == [0, 3, 0, 3, 0, 3]
    assert [len(f.bodies) for f in rec.frames("k1")] == [1, 2, 1, 2, 1, 2]
    by_sensor = rec.frames_by_sensor()
    assert [f.seq for f in by_sensor["k1"]] == list(range(6))
    assert [f.sensor_id for f in rec.iter_frames()] == ["k0", "k1"] * 6
    with pytest.raises(KeyError):
        rec.frames("k9")

    assert len(rec.truth) == len(written["truth"]) == 3
    for got, want in zip(rec.truth, written["truth"], strict=True):
        assert got.t_ns == want.t_ns
        np.testing.assert_array_equal(got.person_ids, want.person_ids)
        assert got.positions.shape == want.positions.shape
        if want.positions.size:
            assert np.max(np.abs(got.positions - want.positions)) <= POS_TOL

    assert len(rec.truth_extrinsics) == 2
    for got, (want, t_ns) in zip(rec.truth_extrinsics, written["extr"], strict=True):
        assert got.t_ns == t_ns
        assert set(got.sensors) == {"k0", "k1"}
        for sid, st in want.items():
            g = got.sensors[sid]
            np.testing.assert_array_equal(g.cam2world.matrix, st.cam2world.matrix)  # full precision
            assert (g.cam2world.source, g.cam2world.target) == (sid, "world")
            assert (g.offset_ns, g.drift_ppm, g.epoch_ns) == (
                st.offset_ns,
                st.drift_ppm,
                st.epoch_ns,
            )


def test_iter_records_streams_in_written_order(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl"
    written = _write_sample(path, sensors)
    kinds = {BodyRecord: "bodies", TruthFrame: "truth", TruthExtrinsics: "truth_extrinsics"}
    items = list(iter_records(path))
    assert isinstance(items[0], RecordingHeader)
    assert isinstance(items[-1], RecordingEnd)
    assert items[-1].counts == {"bodies": 12, "truth": 3, "truth_extrinsics": 2}
    assert not items[-1].truncated
    assert [kinds[type(r)] for r in items[1:-1]] == written["order"]


@pytest.mark.parametrize("name", ["rec.jsonl", "rec.jsonl.gz"])
def test_include_truth_false_never_yields_truth(tmp_path: Path, sensors, name: str) -> None:
    path = tmp_path / name
    _write_sample(path, sensors)
    items = list(iter_records(path, include_truth=False))
    assert {type(r) for r in items} == {RecordingHeader, BodyRecord, RecordingEnd}
    assert items[-1].counts["truth"] == 3  # still counted (and checked against the end record)
    rec = read_recording(path, include_truth=False)
    assert rec.truth == () and rec.truth_extrinsics == () and not rec.include_truth
    assert len(rec.body_records) == 12


def test_truth_is_only_in_truth_records(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl"
    _write_sample(path, sensors)
    records = [orjson.loads(line) for line in path.read_bytes().splitlines()]
    truth_lines = [r for r in records if r["type"] in TRUTH_RECORD_TYPES]
    assert len(truth_lines) == 5
    header = records[0]
    for s in header["rig"]["sensors"]:
        assert "cam2world" not in s and "offset_ns" not in s and "drift_ppm" not in s
    for r in records:
        if r["type"] == "bodies":
            assert set(r) <= {"type", "sensor", "seq", "t_capture_ns", "t_arrival_ns", "bodies"}


def test_rounding_in_the_file(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl"
    body = Body(
        1,
        np.full((25, 3), 1.234567891),
        np.full(25, 2),
        np.tile([0.123456789, -0.0000001, 0.5, 0.75], (25, 1)),
    )
    with RecordingWriter(path, sensors) as w:
        w.write_bodies(BodyFrame("k0", 0, 0, (body,)))
    line = orjson.loads(path.read_bytes().splitlines()[1])
    assert line["bodies"][0]["p"][0] == [1.2346, 1.2346, 1.2346]
    assert line["bodies"][0]["q"][0] == [0.12346, 0.0, 0.5, 0.75]
    assert b"-0.0," not in path.read_bytes()


def _drop_end(path: Path) -> None:
    lines = path.read_bytes().splitlines(keepends=True)
    assert orjson.loads(lines[-1])["type"] == "end"
    path.write_bytes(b"".join(lines[:-1]))


def test_truncated_file_is_reported_and_read(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl"
    written = _write_sample(path, sensors)
    _drop_end(path)
    rec = read_recording(path)
    assert rec.truncated
    assert len(rec.body_records) == len(written["bodies"])
    assert list(iter_records(path))[-1] == RecordingEnd(None, truncated=True)
    with pytest.raises(RecordingError, match="truncated"):
        read_recording(path, strict=True)


def test_half_written_last_line_is_truncation(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl"
    written = _write_sample(path, sensors)
    _drop_end(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 200])  # cut inside the last record
    rec = read_recording(path)
    assert rec.truncated
    # the last record (truth_extrinsics) is lost, everything before it is intact
    assert len(rec.truth_extrinsics) == 1 and len(rec.body_records) == len(written["bodies"])


def test_truncated_gzip_yields_a_prefix(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl.gz"
    written = _write_sample(path, sensors)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    rec = read_recording(path)
    assert rec.truncated
    assert 0 < len(rec.body_records) < len(written["bodies"])
    for got, (frame, _) in zip(rec.body_records, written["bodies"], strict=False):
        _assert_frames_equal(got.frame, frame)
    with pytest.raises(RecordingError, match="truncated"):
        read_recording(path, strict=True)


def test_error_in_with_block_leaves_truncated_tmp(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl.gz"
    rng = np.random.default_rng(1)
    with pytest.raises(RuntimeError, match="boom"), RecordingWriter(path, sensors) as w:
        w.write_bodies(BodyFrame("k0", 0, 0, (_body(rng, 5),)))
        raise RuntimeError("boom")
    assert not path.exists()
    rec = read_recording(w.tmp_path)  # compression is sniffed, the .tmp suffix does not matter
    assert rec.truncated and len(rec.body_records) == 1


def test_flushed_tmp_is_readable_while_writing(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl.gz"
    rng = np.random.default_rng(2)
    w = RecordingWriter(path, sensors, sync_interval_s=None)
    try:
        for i in range(5):
            w.write_bodies(BodyFrame("k1", i, i * 33_333_333, (_body(rng, 9),)))
        w.flush()
        rec = read_recording(w.tmp_path)  # what a crash right now would leave behind
        assert rec.truncated and [r.frame.seq for r in rec.body_records] == list(range(5))
        assert not path.exists()
    finally:
        w.close()
    assert not read_recording(path).truncated


def test_existing_tmp_is_not_overwritten(tmp_path: Path, sensors) -> None:
    path = tmp_path / "rec.jsonl"
    (tmp_path / "rec.jsonl.tmp").write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="rec.jsonl.tmp"):
        RecordingWriter(path, sensors)
    assert (tmp_path / "rec.jsonl.tmp").read_bytes() == b"precious"


def test_writer_refuses_bad_input(tmp_path: Path, sensors) -> None:
    rng = np.random.default_rng(3)
    w = RecordingWriter(tmp_path / "rec.jsonl", sensors)
    with pytest.raises(ValueError, match="'k9' is not in the rig"):
        w.write_bodies(BodyFrame("k9", 0, 0))
    good = _body(rng, 1)
    bad_p = Body(
        1, np.where(np.eye(25, 3) > 0, np.nan, good.positions), good.states, good.orientations
    )
    with pytest.raises(ValueError, match=r"bodies\[0\]\.positions: contains non-finite"):
        w.write_bodies(BodyFrame("k0", 0, 0, (bad_p,)))
    bad_s = Body(1, good.positions, np.full(25, 3), good.orientations)
    with pytest.raises(ValueError, match="states"):
        w.write_bodies(BodyFrame("k0", 0, 0, (bad_s,)))
    with pytest.raises(ValueError, match="unsigned 64-bit"):
        w.write_bodies(
            BodyFrame("k0", 0, 0, (Body(-1, good.positions, good.states, good.orientations),))
        )
    with pytest.raises(ValueError, match="not in the rig"):
        w.write_truth_extrinsics({"k9": _truth_extrinsics()["k0"]})
    w.close()
    assert w.counts == {"bodies": 0, "truth": 0, "truth_extrinsics": 0}
    with pytest.raises(ValueError, match="closed"):
        w.write_bodies(BodyFrame("k0", 0, 0))
    with pytest.raises(ValueError, match="duplicate"):
        RecordingWriter(tmp_path / "dup.jsonl", [sensors[0], sensors[0]])
    with pytest.raises(ValueError, match="JSON-serialisable"):
        RecordingWriter(tmp_path / "meta.jsonl", sensors, meta={"x": object()})
    assert not (tmp_path / "meta.jsonl.tmp").exists()


# ---- validation on read: every malformed line names the file, its line and the field ----------

# The base file written by _base_file, line by line:
#   1 header (sensors k0, k1)   2 bodies k0 (one body)   3 bodies k1 (no body)
#   4 truth (one person)        5 truth_extrinsics (k0)   6 end


def _base_file(path: Path, sensors) -> list[dict]:
    rng = np.random.default_rng(4)
    with RecordingWriter(path, sensors) as w:
        w.write_bodies(BodyFrame("k0", 0, 100, (_body(rng, 11),)), t_arrival_ns=150)
        w.write_bodies(BodyFrame("k1", 0, 120))
        w.write_truth(TruthFrame(90, [1], rng.normal(size=(1, 25, 3))))
        w.write_truth_extrinsics({"k0": _truth_extrinsics()["k0"]})
    return [orjson.loads(line) for line in path.read_bytes().splitlines()]


def _set(d: dict, dotted: str, value) -> None:
    keys = [int(k) if k.isdigit() else k for k in dotted.split(".")]
    for k in keys[:-1]:
        d = d[k]
    if value is _DELETE:
        del d[keys[-1]]
    else:
        d[keys[-1]] = value


_DELETE = object()

MALFORMED = [
    # (line, dotted key to change, new value, expected field, message fragment)
    (1, "version", 2, "version", "unsupported version 2"),
    (1, "format", "something-else", "format", "expected 'fusionkit-recording'"),
    (1, "type", "bodies", "type", "missing header"),
    (1, "rig.sensors.0.intrinsics.fx", _DELETE, "rig.sensors[0].intrinsics.fx", "missing"),
    (1, "rig.sensors.1.fps", -30, "rig.sensors[1].fps", "positive"),
    (2, "type", "bodys", "type", "unknown record type 'bodys'"),
    (2, "type", "header", "type", "second header"),
    (2, "sensor", "k7", "sensor", "'k7' is not a sensor"),
    (2, "seq", "0", "seq", "expected an integer"),
    (2, "t_capture_ns", 1.5, "t_capture_ns", "expected an integer"),
    (2, "t_capture_ns", _DELETE, "t_capture_ns", "missing"),
    (2, "t_arrival_ns", True, "t_arrival_ns", "expected an integer"),
    (2, "bodies.0.id", -4, "bodies[0].id", "must be in 0..18446744073709551615, got -4"),
    (2, "seq", -1, "seq", "must be >= 0, got -1"),
    (2, "bodies.0.id", 2**64, "bodies[0].id", "expected an integer"),  # read as a float
    (2, "bodies.0.p", [[0.0, 1.0]] * 25, "bodies[0].p", "expected shape (25, 3), got (25, 2)"),
    (2, "bodies.0.p", [[0.0, 1.0, 2.0]] * 24, "bodies[0].p", "expected shape (25, 3), got (24, 3)"),
    (2, "bodies.0.p.3", [0.0, None, 1.0], "bodies[0].p", "numbers only"),
    (2, "bodies.0.p.3", [0.0, "1", 1.0], "bodies[0].p", "numbers only"),
    (2, "bodies.0.p.3", [0.0, 1.0], "bodies[0].p", "ragged"),
    (2, "bodies.0.q", [[1.0, 0.0, 0.0]] * 25, "bodies[0].q", "expected shape (25, 4)"),
    (2, "bodies.0.s.7", 3, "bodies[0].s[7]", "0..2"),
    (2, "bodies.0.s.7", -1, "bodies[0].s[7]", "0..2"),
    (2, "bodies.0.s.7", 2.0, "bodies[0].s[7]", "0..2"),
    (2, "bodies.0.s", [2] * 24, "bodies[0].s", "expected 25 tracking states, got 24"),
    (2, "bodies.0", [1, 2], "bodies[0]", "expected an object"),
    (3, "bodies", {}, "bodies", "expected an array"),
    (4, "p", [], "p", "expected shape (1, 25, 3)"),
    (4, "ids", [1, 2], "p", "expected shape (2, 25, 3)"),
    (4, "ids.0", "alice", "ids[0]", "expected an integer"),
    (
        5,
        "sensors.k0.cam2world.rotation",
        [[1, 0, 0], [0, 1, 0], [0, 0, 2]],
        "sensors.k0.cam2world",
        "rotation",
    ),
    (5, "sensors.k0.drift_ppm", "fast", "sensors.k0.drift_ppm", "expected a number"),
    (5, "sensors.k0.epoch_ns", 1e18, "sensors.k0.epoch_ns", "expected an integer"),
    (5, "sensors.k0.cam2world", _DELETE, "sensors.k0.cam2world", "missing"),
    (6, "counts.bodies", 3, "counts.bodies", "end record says 3, the file holds 2"),
]


@pytest.mark.parametrize(("line", "key", "value", "field", "fragment"), MALFORMED)
def test_malformed_line_names_file_line_and_field(
    tmp_path: Path, sensors, line: int, key: str, value, field: str, fragment: str
) -> None:
    path = tmp_path / "bad.jsonl"
    records = _base_file(path, sensors)
    assert list(iter_records(path))  # the untouched file is valid
    _set(records[line - 1], key, value)
    # stdlib json: it also writes integers beyond 64 bits, which orjson refuses
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    with pytest.raises(RecordingError) as info:
        list(iter_records(path))
    err = info.value
    assert (err.line, err.field) == (line, field)
    assert str(err).startswith(f"{path}:{line}: {field}: ")
    assert fragment in str(err)


@pytest.mark.parametrize(
    ("line", "text", "fragment"),
    [
        (3, b'{"type": "bodies", "sensor": "k1",', "not valid JSON"),
        (3, b"", "not valid JSON"),
        (
            2,
            b'{"type":"bodies","sensor":"k0","seq":0,"t_capture_ns":1,"bodies":[{"id":1,'
            b'"p":[[1e999,0,0]]}]}',
            "infinity",
        ),
        (3, b"[1, 2, 3]", "expected a JSON object"),
    ],
)
def test_malformed_json_names_its_line(tmp_path: Path, sensors, line: int, text: bytes, fragment):
    path = tmp_path / "bad.jsonl"
    _base_file(path, sensors)
    lines = path.read_bytes().splitlines()
    lines[line - 1] = text
    path.write_bytes(b"\n".join(lines) + b"\n")
    with pytest.raises(RecordingError, match=fragment) as info:
        read_recording(path)
    assert info.value.line == line and f"{path}:{line}:" in str(info.value)


def test_content_after_end_and_empty_file(tmp_path: Path, sensors) -> None:
    path = tmp_path / "bad.jsonl"
    records = _base_file(path, sensors)
    path.write_bytes(path.read_bytes() + orjson.dumps(records[1]) + b"\n")
    with pytest.raises(RecordingError, match="after the end record") as info:
        read_recording(path)
    assert info.value.line == 7
    path.write_bytes(b"")
    with pytest.raises(RecordingError, match="missing header"):
        read_recording(path)


def test_corrupt_gzip_raises(tmp_path: Path, sensors) -> None:
    path = tmp_path / "bad.jsonl.gz"
    path.write_bytes(gzip.compress(b'{"type":"header"}\n')[:3] + b"\x00" * 40)
    with pytest.raises(RecordingError, match="gzip"):
        read_recording(path)


def test_sensor_info_dict_round_trip(sensors) -> None:
    for s in sensors:
        d = orjson.loads(orjson.dumps(sensor_info_to_dict(s)))
        assert sensor_info_from_dict(d) == s
    intr = sensors[0].intrinsics
    assert intrinsics_from_dict(intrinsics_to_dict(intr)) == intr
    d = sensor_info_to_dict(sensors[0])
    del d["source"], d["extra"]
    assert sensor_info_from_dict(d).source == "sim" and sensor_info_from_dict(d).extra == {}
    d["intrinsics"]["dist"] = [0.0] * 4
    with pytest.raises(ValueError, match=r"sensor\.intrinsics\.dist: expected shape \(5,\)"):
        sensor_info_from_dict(d)
