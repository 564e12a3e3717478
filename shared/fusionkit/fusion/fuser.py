"""The fuser core: rated sensor frames in, one fused skeleton per user out, at any time.

Per output frame (:meth:`Fuser.fuse`), in the paper's order:

1. every active sensor's bodies read at the fused time (:mod:`.sync`), at ``t + sensor_lag``;
2. the depth bias corrected and the bodies moved to the world with the sensor's registration;
3. users found across sensors (:mod:`.users`); without a registration, single-user mode;
4. per user, the input filters: unmirror, drop back-facing skeletons, Kalman on the weights;
5. the data model x approach (:mod:`.fuse`), with the user's bone lengths (bone model);
6. the output filters: shoulders, bone lengths (joint model), velocity limit, Kalman.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fusionkit.fusion.filters import (
    BoneLengths,
    ConstantVelocityKalman,
    RandomWalkKalman,
    align_shoulders,
    facing,
    limit_velocity,
    mirrored_better,
)
from fusionkit.fusion.fuse import fuse_bone_model, fuse_joint_model
from fusionkit.fusion.settings import FuserSettings
from fusionkit.fusion.sync import SensorBuffer, check_frame
from fusionkit.fusion.users import Observation, Track, assign
from fusionkit.geometry import RigidTransform, matrix_to_quat
from fusionkit.registration.solve import DEPTH_GROUPS
from fusionkit.skeleton import BONES, JOINT_COUNT, MIRROR, PARENTS, ROOT, TOPOLOGICAL_ORDER
from fusionkit.skeleton import JointType as J

__all__ = ["FusedFrame", "FusedUser", "Fuser", "FuserSettings", "quat_multiply"]

_MIN_BONE_FRAMES = 30  # frames of a user before its bone lengths are trusted
_TORSO = np.array([J.SpineBase, J.SpineMid, J.SpineShoulder])


@dataclass(frozen=True)
class FusedUser:
    """One fused user. positions (25, 3) m and orientations (25, 4) wxyz in the world (main
    sensor) frame; errors_cm (25,) fused predicted error; contributors (25,) sensors per joint;
    sensors: the sensors that saw the user this frame."""

    user_id: int
    positions: np.ndarray
    orientations: np.ndarray
    errors_cm: np.ndarray
    contributors: np.ndarray
    sensors: tuple[str, ...]


@dataclass(frozen=True)
class FusedFrame:
    """The output at ``t_ns`` (the fused time). registered: False in single-user mode."""

    t_ns: int
    seq: int
    users: tuple[FusedUser, ...]
    sensors: tuple[str, ...]
    registered: bool


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) wxyz quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


@dataclass(frozen=True)
class _Placement:
    R: np.ndarray
    T: np.ndarray
    q: np.ndarray  # (4,) the rotation as a quaternion


class Fuser:
    """See the module docstring. One instance per mesh; not thread-safe."""

    def __init__(self, settings: FuserSettings | None = None):
        self.settings = settings or FuserSettings()
        self._buffers: dict[str, SensorBuffer] = {}
        self._placements: dict[str, _Placement] = {}
        self._tracks: list[Track] = []
        self._error_filters: dict[tuple[str, int], tuple[RandomWalkKalman, int]] = {}
        self._input_filters: dict[tuple[str, int], tuple[ConstantVelocityKalman, int]] = {}
        self._next_user = 1
        self._seq = 0
        self._last_t: int | None = None
        #: The observations of each user of the last frame, before the filters (evaluation).
        self.last_observations: list[tuple[int, list[Observation]]] = []

    # -- input ------------------------------------------------------------------------------

    def configure(self, settings: FuserSettings) -> None:
        """New settings from the next frame on; users, buffers and registrations stay."""
        if settings.filters.kalman_input != self.settings.filters.kalman_input:
            self._input_filters.clear()
        self.settings = settings

    def add_frame(self, sensor_id, t_ns, tracking_ids, positions, states, orientations, errors_cm):
        """One rated frame of ``sensor_id`` captured at ``t_ns`` (mesh time). Arrays: see
        :func:`~.sync.check_frame`; ValueError naming the field when they are malformed."""
        ids, P, S, Q, E = check_frame(tracking_ids, positions, states, orientations, errors_cm)
        t_ns = int(t_ns)
        f = self.settings.filters
        if f.kalman_input and len(ids):
            P = P.copy()
            for b, tid in enumerate(ids):
                key = (sensor_id, int(tid))
                kf, t_prev = self._input_filters.get(key, (ConstantVelocityKalman(q=20.0), t_ns))
                P[b] = kf.update(P[b], np.maximum(E[b], 0.5) / 100.0, (t_ns - t_prev) / 1e9)
                self._input_filters[key] = (kf, t_ns)
        if f.kalman_errors and len(ids):
            E = E.copy()
            for b, tid in enumerate(ids):
                key = (sensor_id, int(tid))
                kf, t_prev = self._error_filters.get(key, (RandomWalkKalman(), t_ns))
                E[b] = kf.update(E[b], (t_ns - t_prev) / 1e9)
                self._error_filters[key] = (kf, t_ns)
        buf = self._buffers.get(sensor_id)
        if buf is None:
            buf = self._buffers[sensor_id] = SensorBuffer(sensor_id)
        buf.add(t_ns, ids, P, S, Q, E)

    def set_registration(self, sensor_id: str, transform: RigidTransform | None) -> None:
        """The sensor's camera -> world transform, or None while it is not registered."""
        if transform is None:
            self._placements.pop(sensor_id, None)
            return
        R = np.asarray(transform.rotation, dtype=np.float64)
        self._placements[sensor_id] = _Placement(
            R, np.asarray(transform.translation, dtype=np.float64), matrix_to_quat(R)
        )

    @property
    def registered(self) -> bool:
        """Whether at least two sensors are placed in the world (else single-user mode)."""
        return len(self._placements) >= 2

    def sensors_active(self, t_ns: int) -> tuple[str, ...]:
        timeout = int(self.settings.sensor_timeout_s * 1e9)
        return tuple(
            sorted(
                s
                for s, b in self._buffers.items()
                if b.newest_ns is not None and t_ns - b.newest_ns <= timeout
            )
        )

    # -- output -----------------------------------------------------------------------------

    def fuse(self, t_ns: int) -> FusedFrame:
        """The fused frame at ``t_ns`` (the caller passes its tick time minus the delay)."""
        st = self.settings
        t_ns = int(t_ns)
        self._prune(t_ns)
        observations = self._observe(t_ns)
        registered = self.registered
        if registered:
            seen, new_groups = assign(observations, self._tracks, t_ns, st.match_threshold_m)
        else:
            seen, new_groups = self._single_user(observations)
        users = []
        self.last_observations = []
        for track, obs in seen:
            users.append(self._fuse_user(track, obs, t_ns))
        for obs in new_groups:
            track = Track(
                self._next_user, t_ns, np.full((JOINT_COUNT, 3), np.nan), np.zeros((JOINT_COUNT, 3))
            )
            self._next_user += 1
            self._tracks.append(track)
            users.append(self._fuse_user(track, obs, t_ns, new=True))
        self._seq += 1
        self._last_t = t_ns
        users.sort(key=lambda u: u.user_id)
        sensors = tuple(sorted({s for u in users for s in u.sensors}))
        return FusedFrame(t_ns, self._seq, tuple(users), sensors, registered)

    def _prune(self, t_ns: int) -> None:
        keep_ns = int(self.settings.user_timeout_s * 1e9)
        self._tracks = [t for t in self._tracks if t_ns - t.t_ns <= keep_ns]
        for d in (self._error_filters, self._input_filters):
            for k in [k for k, (_, t) in d.items() if t_ns - t > 2_000_000_000]:
                del d[k]

    def _observe(self, t_ns: int) -> list[Observation]:
        st = self.settings
        t_read = t_ns + int(st.sensor_lag_s * 1e9)
        beta = np.asarray(st.depth_bias_m)
        shift = np.where(
            DEPTH_GROUPS[:JOINT_COUNT] >= 0, beta[np.maximum(DEPTH_GROUPS[:JOINT_COUNT], 0)], 0.0
        )
        out = []
        for sensor in self.sensors_active(t_ns):
            place = self._placements.get(sensor)
            if place is None:
                continue
            sample = self._buffers[sensor].sample(t_read, int(st.max_extrapolation_s * 1e9))
            if sample is None or not len(sample.ids):
                continue
            P = sample.positions
            # depth bias: the camera sees the body's surface, in front of the joint centres
            n = np.linalg.norm(P, axis=-1, keepdims=True)
            P = P + shift[None, :, None] * P / np.maximum(n, 1e-9)
            W = P @ place.R.T + place.T
            for b, tid in enumerate(sample.ids):
                out.append(
                    Observation(
                        sensor,
                        int(tid),
                        W[b],
                        sample.errors_cm[b].astype(np.float64),
                        sample.states[b],
                        sample.orientations[b],
                        place.T,
                        place.q,
                    )
                )
        return out

    def _single_user(self, observations):
        """Unregistered: sensors with exactly one skeleton make the one user."""
        per_sensor: dict[str, list[Observation]] = {}
        for o in observations:
            per_sensor.setdefault(o.sensor_id, []).append(o)
        obs = [v[0] for v in per_sensor.values() if len(v) == 1]
        if not obs:
            return [], []
        if self._tracks:
            return [(self._tracks[0], obs)], []
        return [], [obs]

    def _fuse_user(
        self, track: Track, obs: list[Observation], t_ns: int, new: bool = False
    ) -> FusedUser:
        st = self.settings
        f = st.filters
        self.last_observations.append((track.user_id, obs))
        has_ref = (
            not new and np.all(np.isfinite(track.positions)) and t_ns - track.t_ns < 300_000_000
        )
        ref = track.predict(t_ns) if has_ref else None
        obs = [_copy(o) for o in obs]
        if f.unmirror:
            _unmirror(obs, ref)
        if f.drop_back_facing and len(obs) > 1:
            _mark_back_facing(obs, ref, f.back_facing_deg)
            front = [o for o in obs if not o.back_facing]
            if front:
                obs = front
        P = np.stack([o.positions for o in obs])
        E = np.stack([o.errors_cm for o in obs])
        valid = np.stack([o.states > 0 for o in obs]) & np.all(np.isfinite(P), axis=-1)
        kw = dict(
            power=st.weight_power,
            error_factor=st.outlier_error_factor,
            min_distance_m=st.outlier_min_distance_m,
        )
        bones: BoneLengths = track.state.setdefault("bones", BoneLengths())
        lengths = bones.lengths() if f.bone_lengths and bones.frames >= _MIN_BONE_FRAMES else None
        if st.data_model == "bone":
            X, fe, n = fuse_bone_model(
                P,
                E,
                valid,
                st.approach,
                bone_lengths_m=lengths,
                anchor=st.bone_anchor,
                bone_weight=st.bone_weight,
                **kw,
            )
        else:
            X, fe, n = fuse_joint_model(P, E, valid, st.approach, **kw)
        raw = X
        if f.shoulders:
            X = align_shoulders(X)
        if st.data_model == "joint" and lengths is not None:
            X = _hold_lengths(X, lengths)
        bones.add(raw, fe)
        dt = (t_ns - track.t_ns) / 1e9 if has_ref else 0.0
        if f.velocity_limit and has_ref:
            X = limit_velocity(X, track.positions, dt, f.max_speed_m_s)
        if f.kalman_output:
            kf: ConstantVelocityKalman = track.state.setdefault(
                "kalman", ConstantVelocityKalman(q=400.0)
            )
            if not has_ref:
                kf.reset()
            X = kf.update(X, np.nan_to_num(fe, nan=50.0) / 100.0, dt)
        if has_ref and dt > 0:
            track.velocity = 0.5 * track.velocity + 0.5 * (X - track.positions) / dt
        elif not has_ref:
            track.velocity = np.zeros_like(X)
        track.positions, track.t_ns = X, t_ns
        # continuity is by the sensors' own tracking ids, whether or not a filter dropped them
        track.members = {o.key for o in self.last_observations[-1][1]}
        best = np.argmin(np.where(valid, E, np.inf), axis=0)
        # orientation: the best-rated sensor's bone orientation, rotated into the world
        Q = quat_multiply(
            np.stack([o.sensor_rotation for o in obs])[best],
            np.stack([o.orientations for o in obs])[best, np.arange(JOINT_COUNT)],
        )
        return FusedUser(
            track.user_id,
            X,
            Q,
            fe,
            n.astype(np.int64),
            tuple(sorted({o.sensor_id for o in obs})),
        )


def _copy(o: Observation) -> Observation:
    """A copy the filters may change (its arrays are replaced, never written to)."""
    return dataclasses.replace(o)


def _swap(o: Observation) -> None:
    o.positions, o.errors_cm = o.positions[MIRROR], o.errors_cm[MIRROR]
    o.states, o.orientations = o.states[MIRROR], o.orientations[MIRROR]
    o.mirrored = True


def _unmirror(obs: list[Observation], ref: np.ndarray | None) -> None:
    """Swap back skeletons the SDK mirrored: against the user's prediction when there is one,
    else against the facing the sensors agree on (weighted by their predicted errors)."""
    if ref is not None:
        for o in obs:
            if mirrored_better(o.positions, ref):
                _swap(o)
        return
    if len(obs) < 2:
        return
    F = facing(np.stack([o.positions for o in obs]))
    w = 1.0 / np.maximum(np.array([o.errors_cm.mean() for o in obs]), 0.5) ** 2
    consensus = (F * w[:, None]).sum(0)
    for o, fo in zip(obs, F, strict=True):
        if float(fo @ consensus) < 0:
            _swap(o)


def _mark_back_facing(obs: list[Observation], ref: np.ndarray | None, limit_deg: float) -> None:
    """Mark skeletons whose sensor sees the user from behind (angle between the user's facing
    and the direction to the sensor above ``limit_deg``)."""
    X = ref if ref is not None else np.nanmean(np.stack([o.positions for o in obs]), axis=0)
    f = facing(X)
    if not np.any(f):
        return
    centre = np.nanmean(X[_TORSO], axis=0)
    cos_limit = np.cos(np.radians(limit_deg))
    for o in obs:
        d = o.sensor_position - centre
        d[1] = 0.0
        n = np.linalg.norm(d)
        o.back_facing = bool(n > 1e-6 and (f @ d) / n < cos_limit)


_BONE_PARENT = np.array([p for p, _ in BONES])
_BONE_CHILD = np.array([c for _, c in BONES])


def _hold_lengths(X: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """X (25, 3) rebuilt from the root with each bone's direction kept, its length set."""
    out = np.empty_like(X)
    out[ROOT] = X[ROOT]
    for j in TOPOLOGICAL_ORDER[1:]:
        v = X[j] - X[PARENTS[j]]
        n = np.linalg.norm(v)
        L = lengths[j]
        out[j] = out[PARENTS[j]] + (v * (L / n) if n > 1e-9 and np.isfinite(L) else v)
    return out
