"""Capture sources on seeded data with an injected wall clock: timing, ordering, numbering."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from fusionkit.capture import (
    CapturedFrame,
    CapturedImages,
    CapturedTruth,
    CaptureSource,
    CaptureSourceError,
    KinectV2Source,
    NtuSource,
    ReplaySource,
    SimulatedRigSource,
    kinect_v2,
    open_source,
)
from fusionkit.formats.ntu import frame_time_ns
from fusionkit.formats.recording import RecordingError, RecordingWriter
from fusionkit.frames import Body, BodyFrame, SensorInfo
from fusionkit.sim.intrinsics import KINECT2_IR_INTRINSICS
from fusionkit.sim.record import write_simulation
from fusionkit.sim.rig import RigSimulator, default_rig

START = 1_800_000_000_000_000_000  # a host wall time, ns
PERIOD_NS = 33_333_333


class FakeWall:
    """An injectable wall clock (int ns) that only moves when told."""

    def __init__(self, t: int = START):
        self.t = t

    def __call__(self) -> int:
        return self.t


def take(source: CaptureSource, n: int) -> list:
    return list(itertools.islice(source.events(), n))


def frames_of(events: list, sensor_id: str | None = None) -> list[CapturedFrame]:
    return [
        e for e in events if isinstance(e, CapturedFrame) and sensor_id in (None, e.frame.sensor_id)
    ]


def _contents(frames: list[CapturedFrame]) -> list[tuple]:
    """What each frame says, comparable with == (a Body holds arrays)."""
    return [
        (
            e.due_ns,
            e.frame.sensor_id,
            e.frame.seq,
            e.frame.t_capture_ns,
            tuple(
                (b.tracking_id, b.positions.tobytes(), b.states.tobytes(), b.orientations.tobytes())
                for b in e.frame.bodies
            ),
        )
        for e in frames
    ]


def _body(rng: np.random.Generator, tracking_id: int = 7) -> Body:
    q = rng.normal(size=(25, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Body(tracking_id, rng.normal([0, 0, 2.5], 0.3, (25, 3)), np.full(25, 2), q)


# --------------------------------------------------------------------------------------------
# Simulated rig
# --------------------------------------------------------------------------------------------


@pytest.fixture
def rig():
    return default_rig(n_sensors=3, n_people=1, seed=11)


def test_sim_events_are_in_due_order_with_gap_free_seq(rig) -> None:
    source = SimulatedRigSource(rig, start_wall_ns=START, chunk_s=0.05, wall_clock=FakeWall())
    events = take(source, 600)  # ~1 s: 3 x 30 frames + 120 truth per second
    dues = [e.due_ns for e in events]
    assert dues == sorted(dues)
    for info in source.sensors:
        seqs = [e.frame.seq for e in frames_of(events, info.sensor_id)]
        assert len(seqs) > 40
        assert seqs == list(range(len(seqs)))
    assert isinstance(source, CaptureSource)
    assert source.kind == "sim" and source.blocking is False
    assert source.events() is source.events()  # one stream per source
    source.close()
    assert list(source.events()) == []  # closing ends the (otherwise infinite) stream


def test_sim_times_are_the_simulators_shifted_to_wall(rig) -> None:
    source = SimulatedRigSource(rig, start_wall_ns=START, wall_clock=FakeWall())
    events = take(source, 400)
    # The same seed and chunking (the delays are drawn chunk by chunk): the same frames.
    reference = RigSimulator(rig)
    chunks = [reference.step(0.1) for _ in range(10)]
    shift = START - rig.epoch_ns
    for sid in ("kinect-0", "kinect-2"):
        got = frames_of(events, sid)[:20]
        arrival, capture, true = (
            np.concatenate([getattr(c.sensors[sid], name) for c in chunks])[:20]
            for name in ("t_arrival_ns", "t_capture_ns", "t_true_ns")
        )
        assert [e.due_ns for e in got] == [int(t) + shift for t in arrival]
        assert [e.frame.t_capture_ns for e in got] == [int(t) + shift for t in capture]
        # due - (true capture on the wall axis) is the simulated delivery delay: > 0, a few ms
        delay = np.array([e.due_ns for e in got]) - (true + shift)
        assert np.all(delay > 0) and 0.5e6 < delay.mean() < 10e6


def test_a_sim_opened_after_its_rigs_start_rejoins_the_scene_at_now(rig) -> None:
    """A capture process restarted 40 s into its rig's scene (``--start-at``): its first
    frames are due about now (not 40 s ago, to be made and skipped one by one), numbered as
    the rig's, with the people where the scene has them now."""
    wall = FakeWall(START + 40_000_000_000)
    source = SimulatedRigSource(rig, start_wall_ns=START, wall_clock=wall, catch_up=True)
    first = frames_of(take(source, 200), "kinect-0")
    assert wall.t - 1e9 < first[0].due_ns < wall.t + 1e9
    assert 39 * 30 < first[0].frame.seq < 41 * 30
    seqs = [e.frame.seq for e in first]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    events = take(SimulatedRigSource(rig, start_wall_ns=START, wall_clock=wall, catch_up=True), 400)
    late = [e.frame for e in events if isinstance(e, CapturedTruth)]
    reference = RigSimulator(rig)
    for _ in range(39):
        reference.step(1.0)
    ref = reference.step(2.0)  # 39..41 s: the late source begins half a second before 40
    t = late[0].t_ns - START + rig.epoch_ns
    k = int(np.searchsorted(ref.truth_t_ns, t))
    assert ref.truth_t_ns[k] == t  # the same instant of the scene
    np.testing.assert_allclose(late[0].positions, ref.truth_positions[k], atol=1e-9)
    # without catch_up (an evaluation reading the stream as fast as it can) it begins at the
    # rig's start however late it is read
    plain = frames_of(take(SimulatedRigSource(rig, start_wall_ns=START, wall_clock=wall), 50))
    assert plain[0].frame.seq == 0 and plain[0].due_ns < START + 1e9


def test_a_running_sim_that_fell_behind_now_skips_its_scene_on(rig) -> None:
    """A capture loop too slow for real time (a loaded machine) reads its live source later
    and later: once the scene is FALLEN_BEHIND_S behind now it moves on to shortly before
    now, frames numbered past the gap, instead of making every frame it could no longer
    send on time (its frames were 9.5 s late at load 4). Without catch_up: never."""
    for catch_up in (True, False):
        wall = FakeWall(START)
        source = SimulatedRigSource(rig, start_wall_ns=START, wall_clock=wall, catch_up=catch_up)
        events = iter(source.events())
        before = frames_of(list(itertools.islice(events, 100)), "kinect-0")
        wall.t += 6_000_000_000  # the loop stalled for 6 s
        after = frames_of(list(itertools.islice(events, 400)), "kinect-0")
        # frames long due (more than a second before now): only those made before the stall
        stale = [e for e in after if e.due_ns < wall.t - 1e9]
        if catch_up:
            assert 4.5 < source.skipped_s < 6.0
            assert len(stale) <= 6, len(stale)  # at most a chunk's worth (0.1 s at 30 fps)
            assert after[-1].frame.seq > before[-1].frame.seq + 4 * 30  # numbered past the gap
            # the gap is counted: every frame of the source's sensors not made for the skip
            seqs = sorted({e.frame.seq for e in frames_of(before + after, "kinect-0")})
            gaps = seqs[-1] - seqs[0] + 1 - len(seqs)
            n = len(rig.sensors)  # each sensor's gap within a frame of kinect-0's
            assert gaps > 0 and abs(source.frames_skipped - gaps * n) <= n, (gaps, n)
        else:
            assert source.skipped_s == 0 and len(stale) == len(after)
        source.close()


def test_sim_local_clock_reproduces_the_rigs_node_clock_offsets(rig) -> None:
    wall = FakeWall()
    source = SimulatedRigSource(rig, start_wall_ns=START, wall_clock=wall)
    clocks = {s.sensor_id: s.clock for s in rig.sensors}
    for sid, clock in clocks.items():
        read = source.local_clock(sid)
        wall.t = START  # = the rig's epoch, where the offset is exactly offset_ns
        assert read() - wall.t == clock.offset_ns
        wall.t = START + 100 * 10**9  # 100 s later the drift has added drift_ppm * 100 s
        expected = clock.offset_ns + clock.drift_ppm * 1e-6 * 100e9
        assert read() - wall.t == pytest.approx(expected, abs=1)
    # A frame's capture stamp minus the true capture time is that sensor's offset (+ drift).
    events = take(source, 50)
    sc = RigSimulator(rig).step(0.5).sensors["kinect-1"]
    f = frames_of(events, "kinect-1")[0]
    true_wall = int(sc.t_true_ns[0]) - rig.epoch_ns + START
    assert f.frame.t_capture_ns - true_wall == pytest.approx(clocks["kinect-1"].offset_ns, abs=1e4)
    with pytest.raises(ValueError, match=r"'nope'.*kinect-0"):
        source.local_clock("nope")


def test_sim_sensor_subset_and_truth_only_when_asked(rig) -> None:
    source = SimulatedRigSource(
        rig, start_wall_ns=START, sensor_ids=["kinect-2", "kinect-0"], publish_truth=False
    )
    events = take(source, 200)
    assert [s.sensor_id for s in source.sensors] == ["kinect-2", "kinect-0"]
    assert {e.frame.sensor_id for e in events} == {"kinect-0", "kinect-2"}
    assert all(isinstance(e, CapturedFrame) for e in events)

    with_truth = take(SimulatedRigSource(rig, start_wall_ns=START), 200)
    truth = [e for e in with_truth if isinstance(e, CapturedTruth)]
    assert truth and all(e.due_ns == e.frame.t_ns for e in truth)
    steps = np.diff([e.frame.t_ns for e in truth])
    assert np.all(np.abs(steps - 1e9 / rig.truth_hz) <= 1)  # 120 Hz, mapped to wall
    assert truth[0].frame.t_ns == START  # truth starts at the epoch = start_wall_ns
    # The same rig publishes the same frames whichever subset is selected.
    k0 = [e.frame.t_capture_ns for e in frames_of(events, "kinect-0")[:10]]
    assert k0 == [e.frame.t_capture_ns for e in frames_of(with_truth, "kinect-0")[:10]]


def test_an_images_only_sim_renders_the_same_people_at_the_same_moments(rig) -> None:
    """Two instances of one rig, one for the bodies and one for the images (``fusionkit up``):
    the images-only one runs no tracker and yields no body frame, and its images are the
    ones the full source renders, frame for frame."""
    full = take(SimulatedRigSource(rig, start_wall_ns=START, images=True), 300)
    only = take(
        SimulatedRigSource(
            rig, start_wall_ns=START, images=True, bodies=False, publish_truth=False
        ),
        60,
    )
    assert all(isinstance(e, CapturedImages) for e in only)
    full_images = [e for e in full if isinstance(e, CapturedImages)][: len(only)]
    assert len(full_images) == len(only)
    for a, b in zip(full_images, only, strict=True):
        assert (a.sensor_id, a.seq, a.t_capture_ns, a.due_ns) == (
            b.sensor_id,
            b.seq,
            b.t_capture_ns,
            b.due_ns,
        )
    for k in (0, len(only) - 1):  # rendered in the same order: the same noise too
        ir_a, depth_a = full_images[k].render()
        ir_b, depth_b = only[k].render()
        assert np.array_equal(ir_a, ir_b) and np.array_equal(depth_a, depth_b)
    with pytest.raises(ValueError, match="without bodies must yield the images"):
        SimulatedRigSource(rig, start_wall_ns=START, bodies=False)


def test_sim_refuses_unknown_sensors_naming_the_valid_ones(rig) -> None:
    with pytest.raises(ValueError, match=r"kinect-9.*kinect-0.*kinect-1.*kinect-2"):
        SimulatedRigSource(rig, start_wall_ns=START, sensor_ids=["kinect-9"])
    with pytest.raises(ValueError, match="chunk_s"):
        SimulatedRigSource(rig, start_wall_ns=START, chunk_s=0)


# --------------------------------------------------------------------------------------------
# Replay
# --------------------------------------------------------------------------------------------

T_REC = 1_767_225_600_000_000_000  # the recording's own time base


def _info(sensor_id: str, serial: str = "001530565347") -> SensorInfo:
    return SensorInfo(sensor_id, serial, KINECT2_IR_INTRINSICS[serial], 30.0, "sim")


@pytest.fixture
def small_recording(tmp_path: Path) -> Path:
    """Sensor a: 4 frames at 30 fps from T_REC; sensor b: 3 frames, its clock 20 ms ahead and
    captured 10 ms after a. Arrival (mesh clock) = true capture + 2 ms."""
    path = tmp_path / "small.jsonl"
    rng = np.random.default_rng(3)
    with RecordingWriter(path, [_info("a"), _info("b", "002061565347")]) as w:
        for k in range(4):
            t_true = T_REC + k * PERIOD_NS
            w.write_bodies(BodyFrame("a", 10 + k, t_true, (_body(rng),)), t_true + 2_000_000)
            if k < 3:
                t_b = t_true + 10_000_000
                w.write_bodies(BodyFrame("b", 5 + k, t_b + 20_000_000, ()), t_b + 2_000_000)
    return path


def test_replay_keeps_relative_timing_from_start(small_recording: Path) -> None:
    source = ReplaySource(small_recording, start_wall_ns=START)
    events = list(source.events())
    assert isinstance(source, CaptureSource) and not source.blocking
    assert source.by_arrival and len(events) == 7
    assert events[0].frame.sensor_id == "a"
    assert events[0].due_ns == events[0].frame.t_capture_ns == START
    a, b = frames_of(events, "a"), frames_of(events, "b")
    assert [e.due_ns - START for e in a] == [k * PERIOD_NS for k in range(4)]
    assert [e.due_ns - START for e in b] == [10_000_000 + k * PERIOD_NS for k in range(3)]
    # capture stamps keep the recorded clocks' disagreement: b is 20 ms ahead of a
    assert [e.frame.t_capture_ns - START for e in b] == [
        30_000_000 + k * PERIOD_NS for k in range(3)
    ]
    assert [e.frame.seq for e in a] == [0, 1, 2, 3] and [e.frame.seq for e in b] == [0, 1, 2]
    np.testing.assert_array_equal(a[0].frame.bodies[0].states, np.full(25, 2))
    assert [s.source for s in source.sensors] == ["replay", "replay"]
    assert source.sensors[0].extra["recorded_source"] == "sim"
    assert source.local_clock("a") is source.local_clock("b")  # the host clock


def test_replay_speed_two_halves_the_timing_and_fast_has_no_due(small_recording: Path) -> None:
    normal = list(ReplaySource(small_recording, start_wall_ns=START).events())
    double = list(ReplaySource(small_recording, start_wall_ns=START, speed=2).events())
    assert [e.due_ns - START for e in double] == [round((e.due_ns - START) / 2) for e in normal]
    assert [e.frame.t_capture_ns - START for e in double] == [
        round((e.frame.t_capture_ns - START) / 2) for e in normal
    ]
    fast = list(ReplaySource(small_recording, start_wall_ns=START, speed=None).events())
    assert all(e.due_ns is None for e in fast)
    assert [e.frame.t_capture_ns for e in fast] == [e.frame.t_capture_ns for e in normal]
    for bad in (0, -1.0, float("nan"), "2"):
        with pytest.raises(ValueError, match="speed"):
            ReplaySource(small_recording, start_wall_ns=START, speed=bad)


def test_replay_loop_continues_seq_and_time(small_recording: Path) -> None:
    source = ReplaySource(small_recording, start_wall_ns=START, loop=True, sensor_ids=["a"])
    events = take(source, 10)  # 2.5 passes of sensor a's 4 frames
    assert [e.frame.seq for e in events] == list(range(10))
    dues = [e.due_ns for e in events]
    assert np.all(np.diff(dues) > 0)
    # pass 2 starts one frame period after pass 1's last frame: a steady 30 fps throughout
    assert list(np.diff(dues)) == [PERIOD_NS] * 9
    assert [e.frame.t_capture_ns for e in events] == dues  # sensor a: capture == arrival - 2 ms
    assert {e.frame.sensor_id for e in events} == {"a"}


def test_replay_without_arrival_times_follows_capture_times(tmp_path: Path) -> None:
    path = tmp_path / "noarrival.jsonl.gz"
    with RecordingWriter(path, [_info("a"), _info("b", "002061565347")]) as w:
        w.write_bodies(BodyFrame("b", 0, T_REC + 50_000_000, ()))
        w.write_bodies(BodyFrame("a", 0, T_REC, ()))
        w.write_bodies(BodyFrame("a", 1, T_REC + 40_000_000, ()))
    events = list(ReplaySource(path, start_wall_ns=START).events())
    assert [(e.frame.sensor_id, e.due_ns - START) for e in events] == [
        ("a", 0),
        ("a", 40_000_000),
        ("b", 50_000_000),
    ]
    assert all(e.due_ns == e.frame.t_capture_ns for e in events)


def test_replay_of_a_simulation_yields_truth_only_when_asked(tmp_path: Path) -> None:
    spec = default_rig(n_sensors=2, n_people=1, seed=5)
    path = tmp_path / "sim.jsonl.gz"
    write_simulation(spec, 0.5, path)
    plain = list(ReplaySource(path, start_wall_ns=START).events())
    assert all(isinstance(e, CapturedFrame) for e in plain)
    events = list(ReplaySource(path, start_wall_ns=START, include_truth=True).events())
    truth = [e for e in events if isinstance(e, CapturedTruth)]
    assert len(truth) == 60  # 0.5 s at 120 Hz
    assert any(e.frame.bodies for e in plain)  # bodies in it, not only empty frames
    assert _contents(frames_of(events)) == _contents(plain)
    dues = [e.due_ns for e in events]
    assert dues == sorted(dues)
    # arrival and truth are both true time: the truth keeps its offset to the frames
    first = frames_of(events)[0]
    sc = RigSimulator(spec).step(0.5)
    arrival0 = min(int(s.t_arrival_ns[0]) for s in sc.sensors.values())
    assert truth[0].frame.t_ns - first.due_ns == spec.epoch_ns - arrival0
    one = ReplaySource(path, start_wall_ns=START, sensor_ids=["kinect-1"])
    assert {e.frame.sensor_id for e in one.events()} == {"kinect-1"}
    with pytest.raises(ValueError, match=r"'kinect-7'.*kinect-0.*kinect-1"):
        ReplaySource(path, start_wall_ns=START, sensor_ids=["kinect-7"])


def test_replay_of_a_bad_recording_raises_the_readers_error(small_recording: Path) -> None:
    lines = small_recording.read_text().splitlines()
    lines[2] = lines[2].replace('"seq":', '"seq":-')
    bad = small_recording.with_name("bad.jsonl")
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"bad\.jsonl:3: seq: must be >= 0"):
        ReplaySource(bad, start_wall_ns=START)


# --------------------------------------------------------------------------------------------
# NTU RGB+D
# --------------------------------------------------------------------------------------------


def _write_ntu(path: Path, bodies_per_frame: list[int], rng: np.random.Generator) -> Path:
    """A .skeleton file in the data set's layout (see tests/unit/test_ntu.py)."""
    lines = [str(len(bodies_per_frame))]
    for n in bodies_per_frame:
        lines.append(str(n))
        for b in range(n):
            lines.append(f"{72057594037931101 + b} 0 1 2 0 3 0 0.1 -0.2 2")
            lines.append("25")
            for _ in range(25):
                xyz = rng.normal([0, 0.2, 3.2], 0.5, 3)
                nums = [*xyz, 250.0, 200.0, 960.0, 540.0, 1.0, 0.0, 0.0, 0.0]
                lines.append(" ".join(f"{v:.6f}" for v in nums) + " 2")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_ntu_plays_files_back_to_back_at_30_fps(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    f1 = _write_ntu(tmp_path / "S001C001P001R001A001.skeleton", [0, 1, 2], rng)
    f2 = _write_ntu(tmp_path / "S001C001P001R001A002.skeleton", [1, 1], rng)
    source = NtuSource([f1, f2], sensor_id="C001", start_wall_ns=START)
    events = list(source.events())
    assert [e.frame.seq for e in events] == [0, 1, 2, 3, 4]
    assert [len(e.frame.bodies) for e in events] == [0, 1, 2, 1, 1]
    expected = [START, START + 33_333_333, START + 66_666_667, START + 10**8, START + 133_333_333]
    assert [e.frame.t_capture_ns for e in events] == expected
    assert [e.due_ns for e in events] == expected
    assert events[2].frame.bodies[1].tracking_id == 72057594037931102
    info = source.sensors[0]
    assert (info.sensor_id, info.source, info.fps) == ("C001", "ntu", 30.0)
    assert info.intrinsics.width == 512 and "no intrinsics" in info.extra["intrinsics"]

    looped = take(NtuSource([f1, f2], start_wall_ns=START, loop=True, speed=2.0), 12)
    assert [e.frame.seq for e in looped] == list(range(12))
    assert looped[11].due_ns == START + round(frame_time_ns(11) / 2)  # 11 / 60 s
    assert {e.frame.sensor_id for e in looped} == {"ntu-1"}
    fast = list(NtuSource([f2], start_wall_ns=START, speed=None).events())
    assert [e.due_ns for e in fast] == [None, None]


def test_ntu_refuses_missing_files_and_bad_ids(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nothere.skeleton"):
        NtuSource([tmp_path / "nothere.skeleton"], start_wall_ns=START)
    with pytest.raises(ValueError, match="no NTU"):
        NtuSource([], start_wall_ns=START)
    f = _write_ntu(tmp_path / "x.skeleton", [0], np.random.default_rng(0))
    with pytest.raises(ValueError, match="sensor_id"):
        NtuSource([f], sensor_id="bad/id", start_wall_ns=START)


# --------------------------------------------------------------------------------------------
# Kinect v2 (real hardware; here only its refusal and its conversion on stand-ins)
# --------------------------------------------------------------------------------------------


@pytest.mark.skipif(sys.platform == "win32", reason="checks the refusal off Windows")
def test_kinect_v2_refuses_here_saying_what_it_needs() -> None:
    with pytest.raises(CaptureSourceError, match=r"Windows.*pykinect2.*here: ") as err:
        KinectV2Source()
    assert sys.platform in str(err.value)


def test_kinect_v2_reports_a_failed_import(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "platform", "win32")
    monkeypatch.setitem(sys.modules, "pykinect2", None)  # import raises ImportError
    with pytest.raises(CaptureSourceError, match=r"pip install pykinect2.*here: importing"):
        KinectV2Source("kinect-2")


class _Point:
    def __init__(self, **v):
        self.__dict__.update(v)


class _FakeBody:
    """A pykinect2 KinectBody as PyKinectRuntime builds it."""

    def __init__(self, tracked: bool, tracking_id: int, rng: np.random.Generator):
        self.is_tracked = tracked
        self.tracking_id = tracking_id
        self.xyz = rng.normal(size=(25, 3))
        self.xyz[3] = np.nan  # a joint the SDK lost
        self.joints = [
            _Point(Position=_Point(x=p[0], y=p[1], z=p[2]), TrackingState=j % 3)
            for j, p in enumerate(self.xyz)
        ]
        self.joint_orientations = [
            _Point(Orientation=_Point(x=0.1, y=0.2, z=0.3, w=0.9)) for _ in range(25)
        ]


class _FakeRuntime:
    def __init__(self, frames: list):
        self.frames = list(frames)
        self.closed = False

    def has_new_body_frame(self) -> bool:
        return bool(self.frames)

    def get_last_body_frame(self):
        return _Point(bodies=self.frames.pop(0))

    def close(self) -> None:
        self.closed = True


def test_kinect_v2_converts_pykinect2_bodies(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(2)
    tracked = _FakeBody(True, 2**64 - 5, rng)
    frames = [[_FakeBody(False, 0, rng), tracked, None], [None] * 6]
    runtime = _FakeRuntime(frames)
    monkeypatch.setattr(kinect_v2, "_open_runtime", lambda: runtime)
    wall = FakeWall()
    source = KinectV2Source("kinect-3", wall_clock=wall)
    it = source.events()
    first = next(it)
    wall.t += 33_000_000
    second = next(it)
    assert source.blocking and source.kind == "kinect"
    assert (first.frame.seq, first.frame.t_capture_ns, first.due_ns) == (0, START, None)
    assert (second.frame.seq, second.frame.t_capture_ns, second.frame.bodies) == (
        1,
        START + 33_000_000,
        (),
    )
    (body,) = first.frame.bodies
    assert body.tracking_id == 2**64 - 5
    ok = np.arange(25) != 3
    np.testing.assert_allclose(body.positions[ok], tracked.xyz[ok])
    assert body.states[3] == 0 and np.all(body.positions[3] == 0)  # lost: NotTracked, no NaN
    np.testing.assert_array_equal(body.states[ok], (np.arange(25) % 3)[ok])
    np.testing.assert_allclose(body.orientations, np.tile([0.9, 0.1, 0.2, 0.3], (25, 1)))
    assert source.local_clock("kinect-3")() == wall.t
    source.close()
    source.close()
    assert runtime.closed
    assert list(it) == []  # closing ends the stream


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------


def test_factory_opens_sources_and_refuses_unknown_kinds_and_options(
    small_recording: Path,
) -> None:
    with pytest.raises(ValueError, match=r"'webcam'.*'sim', 'replay', 'ntu', 'kinect'"):
        open_source("webcam")
    with pytest.raises(ValueError, match=r"\['speed'\].*valid options: \['spec', 'n_sensors'"):
        open_source("sim", speed=2)
    with pytest.raises(ValueError, match=r"missing option\(s\) \['path'\]"):
        open_source("replay")
    sim = open_source("sim", n_sensors=2, seed=3, start_wall_ns=START, publish_truth=False)
    assert isinstance(sim, SimulatedRigSource)
    assert [s.sensor_id for s in sim.sensors] == ["kinect-0", "kinect-1"]
    fast = open_source("replay", path=small_recording, speed="fast", start_wall_ns=START)
    assert isinstance(fast, ReplaySource)
    assert all(e.due_ns is None for e in fast.events())
    wall = FakeWall(START + 5)
    replay = open_source("replay", path=small_recording, wall_clock=wall)
    assert next(replay.events()).due_ns == START + 5  # start_wall_ns defaults to "now"
    if sys.platform != "win32":
        with pytest.raises(CaptureSourceError, match="pykinect2"):
            open_source("kinect", sensor_id="kinect-1")
