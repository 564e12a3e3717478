"""Procedural motion: the paper's motion types as pose-control scripts.

A script is a sequence of *activities* (walk to a point, turn, point with an arm, wave, rotate
the arms, bend arms or knees, squat, jump, stand idle). Each activity blends smoothly (min-jerk)
from the pose the previous one ended in; walking adds a gait (ankles, arm swing, pelvis bob)
computed from the pelvis speed. The result is :class:`~fusionkit.sim.body.PoseControls` sampled
at a fixed rate, fed to :func:`~fusionkit.sim.body.forward_kinematics`.

Motion types (paper, "Participants' Movements"): ``frontal`` (towards and away from one sensor,
facing it), ``lateral`` (sideways at a fixed distance, frontal to one sensor), ``circle``
(walking a circular path), ``pointing`` (with an extended arm), ``arm_rotation``, ``bending``
(arms and knees at a fixed position) and ``natural`` (random natural movement across the space).
People are right-handed by default: pointing, waving and rotating use the right arm four
times in five.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionkit.sim.body import BodyBuild, PoseControls

__all__ = ["MOTION_TYPES", "CaptureArea", "MotionGenerator", "MotionState", "rest_state"]

MOTION_TYPES = ("frontal", "lateral", "circle", "pointing", "arm_rotation", "bending", "natural")


@dataclass(frozen=True)
class CaptureArea:
    """The floor area people move in: a rectangle centred on the world origin (metres)."""

    half_x: float = 2.0
    half_z: float = 2.0

    def sample(self, rng: np.random.Generator, margin: float = 0.3) -> np.ndarray:
        return np.array(
            [
                rng.uniform(-self.half_x + margin, self.half_x - margin),
                rng.uniform(-self.half_z + margin, self.half_z - margin),
            ]
        )


@dataclass(frozen=True)
class MotionState:
    """The pose an activity ends in (and the next one starts from).

    xz: (2,) pelvis floor position; heading (rad); crouch: pelvis drop (m); lean (rad);
    hand_l, hand_r: (3,) hand targets relative to the shoulder in the torso frame (m).
    """

    xz: np.ndarray
    heading: float
    crouch: float
    lean: float
    hand_l: np.ndarray
    hand_r: np.ndarray


def _rest_hand(build: BodyBuild, side: float) -> np.ndarray:
    return np.array([side * 0.07, -0.96 * build.arm_reach, 0.07])


def rest_state(build: BodyBuild, xz=(0.0, 0.0), heading: float = 0.0) -> MotionState:
    return MotionState(
        np.asarray(xz, float),
        float(heading),
        0.0,
        0.0,
        _rest_hand(build, +1.0),
        _rest_hand(build, -1.0),
    )


def _minjerk(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class _Segment:
    """Control arrays of one activity, initialised to holding the start state."""

    def __init__(self, s: MotionState, n: int, fs: float):
        self.n, self.fs, self.t = n, fs, np.arange(n) / fs
        self.xz = np.tile(s.xz, (n, 1))
        self.heading = np.full(n, s.heading)
        self.crouch = np.full(n, s.crouch)
        self.lean = np.full(n, s.lean)
        self.hand_l = np.tile(s.hand_l, (n, 1))
        self.hand_r = np.tile(s.hand_r, (n, 1))
        self.jump = np.zeros(n)
        self.twist = np.zeros(n)

    def ramp(self, t0: float, t1: float) -> np.ndarray:
        """0 before t0, min-jerk to 1 at t1, 1 after: (n, 1) for broadcasting."""
        return _minjerk((self.t - t0) / max(t1 - t0, 1e-6))[:, None]

    def end_state(self) -> MotionState:
        return MotionState(
            self.xz[-1].copy(),
            float(self.heading[-1]),
            float(self.crouch[-1]),
            float(self.lean[-1]),
            self.hand_l[-1].copy(),
            self.hand_r[-1].copy(),
        )


class _Scripter:
    """Builds a script activity by activity, keeping each start at the previous end."""

    def __init__(
        self,
        build: BodyBuild,
        area: CaptureArea,
        rng: np.random.Generator,
        fs: float,
        start: MotionState,
    ):
        self.b, self.area, self.rng, self.fs = build, area, rng, fs
        self.state = start
        self.segments: list[_Segment] = []
        self.gait_phase = 0.0

    def _new(self, duration: float) -> _Segment:
        return _Segment(self.state, max(int(round(duration * self.fs)), 2), self.fs)

    def _commit(self, seg: _Segment) -> None:
        self.segments.append(seg)
        self.state = seg.end_state()

    def _arm_home(self, seg: _Segment, t0: float, t1: float) -> None:
        """Blend both hands (and crouch, lean) back to rest between t0 and t1."""
        r = seg.ramp(t0, t1)
        seg.hand_l[:] = seg.hand_l[0] + r * (_rest_hand(self.b, +1) - seg.hand_l[0])
        seg.hand_r[:] = seg.hand_r[0] + r * (_rest_hand(self.b, -1) - seg.hand_r[0])
        seg.crouch[:] = seg.crouch[0] * (1 - r[:, 0])
        seg.lean[:] = seg.lean[0] * (1 - r[:, 0])

    def _turn(self, seg: _Segment, heading_to: float, t0: float, t1: float) -> None:
        dh = float(_wrap(heading_to - seg.heading[0]))
        seg.heading[:] = seg.heading[0] + dh * seg.ramp(t0, t1)[:, 0]

    # --- activities -------------------------------------------------------------------------
    def walk_to(self, xz, speed: float | None = None, face: float | None = None) -> None:
        """Walk to floor point xz; ``face``: keep this heading (walking backwards/sideways)."""
        xz = np.asarray(xz, float)
        speed = speed or self.rng.uniform(0.6, 1.3)
        dist = float(np.linalg.norm(xz - self.state.xz))
        seg = self._new(dist / speed * 1.35 + 0.5)
        D = seg.t[-1]
        self._arm_home(seg, 0.0, min(0.8, D))
        seg.xz[:] = seg.xz[0] + seg.ramp(0.25, D) * (xz - seg.xz[0])
        if face is None and dist > 0.2:
            d = xz - self.state.xz
            face = float(np.arctan2(d[0], d[1]))
        if face is not None:
            self._turn(seg, face, 0.0, min(0.9, D))
        self._commit(seg)

    def turn_to(self, heading: float) -> None:
        seg = self._new(abs(float(_wrap(heading - self.state.heading))) / 1.8 + 0.6)
        self._turn(seg, heading, 0.0, seg.t[-1])
        self._commit(seg)

    def idle(self, duration: float) -> None:
        seg = self._new(duration)
        sway = 0.02 * np.sin(2 * np.pi * 0.3 * seg.t + self.rng.uniform(0, 6))
        seg.xz[:, 0] += sway * np.cos(seg.heading[0])
        seg.twist[:] = 0.08 * np.sin(2 * np.pi * 0.2 * seg.t)
        self._commit(seg)

    def _pick_arm(self) -> float:
        return -1.0 if self.rng.random() < 0.8 else +1.0  # -1: right arm (right-handed)

    def point(self) -> None:
        """Raise one arm, extended, towards a random direction; hold; lower it."""
        side = self._pick_arm()
        az = self.rng.uniform(-0.4, 1.3) * side  # mostly forward, towards the arm's own side
        el = self.rng.uniform(-0.35, 0.7)
        direction = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
        target = 0.99 * self.b.arm_reach * direction
        hold = self.rng.uniform(1.0, 2.5)
        seg = self._new(hold + 1.6)
        hand = seg.hand_r if side < 0 else seg.hand_l
        rest = hand[0].copy()
        up, down = seg.ramp(0.0, 0.7), seg.ramp(0.8 + hold, 1.5 + hold)
        hand[:] = rest + (up - down) * (target - rest)
        seg.twist[:] = (up - down)[:, 0] * 0.15 * side
        self._commit(seg)

    def wave(self) -> None:
        side = self._pick_arm()
        duration = self.rng.uniform(1.5, 3.0)
        seg = self._new(duration + 1.2)
        hand = seg.hand_r if side < 0 else seg.hand_l
        rest = hand[0].copy()
        env = seg.ramp(0.0, 0.5) - seg.ramp(0.6 + duration, 1.1 + duration)
        osc = np.stack(
            [
                side * (0.30 + 0.15 * np.sin(2 * np.pi * 2.0 * seg.t)),
                np.full_like(seg.t, 0.32),
                np.full_like(seg.t, 0.05),
            ],
            -1,
        )
        hand[:] = rest + env * (osc * self.b.arm_reach / 0.6 - rest)
        self._commit(seg)

    def arm_rotation(self) -> None:
        """Extended arms circling in the sagittal plane (one arm or both)."""
        sides = [self._pick_arm()] if self.rng.random() < 0.6 else [-1.0, +1.0]
        turns = self.rng.integers(2, 4)
        seg = self._new(turns * 1.3 + 1.0)
        phase = 2 * np.pi * np.clip(seg.t - 0.5, 0, turns * 1.3) / 1.3
        env = seg.ramp(0.0, 0.5) - seg.ramp(seg.t[-1] - 0.5, seg.t[-1])
        for side in sides:
            hand = seg.hand_r if side < 0 else seg.hand_l
            rest = hand[0].copy()
            circle = (
                0.97
                * self.b.arm_reach
                * np.stack([np.full_like(phase, side * 0.25), -np.cos(phase), np.sin(phase)], -1)
            )
            hand[:] = rest + env * (circle - rest)
        self._commit(seg)

    def bend_arms(self) -> None:
        reps = self.rng.integers(2, 5)
        seg = self._new(reps * 1.2 + 0.4)
        curl = 0.5 - 0.5 * np.cos(2 * np.pi * np.clip(seg.t - 0.2, 0, reps * 1.2) / 1.2)
        for side, hand in ((+1.0, seg.hand_l), (-1.0, seg.hand_r)):
            rest = hand[0].copy()
            top = np.array([side * 0.05, -0.05, 0.18])
            hand[:] = rest + curl[:, None] * (top - rest)
        self._commit(seg)

    def squat(self, depth: float | None = None) -> None:
        depth = depth or self.rng.uniform(0.12, 0.42)
        reps = self.rng.integers(1, 4)
        seg = self._new(reps * 1.8 + 0.4)
        dip = 0.5 - 0.5 * np.cos(2 * np.pi * np.clip(seg.t - 0.2, 0, reps * 1.8) / 1.8)
        seg.crouch[:] = depth * dip
        seg.lean[:] = 0.6 * depth * dip
        for side, hand in ((+1.0, seg.hand_l), (-1.0, seg.hand_r)):
            fwd = np.array([side * 0.1, -0.45 * self.b.arm_reach, 0.55 * self.b.arm_reach])
            hand[:] = hand[0] + 0.7 * dip[:, None] * (fwd - hand[0])
        self._commit(seg)

    def jump(self) -> None:
        seg = self._new(1.3)
        t = seg.t
        seg.crouch[:] = 0.18 * np.exp(-(((t - 0.35) / 0.12) ** 2)) + 0.12 * np.exp(
            -(((t - 0.95) / 0.1) ** 2)
        )
        flight = np.clip(1.0 - ((t - 0.65) / 0.2) ** 2, 0.0, None)
        seg.jump[:] = 0.16 * flight
        self._commit(seg)

    # --- gait and assembly ------------------------------------------------------------------
    def controls(self) -> PoseControls:
        """Controls of the activities added since the last call (the gait phase carries on)."""
        segs, self.segments = self.segments, []
        xz = np.concatenate([s.xz for s in segs])
        heading = np.concatenate([s.heading for s in segs])
        crouch = np.concatenate([s.crouch for s in segs])
        lean = np.concatenate([s.lean for s in segs])
        hand_l = np.concatenate([s.hand_l for s in segs])
        hand_r = np.concatenate([s.hand_r for s in segs])
        jump = np.concatenate([s.jump for s in segs])
        twist = np.concatenate([s.twist for s in segs])
        n, b, dt = len(heading), self.b, 1.0 / self.fs

        vel = np.gradient(xz, dt, axis=0)
        speed = np.linalg.norm(vel, axis=1)
        gait = np.clip(speed / 0.9, 0.0, 1.0)
        stride = 0.55 * b.leg_reach + 0.25 * speed  # one full gait cycle covers two steps
        phase = self.gait_phase + np.cumsum(speed * dt / np.maximum(stride, 0.3)) * 2 * np.pi
        self.gait_phase = float(phase[-1]) % (2 * np.pi)
        # movement direction in the pelvis frame (left, forward) for the foot excursion
        c, s = np.cos(heading), np.sin(heading)
        move = vel / np.maximum(speed, 1e-6)[:, None]
        move_fwd = move[:, 0] * s + move[:, 1] * c
        move_left = move[:, 0] * c - move[:, 1] * s
        reach = b.leg_reach
        ankles = []
        for ph in (phase, phase + np.pi):
            swing = 0.32 * stride * np.sin(ph) * gait
            lift = 0.09 * np.clip(np.cos(ph), 0, None) * gait
            a = np.stack(
                [swing * move_left, -(reach - crouch) * 0.999 + lift, swing * move_fwd + 0.02], -1
            )
            ankles.append(a)
        # Arms swing against the legs while they hang at rest.
        for side, hand, ph in ((+1.0, hand_l, phase + np.pi), (-1.0, hand_r, phase)):
            rest = _rest_hand(b, side)
            at_rest = np.exp(-np.sum((hand - rest) ** 2, axis=1) / 0.01)
            hand[:, 2] += 0.16 * np.sin(ph) * gait * at_rest
        root = np.stack(
            [
                xz[:, 0],
                b.pelvis_height - crouch + jump + 0.015 * gait * np.cos(2 * phase),
                xz[:, 1],
            ],
            -1,
        )
        return PoseControls(
            root=root,
            heading=heading,
            lean_fwd=lean + 0.04 * gait,
            lean_side=0.03 * np.sin(phase) * gait,
            twist=twist + 0.06 * np.sin(phase) * gait,
            hand_l=hand_l,
            hand_r=hand_r,
            ankle_l=ankles[0],
            ankle_r=ankles[1],
            head_pitch=0.05 * np.sin(2 * np.pi * 0.13 * np.arange(n) * dt),
        )


class MotionGenerator:
    """An endless stream of pose controls of one motion type for one person, at ``fs`` Hz.

    sensor_xz: (2,) floor position of the sensor that ``frontal`` and ``lateral`` face
    (default: 3 m in front of the origin, +z). ``take(n)`` returns the next n samples; successive
    calls continue the same motion without a seam.
    """

    def __init__(
        self,
        motion: str,
        build: BodyBuild,
        rng: np.random.Generator,
        fs: float = 240.0,
        area: CaptureArea | None = None,
        sensor_xz: np.ndarray | None = None,
        start: MotionState | None = None,
    ):
        if motion not in MOTION_TYPES:
            raise ValueError(
                f"motion: unknown type {motion!r}; choose one of {', '.join(MOTION_TYPES)}"
            )
        self.motion, self.rng, self.fs = motion, rng, fs
        self.area = area or CaptureArea()
        self.sensor_xz = np.array([0.0, 3.0]) if sensor_xz is None else np.asarray(sensor_xz, float)
        start = start or rest_state(
            build, self.area.sample(rng, margin=1.0), rng.uniform(-np.pi, np.pi)
        )
        self._sc = _Scripter(build, self.area, rng, fs, start)
        self._buffer: list[PoseControls] = []
        self._buffered = 0

    def _face_sensor(self, xz) -> float:
        d = self.sensor_xz - np.asarray(xz)
        return float(np.arctan2(d[0], d[1]))

    def _add_activity(self) -> None:
        sc, rng, area, motion = self._sc, self.rng, self.area, self.motion
        toward = self.sensor_xz / max(np.linalg.norm(self.sensor_xz), 1e-6)  # origin -> sensor
        r = rng.random()
        if motion == "natural":
            if r < 0.34:
                sc.walk_to(area.sample(rng))
            elif r < 0.47:
                sc.turn_to(rng.uniform(-np.pi, np.pi))
            elif r < 0.62:
                sc.point()
            elif r < 0.70:
                sc.wave()
            elif r < 0.77:
                sc.arm_rotation()
            elif r < 0.84:
                sc.bend_arms()
            elif r < 0.91:
                sc.squat()
            elif r < 0.95:
                sc.jump()
            else:
                sc.idle(rng.uniform(0.5, 2.0))
        elif motion == "frontal":
            xz = self.sensor_xz - toward * rng.uniform(1.0, 4.3) + rng.normal(0, 0.1, 2)
            sc.walk_to(xz, face=self._face_sensor(xz))
            sc.idle(rng.uniform(0.3, 1.0))
        elif motion == "lateral":
            side = np.array([toward[1], -toward[0]])
            xz = self.sensor_xz - toward * 2.5 + side * rng.uniform(-1.3, 1.3)
            sc.walk_to(xz, speed=rng.uniform(0.4, 0.9), face=self._face_sensor(xz))
        elif motion == "circle":
            a = float(np.arctan2(sc.state.xz[0], sc.state.xz[1])) + np.pi / 6
            sc.walk_to(1.3 * np.array([np.sin(a), np.cos(a)]), speed=0.9)
        elif motion == "pointing":
            if r < 0.2:
                sc.walk_to(area.sample(rng, margin=0.8))
            sc.point()
        elif motion == "arm_rotation":
            if r < 0.2:
                sc.turn_to(rng.uniform(-np.pi, np.pi))
            sc.arm_rotation()
        elif motion == "bending":
            if r < 0.2:
                sc.turn_to(rng.uniform(-np.pi, np.pi))
            sc.bend_arms() if r < 0.6 else sc.squat()
        chunk = sc.controls()
        self._buffer.append(chunk)
        self._buffered += len(chunk.heading)

    def take(self, n: int) -> PoseControls:
        """The next ``n`` samples of pose controls."""
        while self._buffered < n:
            self._add_activity()
        fields = PoseControls.__dataclass_fields__
        joined = {f: np.concatenate([getattr(c, f) for c in self._buffer]) for f in fields}
        out = PoseControls(**{f: v[:n] for f, v in joined.items()})
        rest = PoseControls(**{f: v[n:] for f, v in joined.items()})
        self._buffer, self._buffered = [rest], self._buffered - n
        return out
