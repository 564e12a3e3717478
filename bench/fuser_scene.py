"""The fuser benchmarks' synthetic scene: sensors on a circle, people with the simulator's natural
motion at places of their own, and every sensor's body frames in arrival order (see
``bench_fuser``'s docstring for the whole description; ``bench_latency`` plays the same scene)."""

from __future__ import annotations

import dataclasses

import benchutil
import numpy as np
from benchutil import file_digests

from fusionkit.fusion.fuser import quat_multiply
from fusionkit.fusion.settings import FuserSettings
from fusionkit.geometry import RigidTransform, look_at
from fusionkit.pipeline.schedule import TickSchedule
from fusionkit.registration.solve import DEPTH_GROUPS
from fusionkit.sim.body import DEFAULT_BUILDS, forward_kinematics
from fusionkit.sim.motion import MotionGenerator
from fusionkit.skeleton import JOINT_COUNT, ROOT

__all__ = ["DELIVERY_MS", "ERRORS_CM", "FPS", "NOISE_M", "Scene", "fusion_sources", "make_scene"]

#: Frames per second of every sensor, and the fuser's output rate in the benchmarks.
FPS = 30.0
SENSOR_RADIUS_M = 3.0
SENSOR_HEIGHT_M = 1.0
SENSOR_PITCH_DEG = 7.0
PEOPLE_RADIUS_M = 1.3
WALK_RADIUS_M = 0.25
WALK_SPEED_M_S = 0.3
SWAY_M = 0.05
MIN_APART_M = 0.6
NOISE_M = 0.015
ERRORS_CM = (2.0, 10.0)
DELIVERY_MS = (6.0, 2.0)  # capture -> add_frame (capture + rating): mean, sd (gamma)
GRID_HZ = 120
#: The Kinect v2 depth bias the synthetic frames carry (what the fuser corrects by default).
DEPTH_BIAS_M = np.asarray(FuserSettings().depth_bias_m)


@dataclasses.dataclass
class Scene:
    """A synthetic rig: sensors, people's truth, and every frame in arrival order."""

    sensors: list[str]
    sensor2main: dict[str, RigidTransform]
    truth_t: np.ndarray  # (N,) ns, the grid
    truth_main: np.ndarray  # (N, P, 25, 3) in the world (kinect-0's camera frame)
    frames: list[tuple]  # (arrival ns, sensor index, add_frame args)
    ticks: np.ndarray  # (M,) tick times, ns
    min_apart_m: float

    def truth_at(self, t_ns: int) -> np.ndarray:
        k = int(np.clip(np.searchsorted(self.truth_t, t_ns), 1, len(self.truth_t) - 1))
        t0, t1 = self.truth_t[k - 1], self.truth_t[k]
        a = float(np.clip((t_ns - t0) / (t1 - t0), 0.0, 1.0))
        return self.truth_main[k - 1] * (1 - a) + self.truth_main[k] * a


def _cam2world(i: int, n: int) -> RigidTransform:
    a = 2 * np.pi * i / n
    pos = np.array([SENSOR_RADIUS_M * np.sin(a), SENSOR_HEIGHT_M, SENSOR_RADIUS_M * np.cos(a)])
    drop = SENSOR_RADIUS_M * np.tan(np.radians(SENSOR_PITCH_DEG))
    return RigidTransform(
        look_at(pos, (0.0, SENSOR_HEIGHT_M - drop, 0.0)), pos, f"kinect-{i}", "world"
    )


def people_motion(n_people: int, seconds: float, rng: np.random.Generator) -> np.ndarray:
    """(N, P, 25, 3) world joints on the GRID_HZ grid: each person's own natural motion, moved
    to its place (a walking loop or a sway around it)."""
    n = int(np.ceil(seconds * GRID_HZ)) + 2
    t = np.arange(n) / GRID_HZ
    out = np.empty((n, n_people, JOINT_COUNT, 3))
    for p in range(n_people):
        build = DEFAULT_BUILDS[p % len(DEFAULT_BUILDS)]
        gen = MotionGenerator("natural", build, rng, fs=GRID_HZ)
        X = forward_kinematics(build, gen.take(n))
        X[:, :, [0, 2]] -= X[:, ROOT, None, :][:, :, [0, 2]]  # in place: floor position removed
        if n_people == 1:
            place = np.array([0.3, 0.2])
        else:
            a = 2 * np.pi * p / n_people + 0.3
            place = PEOPLE_RADIUS_M * np.array([np.sin(a), np.cos(a)])
        r = WALK_RADIUS_M if p % 2 == 0 else SWAY_M
        w = (WALK_SPEED_M_S / WALK_RADIUS_M) * t + rng.uniform(0, 2 * np.pi)
        path = place + r * np.stack([np.cos(w), np.sin(w)], -1)
        X[:, :, 0] += path[:, None, 0]
        X[:, :, 2] += path[:, None, 1]
        out[:, p] = X
    return out


def _min_apart(W: np.ndarray) -> float:
    P = W.shape[1]
    if P < 2:
        return float("inf")
    xz = W[:, :, ROOT][..., [0, 2]]
    d = np.linalg.norm(xz[:, :, None] - xz[:, None, :], axis=-1)
    d[:, np.arange(P), np.arange(P)] = np.inf
    return float(d.min())


def _unit_quats(rng: np.random.Generator, shape: tuple) -> np.ndarray:
    q = rng.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def make_scene(n_sensors: int, n_people: int, seconds: float, seed: int) -> Scene:
    rng = np.random.default_rng(np.random.SeedSequence([seed, n_sensors, n_people]))
    period_ns = 1e9 / FPS
    t0 = 1_000_000_000_000  # simulated mesh time of the first grid sample
    W_room = people_motion(n_people, seconds + 0.5, rng)
    apart = _min_apart(W_room)
    if apart < MIN_APART_M:
        raise AssertionError(f"people {apart:.2f} m apart, fewer than {MIN_APART_M} m")
    grid_t = t0 + np.round(np.arange(len(W_room)) * 1e9 / GRID_HZ).astype(np.int64)
    cams = [_cam2world(i, n_sensors) for i in range(n_sensors)]
    room2main = cams[0].inverse()
    sensors = [c.source for c in cams]
    sensor2main = {
        c.source: RigidTransform(
            room2main.compose(c).rotation, room2main.compose(c).translation, c.source, "kinect-0"
        )
        for c in cams
    }
    truth_main = room2main.apply(W_room)
    q_world = _unit_quats(rng, (n_people, JOINT_COUNT))  # each joint's orientation
    shift = DEPTH_BIAS_M[np.maximum(DEPTH_GROUPS[:JOINT_COUNT], 0)]
    states = np.full((n_people, JOINT_COUNT), 2, dtype=np.int8)
    frames = []
    for i, cam in enumerate(cams):
        phase = rng.uniform(0, period_ns)
        k = np.arange(int((seconds * 1e9 - phase) / period_ns))
        t_cap = t0 + np.round(phase + k * period_ns).astype(np.int64)
        gi = np.clip(np.searchsorted(grid_t, t_cap, side="right") - 1, 0, len(grid_t) - 2)
        a = ((t_cap - grid_t[gi]) / (1e9 / GRID_HZ))[:, None, None, None]
        Xw = W_room[gi] * (1 - a) + W_room[gi + 1] * a  # (K, P, 25, 3)
        Xc = (Xw - cam.translation) @ cam.rotation  # room -> camera
        Xc -= shift[None, None, :, None] * Xc / np.linalg.norm(Xc, axis=-1, keepdims=True)
        Xc += rng.normal(0, NOISE_M, Xc.shape)
        conj = np.array([1.0, -1.0, -1.0, -1.0]) * cam.quat
        Qc = quat_multiply(conj, q_world)  # (P, 25, 4), the same every frame
        base = rng.uniform(*ERRORS_CM, (n_people, JOINT_COUNT))
        E = np.clip(base + rng.uniform(-0.5, 0.5, (len(k), n_people, JOINT_COUNT)), *ERRORS_CM)
        ids = rng.integers(1, 2**62, n_people)
        order = rng.permutation(n_people)  # this sensor's order of the bodies
        mean, sd = DELIVERY_MS
        delay = np.round(rng.gamma((mean / sd) ** 2, sd**2 / mean, len(k)) * 1e6).astype(np.int64)
        for j in range(len(k)):
            args = (
                cam.source,
                int(t_cap[j]),
                ids[order],
                np.ascontiguousarray(Xc[j][order]),
                states,
                Qc[order],
                np.ascontiguousarray(E[j][order]),
            )
            frames.append((int(t_cap[j] + delay[j]), i, args))
    frames.sort(key=lambda f: f[0])
    tick_phase = rng.uniform(0, period_ns)
    # the fuser's own output schedule, anchored at a random phase to the captures
    schedule = TickSchedule(FPS, t0 + round(tick_phase))
    ticks = np.array([t.due_ns for t in schedule.ticks(t0 + round(seconds * 1e9))], np.int64)
    return Scene(sensors, sensor2main, grid_t, truth_main, frames, ticks, apart)


def fusion_sources() -> dict:
    """sha256 (12 hex digits) of each fusion core file: which version of the core ran."""
    return file_digests(sorted((benchutil.ROOT / "shared" / "fusionkit" / "fusion").glob("*.py")))
