"""The error study: the paper's "Apparatus" re-run on the simulated rig.

The paper captured 20 minutes of 5 participants doing 7 motion types in front of several Kinect v2
sensors with an OptiTrack ground truth, and labelled every Kinect joint with its euclidean
distance to the reference skeleton. Here each participant is one of the 5 simulated builds
(:data:`~fusionkit.sim.body.DEFAULT_BUILDS`), each session one motion type
(:data:`~fusionkit.sim.motion.MOTION_TYPES`) on one fixed sensor layout, and the reference is the
simulator's truth:

* every sensor's body frames go, in order, through its own :class:`HeuristicsTracker` (the
  heuristics need the history of every frame: jitter, running bone lengths);
* each joint row of a tracked body is labelled with its **true error in cm**:
  ``|reported - world2cam(truth)|`` in the sensor's camera space, the truth being
  ``SensorChunk.truth_world`` (body p of the tracker output is person p);
* only tracked bodies produce rows, because the SDK reports nothing else;
* every ``frame_stride``-th frame (by the sensor's frame number) is kept for fitting, so that
  consecutive, strongly correlated frames do not dominate the time budget.

Everything is deterministic from ``StudyConfig.seed``: the layout comes from it and every
(participant, motion) session gets its own spawned seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from fusionkit.frames import BodyFrame
from fusionkit.heuristics import FEATURES
from fusionkit.sim.body import DEFAULT_BUILDS, BodyBuild
from fusionkit.sim.motion import MOTION_TYPES
from fusionkit.sim.rig import PersonSpec, RigSimulator, RigSpec, SensorSpec, default_rig
from fusionkit.skeleton import JOINT_COUNT

__all__ = ["StudyConfig", "StudyData", "build_study", "study_layout", "true_joint_error_cm"]

N_FEATURES = len(FEATURES)  # the joint id is column 0, the state column 1


@dataclass(frozen=True)
class StudyConfig:
    """What to simulate for the error study.

    participants: one build per participant; motions: motion types (each participant does each);
    n_sensors / radius_m: the sensor layout (:func:`~fusionkit.sim.rig.default_rig`);
    seconds_per_motion: simulated seconds per participant and motion (default 5 x 7 x 36 s =
    21 min, the paper's "20 minutes"); frame_stride: keep every n-th frame of a sensor for fitting
    (5: 6 rows per joint and second; the simulated tracker's errors are correlated over ~0.5 s:
    measured on one fold, fitting on 3/5 of the rows of stride 3 gave the same boosting offset,
    6.40 vs 6.41 cm, in half the time);
    chunk_s: simulation chunk length (s; memory only, the output does not depend on it).
    """

    participants: tuple[BodyBuild, ...] = DEFAULT_BUILDS
    motions: tuple[str, ...] = MOTION_TYPES
    n_sensors: int = 4
    radius_m: float = 3.0
    seconds_per_motion: float = 36.0
    frame_stride: int = 5
    seed: int = 0
    chunk_s: float = 6.0

    def __post_init__(self) -> None:
        if len(self.participants) < 2:
            raise ValueError(
                f"study.participants: need at least 2 for leave-one-participant-out, "
                f"got {len(self.participants)}"
            )
        names = [b.name for b in self.participants]
        if len(set(names)) != len(names):
            raise ValueError(f"study.participants: build names must be unique, got {names}")
        bad = [m for m in self.motions if m not in MOTION_TYPES]
        if not self.motions or bad:
            raise ValueError(
                f"study.motions: need motion types from {MOTION_TYPES}, got {self.motions}"
            )
        if self.n_sensors < 1:
            raise ValueError(f"study.n_sensors: must be positive, got {self.n_sensors}")
        if not self.seconds_per_motion > 0 or not self.chunk_s > 0:
            raise ValueError(
                "study.seconds_per_motion and study.chunk_s: must be positive, got "
                f"{self.seconds_per_motion}, {self.chunk_s}"
            )
        if self.frame_stride < 1:
            raise ValueError(f"study.frame_stride: must be >= 1, got {self.frame_stride}")

    @property
    def total_seconds(self) -> float:
        """Simulated seconds over all participants and motions."""
        return len(self.participants) * len(self.motions) * self.seconds_per_motion

    def to_dict(self) -> dict:
        return {
            "participants": [b.name for b in self.participants],
            "motions": list(self.motions),
            "n_sensors": self.n_sensors,
            "radius_m": self.radius_m,
            "seconds_per_motion": self.seconds_per_motion,
            "frame_stride": self.frame_stride,
            "seed": self.seed,
        }


@dataclass(frozen=True)
class StudyData:
    """The labelled joint rows of the study.

    X: (N, 10) float32 heuristics (``fusionkit.heuristics.FEATURES`` order); y: (N,) float64 true
    joint error (cm); participant, motion, sensor: (N,) int indices into ``participants``,
    ``motions``, ``sensor_ids``; joint: (N,) int JointType id (= X[:, 0]).
    frames: sensor frames simulated; body_frames: (frame, tracked body) pairs seen (each gives
    25 rows before the stride); seconds: simulated seconds.
    """

    X: np.ndarray
    y: np.ndarray
    participant: np.ndarray
    joint: np.ndarray
    motion: np.ndarray
    sensor: np.ndarray
    participants: tuple[str, ...]
    motions: tuple[str, ...]
    sensor_ids: tuple[str, ...]
    frames: int
    body_frames: int
    seconds: float
    frame_stride: int
    meta: dict = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return len(self.y)

    @property
    def minutes(self) -> float:
        return self.seconds / 60.0

    def summary(self) -> dict:
        """JSON-ready counts of the study."""
        return {
            "participants": list(self.participants),
            "motions": list(self.motions),
            "sensors": list(self.sensor_ids),
            "minutes": self.minutes,
            "frames": self.frames,
            "body_frames": self.body_frames,
            "rows_all": self.body_frames * JOINT_COUNT,
            "frame_stride": self.frame_stride,
            "rows": self.rows,
            "rows_per_participant": {
                name: int(np.sum(self.participant == i)) for i, name in enumerate(self.participants)
            },
        }


def study_layout(cfg: StudyConfig) -> tuple[SensorSpec, ...]:
    """The fixed sensor layout of the study (the apparatus stays put between sessions)."""
    return default_rig(n_sensors=cfg.n_sensors, radius_m=cfg.radius_m, seed=cfg.seed).sensors


def true_joint_error_cm(
    sensor: SensorSpec, positions_cam: np.ndarray, truth_world: np.ndarray
) -> np.ndarray:
    """Euclidean error (cm) of reported camera-space joints (..., 25, 3) against the true world
    joints (..., 25, 3), compared in the sensor's camera frame (truth mapped with the inverse of
    the sensor's true cam2world)."""
    truth_cam = sensor.cam2world.inverse().apply(truth_world)
    return np.linalg.norm(positions_cam - truth_cam, axis=-1) * 100.0


class FeatureTracker(Protocol):
    """What :func:`build_study` needs of a heuristics tracker (as HeuristicsTracker)."""

    def features(self, frame: BodyFrame) -> np.ndarray:
        """Feature rows of a frame: (len(frame.bodies) * 25, len(FEATURES))."""
        ...


def _default_tracker() -> FeatureTracker:
    from fusionkit.heuristics import HeuristicsTracker

    return HeuristicsTracker()


def _session_seeds(cfg: StudyConfig) -> list[list[int]]:
    """One rig seed per (participant, motion), spawned from cfg.seed."""
    root = np.random.SeedSequence([cfg.seed, 0x5EED])
    return [
        [int(s.generate_state(1, np.uint64)[0]) for s in p.spawn(len(cfg.motions))]
        for p in root.spawn(len(cfg.participants))
    ]


def build_study(
    cfg: StudyConfig | None = None,
    progress: Callable[[float], None] | None = None,
    *,
    tracker_factory: Callable[[], FeatureTracker] | None = None,
) -> StudyData:
    """Simulate the study and label every kept joint row with its true error.

    progress(seconds_done): simulated seconds done over the whole study, after each chunk.
    tracker_factory: makes one heuristics tracker per sensor and session (default
    ``fusionkit.heuristics.HeuristicsTracker()``); anything with ``features(BodyFrame)``.
    """
    cfg = cfg or StudyConfig()
    factory = tracker_factory or _default_tracker
    sensors = study_layout(cfg)
    seeds = _session_seeds(cfg)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("X", "y", "p", "m", "s")}
    frames = body_frames = 0
    done = 0.0
    for pi, build in enumerate(cfg.participants):
        for mi, motion in enumerate(cfg.motions):
            spec = RigSpec(sensors, (PersonSpec(0, build, motion),), seed=seeds[pi][mi])
            sim = RigSimulator(spec)
            trackers = [factory() for _ in sensors]
            t = 0.0
            while t < cfg.seconds_per_motion - 1e-9:
                d = min(cfg.chunk_s, cfg.seconds_per_motion - t)
                chunk = sim.step(d)
                for si, (sensor, tracker) in enumerate(zip(sensors, trackers, strict=True)):
                    sc = chunk.sensors[sensor.sensor_id]
                    err = true_joint_error_cm(sensor, sc.output.positions, sc.truth_world)
                    frames += len(sc.seq)
                    for k, frame in enumerate(sc.body_frames()):
                        if not frame.bodies:
                            continue
                        body_frames += len(frame.bodies)
                        F = tracker.features(frame)  # every frame: the heuristics keep history
                        if sc.seq[k] % cfg.frame_stride:
                            continue
                        people = np.flatnonzero(sc.output.tracked[k])  # frame.bodies' order
                        if F.shape != (len(people) * JOINT_COUNT, N_FEATURES):
                            raise ValueError(
                                f"heuristics: expected features of shape "
                                f"({len(people) * JOINT_COUNT}, {N_FEATURES}), got {F.shape}"
                            )
                        n = len(F)
                        parts["X"].append(np.asarray(F, np.float32))
                        parts["y"].append(err[k, people].reshape(-1))
                        parts["p"].append(np.full(n, pi))
                        parts["m"].append(np.full(n, mi))
                        parts["s"].append(np.full(n, si))
                t += d
                done += d
                if progress:
                    progress(done)

    def cat(key: str, dtype, width: int | None = None) -> np.ndarray:
        if parts[key]:
            return np.concatenate(parts[key]).astype(dtype, copy=False)
        return np.zeros((0, width) if width else 0, dtype)

    X = cat("X", np.float32, N_FEATURES)
    return StudyData(
        X=X,
        y=cat("y", np.float64),
        participant=cat("p", np.int64),
        joint=X[:, 0].astype(np.int64),
        motion=cat("m", np.int64),
        sensor=cat("s", np.int64),
        participants=tuple(b.name for b in cfg.participants),
        motions=tuple(cfg.motions),
        sensor_ids=tuple(s.sensor_id for s in sensors),
        frames=frames,
        body_frames=body_frames,
        seconds=cfg.total_seconds,
        frame_stride=cfg.frame_stride,
        meta={"config": cfg.to_dict()},
    )
