"""The simulated rig: sensors around a capture area, people moving in it, truth and sensor output.

:class:`RigSpec` describes a rig (sensors with pose, intrinsics, clock and frame phase; people
with build and motion); :func:`default_rig` is the embedded default (4 Kinect v2 around a
4 x 4 m area). :class:`RigSimulator` runs it chunk by chunk, seamlessly, so the same code serves
offline simulation (:func:`simulate`) and live capture paced in real time.

Ground truth (true joints at 120 Hz, true extrinsics, true clock errors, which person each body
is) is kept apart from what the sensors report: services only ever see :class:`BodyFrame`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fusionkit.frames import BodyFrame, Intrinsics, SensorInfo, TruthFrame
from fusionkit.geometry import RigidTransform, look_at
from fusionkit.sim.body import DEFAULT_BUILDS, BodyBuild, forward_kinematics
from fusionkit.sim.clock import SIM_EPOCH_NS, DeliveryDelay, NodeClock
from fusionkit.sim.intrinsics import DEFAULT_SERIALS, KINECT2_IR_INTRINSICS
from fusionkit.sim.kinect import KinectTrackerSim, TrackerOutput, TrackerParams
from fusionkit.sim.mocap import MocapPlayer, load_clip
from fusionkit.sim.motion import MOTION_TYPES, CaptureArea, MotionGenerator

__all__ = [
    "SensorSpec",
    "PersonSpec",
    "RigSpec",
    "default_rig",
    "RigSimulator",
    "SensorChunk",
    "SimChunk",
    "simulate",
]

GRID_HZ = 240  # motion is generated on this grid and interpolated to capture times


@dataclass(frozen=True)
class SensorSpec:
    """A simulated Kinect v2. position: (3,) m in the world; yaw/pitch in degrees (yaw 0 looks
    along world +z, pitch < 0 looks down); phase_s: time of its first frame after the epoch."""

    sensor_id: str
    serial: str
    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float = 0.0
    clock: NodeClock = field(default_factory=NodeClock)
    phase_s: float = 0.0
    fps: float = 30.0

    @property
    def intrinsics(self) -> Intrinsics:
        return KINECT2_IR_INTRINSICS[self.serial]

    @property
    def cam2world(self) -> RigidTransform:
        yaw, pitch = np.radians(self.yaw_deg), np.radians(self.pitch_deg)
        forward = np.array(
            [np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)]
        )
        pos = np.asarray(self.position, float)
        return RigidTransform(look_at(pos, pos + forward), pos, self.sensor_id, "world")

    def info(self) -> SensorInfo:
        """What the sensor itself can tell (no pose, no clock error)."""
        return SensorInfo(self.sensor_id, self.serial, self.intrinsics, self.fps, "sim")


@dataclass(frozen=True)
class PersonSpec:
    """A person in the scene. motion: a procedural type (see motion.MOTION_TYPES) or "mocap",
    the bundled real CMU capture (the build is then the captured subject's own)."""

    person_id: int
    build: BodyBuild
    motion: str = "natural"


@dataclass(frozen=True)
class RigSpec:
    sensors: tuple[SensorSpec, ...]
    people: tuple[PersonSpec, ...]
    area: CaptureArea = field(default_factory=CaptureArea)
    delivery: DeliveryDelay = field(default_factory=DeliveryDelay)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    truth_hz: int = 120
    seed: int = 0
    epoch_ns: int = SIM_EPOCH_NS

    def __post_init__(self) -> None:
        if not self.sensors:
            raise ValueError("rig: needs at least one sensor")
        ids = [s.sensor_id for s in self.sensors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"rig: sensor ids must be unique, got {ids}")
        for p in self.people:
            if p.motion not in (*MOTION_TYPES, "mocap"):
                raise ValueError(f"rig: person {p.person_id} has unknown motion {p.motion!r}")
        if GRID_HZ % self.truth_hz:
            raise ValueError(f"rig: truth_hz must divide {GRID_HZ}, got {self.truth_hz}")


def default_rig(
    n_sensors: int = 4,
    n_people: int = 1,
    motion: str = "natural",
    seed: int = 0,
    radius_m: float = 3.0,
    builds: tuple[BodyBuild, ...] = DEFAULT_BUILDS,
    max_offset_ms: float = 50.0,
    max_drift_ppm: float = 50.0,
) -> RigSpec:
    """The embedded default: ``n_sensors`` on a circle of ``radius_m`` around a 4 x 4 m area,
    1.0 m high (±0.15), tilted 5-10 degrees down, facing the centre (±4 degrees), each with a
    random clock offset, drift and frame phase; ``n_people`` of different builds."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    sensors = []
    for i in range(n_sensors):
        a = 2 * np.pi * i / n_sensors
        pos = (
            float(radius_m * np.sin(a)),
            float(1.0 + rng.uniform(-0.15, 0.15)),
            float(radius_m * np.cos(a)),
        )
        sensors.append(
            SensorSpec(
                sensor_id=f"kinect-{i}",
                serial=DEFAULT_SERIALS[i % len(DEFAULT_SERIALS)],
                position=pos,
                yaw_deg=float(np.degrees(a + np.pi) + rng.uniform(-4, 4)),
                pitch_deg=float(-rng.uniform(5, 10)),
                clock=NodeClock(
                    int(rng.uniform(-max_offset_ms, max_offset_ms) * 1e6),
                    float(rng.uniform(-max_drift_ppm, max_drift_ppm)),
                ),
                phase_s=float(rng.uniform(0, 1 / 30)),
            )
        )
    people = tuple(PersonSpec(i, builds[i % len(builds)], motion) for i in range(n_people))
    return RigSpec(tuple(sensors), people, seed=seed)


@dataclass
class SensorChunk:
    """One sensor's frames in a chunk.

    seq: (K,) frame numbers; t_true_ns: (K,) true capture times; t_capture_ns: (K,) capture
    times on the node's clock (what the sensor stamps); t_arrival_ns: (K,) true arrival times;
    observed: the tracker's output, None when simulated without observations (see
    :class:`RigSimulator`; ``output`` then raises); truth_world: (K, P, 25, 3) true joints at
    capture (truth).
    """

    sensor_id: str
    seq: np.ndarray
    t_true_ns: np.ndarray
    t_capture_ns: np.ndarray
    t_arrival_ns: np.ndarray
    observed: TrackerOutput | None
    truth_world: np.ndarray

    @property
    def output(self) -> TrackerOutput:
        """The tracker's output (ValueError for a chunk simulated without observations)."""
        if self.observed is None:
            raise ValueError(f"{self.sensor_id}: this chunk was simulated without observations")
        return self.observed

    def body_frames(self) -> list[BodyFrame]:
        return [
            BodyFrame(
                self.sensor_id, int(self.seq[k]), int(self.t_capture_ns[k]), self.output.bodies(k)
            )
            for k in range(len(self.seq))
        ]


@dataclass
class SimChunk:
    """A span of simulated time: truth at ``truth_hz`` and every sensor's frames."""

    truth_t_ns: np.ndarray
    truth_positions: np.ndarray  # (N, P, 25, 3) world
    person_ids: np.ndarray
    sensors: dict[str, SensorChunk]

    def truth_frames(self) -> list[TruthFrame]:
        return [
            TruthFrame(int(t), self.person_ids, x)
            for t, x in zip(self.truth_t_ns, self.truth_positions, strict=True)
        ]


class RigSimulator:
    """Runs a :class:`RigSpec` chunk after chunk; the same seed gives the same output.

    observe: run each sensor's tracker (its body frames). Off, a chunk has the people, the
    sensors' frame times and the truth at those times, and no body frames: what an images-only
    source needs, without the trackers' work (the people and the frame times are the same
    either way: each tracker draws from a random stream of its own)."""

    def __init__(self, spec: RigSpec, observe: bool = True):
        self.spec = spec
        self.observe = observe
        root = np.random.SeedSequence(spec.seed)
        people_seq, sensor_seq, delay_seq = root.spawn(3)
        self._motions = [
            self._motion_source(p, np.random.default_rng(s))
            for p, s in zip(spec.people, people_seq.spawn(len(spec.people)), strict=True)
        ]
        self._trackers = [
            KinectTrackerSim(
                s.cam2world, len(spec.people), np.random.default_rng(ss), spec.tracker, s.fps
            )
            for s, ss in zip(spec.sensors, sensor_seq.spawn(len(spec.sensors)), strict=True)
        ]
        self._delay_rng = np.random.default_rng(delay_seq)
        self._grid_i = 0  # next grid sample index
        # (t_ns, joints (1, P, 25, 3)) of the previous chunk's last grid sample
        self._last: tuple[int, np.ndarray] | None = None
        self._next_frame = [0] * len(spec.sensors)

    def _motion_source(self, person: PersonSpec, rng: np.random.Generator):
        """A callable n -> (n, 25, 3) world joints on the grid, for one person."""
        if person.motion == "mocap":
            player = MocapPlayer(
                load_clip(), GRID_HZ, xz=rng.uniform(-0.3, 0.3, 2), yaw=rng.uniform(-np.pi, np.pi)
            )
            return player.joints
        sensor = self.spec.sensors[0].position
        gen = MotionGenerator(
            person.motion,
            person.build,
            rng,
            fs=GRID_HZ,
            area=self.spec.area,
            sensor_xz=np.array([sensor[0], sensor[2]]),
        )
        return lambda n: forward_kinematics(person.build, gen.take(n))

    @property
    def time_s(self) -> float:
        """Simulated seconds produced so far."""
        return self._grid_i / GRID_HZ

    @property
    def next_frames(self) -> tuple[int, ...]:
        """Each sensor's (in ``spec.sensors`` order) next frame number: a :meth:`skip` moves
        them on past the frames it does not make."""
        return tuple(int(k) for k in self._next_frame)

    def _frame_true_ns(self, i: int, k: np.ndarray) -> np.ndarray:
        s = self.spec.sensors[i]
        # The sensor's crystal runs fast by drift_ppm: its frame period is shorter in true time.
        period_ns = 1e9 / s.fps / (1 + s.clock.drift_ppm * 1e-6)
        return self.spec.epoch_ns + np.round(s.phase_s * 1e9 + k * period_ns).astype(np.int64)

    def skip(self, duration_s: float) -> None:
        """Move the scene on by ``duration_s`` seconds without observing it: the people walk
        on (about 2 ms of CPU per simulated second, a tenth of :meth:`step`'s), the sensors'
        frame numbers jump past it, no frame is made and no tracker runs (so their noise
        streams then differ from a run that stepped through). A capture process restarted
        mid-scene catches up with the others this way: the people are where theirs are."""
        spec = self.spec
        n = int(round(duration_s * GRID_HZ))
        if n <= 0:
            return
        # the motion is drawn sample by sample: every skipped sample is drawn, in pieces
        last = None
        for piece in range(0, n, GRID_HZ * 10):
            m = min(GRID_HZ * 10, n - piece)
            if spec.people:
                last = np.stack([joints(m)[-1:] for joints in self._motions], axis=1)
        self._grid_i += n
        t_end = spec.epoch_ns + round((self._grid_i - 1) * (1e9 / GRID_HZ))
        self._last = (t_end, last if last is not None else np.zeros((1, 0, 25, 3)))
        for i, sensor in enumerate(spec.sensors):
            # the first frame after t_end: k = floor((t_end - epoch - phase) / period) + 1,
            # then checked against _frame_true_ns itself (its rounding)
            period_ns = 1e9 / sensor.fps / (1 + sensor.clock.drift_ppm * 1e-6)
            k = int((t_end - spec.epoch_ns - sensor.phase_s * 1e9) // period_ns) + 1
            k = max(k - 1, self._next_frame[i])
            while self._frame_true_ns(i, np.array([k]))[0] <= t_end:
                k += 1
            self._next_frame[i] = k

    def step(self, duration_s: float) -> SimChunk:
        """Simulate the next ``duration_s`` seconds."""
        spec = self.spec
        n = max(int(round(duration_s * GRID_HZ)), 1)
        gi = self._grid_i + np.arange(n)
        t_grid = spec.epoch_ns + np.round(gi * (1e9 / GRID_HZ)).astype(np.int64)
        if spec.people:
            W = np.stack(
                [joints(n) for joints in self._motions],
                axis=1,
            )
        else:
            W = np.zeros((n, 0, 25, 3))
        if self._last is not None:  # prepend the previous sample to interpolate across the seam
            t_i, W_i = np.concatenate([[self._last[0]], t_grid]), np.concatenate([self._last[1], W])
        else:
            t_i, W_i = t_grid, W
        t_end = int(t_grid[-1])
        self._last = (t_end, W[-1:])
        self._grid_i += n
        step = GRID_HZ // spec.truth_hz
        keep = (gi % step) == 0

        sensors = {}
        for i, (s, tracker) in enumerate(zip(spec.sensors, self._trackers, strict=True)):
            # This chunk's frames: after the previous chunk's end, up to and including t_end.
            k0, k = self._next_frame[i], self._next_frame[i]
            while self._frame_true_ns(i, np.array([k]))[0] <= t_end:
                k += 1
            ks = np.arange(k0, k)
            self._next_frame[i] = k
            t_true = self._frame_true_ns(i, ks)
            truth = _interp(t_i, W_i, t_true)
            out = tracker.observe(truth) if self.observe else None
            arrival = t_true + spec.delivery.sample_ns(self._delay_rng, len(t_true))
            sensors[s.sensor_id] = SensorChunk(
                s.sensor_id, ks, t_true, s.clock.local_ns(t_true), arrival, out, truth
            )
        return SimChunk(
            t_grid[keep], W[keep], np.array([p.person_id for p in spec.people]), sensors
        )


def bracket(t_grid: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For times t (K,) in a sorted grid t_grid (N >= 2,): the index i of the sample at or
    before each t (clipped to 0..N-2) and the linear weight w of sample i + 1 (float, (K,))."""
    i = np.clip(np.searchsorted(t_grid, t, side="right") - 1, 0, len(t_grid) - 2)
    w = (t - t_grid[i]) / np.maximum(t_grid[i + 1] - t_grid[i], 1).astype(np.float64)
    return i, w


def _interp(t_grid: np.ndarray, X: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear interpolation of X (N, ...) sampled at t_grid (N,) to times t (K,)."""
    if len(t) == 0:
        return np.zeros((0, *X.shape[1:]))
    i, w = bracket(t_grid, t)
    w = w.reshape(-1, *([1] * (X.ndim - 1)))
    return X[i] * (1 - w) + X[i + 1] * w


def simulate(
    spec: RigSpec,
    duration_s: float,
    chunk_s: float = 10.0,
    progress: Callable[[float], None] | None = None,
) -> list[SimChunk]:
    """Simulate ``duration_s`` seconds in chunks; ``progress(seconds_done)`` after each."""
    if duration_s <= 0:
        raise ValueError(f"duration_s: must be positive, got {duration_s}")
    sim, chunks, done = RigSimulator(spec), [], 0.0
    while done < duration_s - 1e-9:
        d = min(chunk_s, duration_s - done)
        chunks.append(sim.step(d))
        done += d
        if progress:
            progress(done)
    return chunks
