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

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fusionkit.fusion.filters import (
    BoneLengths,
    ConstantVelocityKalman,
    RandomWalkKalman,
    align_shoulders,
    limit_velocity,
)
from fusionkit.fusion.fuse import fuse_bone_model, fuse_joint_model
from fusionkit.fusion.lag import LagEstimator
from fusionkit.fusion.mirroring import back_facing, impossible_mirrors, mirrored
from fusionkit.fusion.settings import FuserSettings
from fusionkit.fusion.sync import SensorBuffer, check_frame
from fusionkit.fusion.users import Observation, Track, assign, match_reference, merge_duplicates
from fusionkit.geometry import RigidTransform, matrix_to_quat
from fusionkit.registration.solve import correct_depth
from fusionkit.skeleton import (
    BONES,
    JOINT_COUNT,
    MIRROR,
    PARENTS,
    ROOT,
    TOPOLOGICAL_ORDER,
    TrackingState,
)

__all__ = ["FusedFrame", "FusedUser", "Fuser", "FuserSettings", "InputTiming", "quat_multiply"]

_MIN_BONE_FRAMES = 30  # frames of a user before its bone lengths are trusted
#: White-acceleration density (m^2/s^3) of the output Kalman filter: human limbs reach tens of
#: m/s^2, so it smooths jitter without trailing motion.
_OUTPUT_Q = 400.0
#: How long (s, frames) a user's labelling must break the SDK's mirroring rule before the
#: track is turned round: longer than a turn's unclear frames.
_TURN_ROUND_S = 0.25
_TURN_ROUND_FRAMES = 4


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
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


@dataclass
class InputTiming:
    """How late the fuser's inputs were when it read them: counters over its life (the
    difference of two copies covers the time between them).

    samples: sensor reads that had bodies. extrapolated: those past the sensor's newest frame
    (its next frame had not arrived: the pipeline was later than the delay allows).
    extrapolated_us: the time read ahead past the newest frame, summed (µs, before the cap).
    past_cap: reads further ahead than ``max_extrapolation_s`` (held at the cap).
    """

    samples: int = 0
    extrapolated: int = 0
    extrapolated_us: int = 0
    past_cap: int = 0

    def copy(self) -> InputTiming:
        return InputTiming(self.samples, self.extrapolated, self.extrapolated_us, self.past_cap)

    def since(self, before: InputTiming) -> InputTiming:
        """The counts between ``before`` (an earlier copy) and now."""
        return InputTiming(
            self.samples - before.samples,
            self.extrapolated - before.extrapolated,
            self.extrapolated_us - before.extrapolated_us,
            self.past_cap - before.past_cap,
        )

    def mean_ahead_ms(self) -> float:
        """The mean time read ahead of the newest frame per sample (ms; 0 when on time)."""
        return self.extrapolated_us / 1e3 / max(self.samples, 1)


@dataclass(frozen=True)
class _Placement:
    R: np.ndarray
    T: np.ndarray
    q: np.ndarray  # (4,) the rotation as a quaternion


class Fuser:
    """See the module docstring. One instance per mesh; not thread-safe."""

    def __init__(self, settings: FuserSettings | None = None, first_user_id: int = 1):
        """first_user_id: the id of the first user this fuser creates (a restarted fuser
        starts past the ids its earlier run handed out: they are never reused)."""
        if type(first_user_id) is not int or first_user_id < 0:
            raise ValueError(f"first_user_id: must be an int >= 0, got {first_user_id!r}")
        self.settings = settings or FuserSettings()
        self._buffers: dict[str, SensorBuffer] = {}
        self._placements: dict[str, _Placement] = {}
        self._tracks: list[Track] = []
        self._error_filters: dict[tuple[str, int], tuple[RandomWalkKalman, int]] = {}
        self._input_filters: dict[tuple[str, int], tuple[ConstantVelocityKalman, int]] = {}
        # per skeleton (sensor, tracking id): whether the SDK mirrors it, and when last seen
        self._mirror_states: dict[tuple[str, int], tuple[bool, int]] = {}
        self._next_user = first_user_id
        self._seq = 0
        self.input_timing = InputTiming()
        self.users_merged = 0  # users found to be another user seen twice, merged into it
        #: sensor -> skeletons not made new users (one sensor only, too few joints tracked)
        self.new_users_refused: dict[str, int] = {}
        #: each sensor's read-time offset from sensor_lag_s, estimated from the motion
        self.lags = LagEstimator()

    # -- input ------------------------------------------------------------------------------

    def configure(self, settings: FuserSettings) -> None:
        """New settings from the next frame on; users, buffers and registrations stay."""
        if settings.filters.kalman_input != self.settings.filters.kalman_input:
            self._input_filters.clear()
        self.settings = settings

    def add_frame(
        self,
        sensor_id: str,
        t_ns: int,
        tracking_ids: npt.ArrayLike,
        positions: npt.ArrayLike,
        states: npt.ArrayLike,
        orientations: npt.ArrayLike,
        errors_cm: npt.ArrayLike,
    ) -> None:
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
                ef, t_last = self._error_filters.get(key, (RandomWalkKalman(), t_ns))
                E[b] = ef.update(E[b], (t_ns - t_last) / 1e9)
                self._error_filters[key] = (ef, t_ns)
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

    @property
    def next_user_id(self) -> int:
        """The id the next new user will get (ids are handed out in increasing order)."""
        return self._next_user

    def adopt_ids(self, t_ns: int, reference: list[tuple[int, np.ndarray]]) -> int:
        """Take the user ids of another fuser of the same inputs (a standby follows the
        active one's frame at ``t_ns``: (user id, positions (25, 3) m) each), so that when it
        takes over its users keep the ids the consumers know. A track matched to a reference
        user takes its id; an unmatched track whose id the reference uses gets a new one;
        new users are numbered past every reference id. Returns how many ids changed."""
        taken = {uid for uid, _ in reference}
        if taken:
            self._next_user = max(self._next_user, max(taken) + 1)
        matched = match_reference(self._tracks, reference, t_ns, self.settings.match_threshold_m)
        changed = 0
        for k, track in enumerate(self._tracks):
            uid = matched.get(k)
            if uid is None and track.user_id in taken:
                uid = self._next_user  # another user of the reference has this id
                self._next_user += 1
            if uid is not None and uid != track.user_id:
                track.user_id = uid
                changed += 1
        return changed

    def skip_ticks(self, n: int) -> None:
        """Count ``n`` ticks that were not fused (a late loop skipped them): the next fused
        frame's ``seq`` jumps by ``n`` more than one, so a consumer sees the gap."""
        if n < 0:
            raise ValueError(f"skip_ticks: n must be >= 0, got {n}")
        self._seq += n

    def fuse(self, t_ns: int) -> FusedFrame:
        """The fused frame at ``t_ns`` (the caller passes its tick time minus the delay)."""
        st = self.settings
        t_ns = int(t_ns)
        self._prune(t_ns)
        observations, stack = self._observe(t_ns)
        registered = self.registered
        if registered:
            seen, new_groups = assign(observations, self._tracks, t_ns, st.match_threshold_m)
            seen, merged = merge_duplicates(seen, st.match_threshold_m)
            if merged:  # one person seen as two users: the younger ids are retired
                self._tracks = [t for t in self._tracks if all(t is not m for m in merged)]
                self.users_merged += len(merged)
        else:
            seen, new_groups = self._single_user(observations)
        groups = [(track, obs, False) for track, obs in seen]
        for obs in new_groups:
            if not self._may_start_user(obs):
                s = obs[0].sensor_id
                self.new_users_refused[s] = self.new_users_refused.get(s, 0) + 1
                continue
            track = Track(
                self._next_user, t_ns, np.full((JOINT_COUNT, 3), np.nan), np.zeros((JOINT_COUNT, 3))
            )
            self._next_user += 1
            self._tracks.append(track)
            groups.append((track, obs, True))
        users = self._fuse_users(groups, stack, t_ns) if groups else []
        self._seq += 1
        users.sort(key=lambda u: u.user_id)
        sensors = tuple(sorted({s for u in users for s in u.sensors}))
        return FusedFrame(t_ns, self._seq, tuple(users), sensors, registered)

    def _may_start_user(self, obs: list[Observation]) -> bool:
        """Whether skeletons that match no user start one: seen by two sensors or more, or
        by one with at least ``new_user_min_tracked`` joints tracked (FuserSettings)."""
        need = self.settings.new_user_min_tracked
        if need == 0 or len({o.sensor_id for o in obs}) > 1:
            return True
        return any(int((o.states == TrackingState.Tracked).sum()) >= need for o in obs)

    def _prune(self, t_ns: int) -> None:
        keep_ns = int(self.settings.user_timeout_s * 1e9)
        self._tracks = [t for t in self._tracks if t_ns - t.t_ns <= keep_ns]
        for d in (self._error_filters, self._input_filters, self._mirror_states):
            for k in [k for k, (_, t) in d.items() if t_ns - t > 2_000_000_000]:
                del d[k]

    def _observe(self, t_ns: int) -> tuple[list[Observation], _Stack]:
        """Every placed, active sensor's bodies at t_ns in the world, as Observations over one
        stack of arrays (the last row of each array is padding: NaN positions, invalid)."""
        st = self.settings
        t_lag = t_ns + int(st.sensor_lag_s * 1e9)
        estimate = st.filters.lag_estimate
        samples, places, sensors = [], [], []
        active = self.sensors_active(t_ns)
        placements = self._placements
        if not placements and active:
            # nothing registered yet (not even the main sensor): the first active sensor's
            # camera stands for the world, so a lone sensor's user is output at once
            placements = {active[0]: _IDENTITY}
        for sensor in active:
            place = placements.get(sensor)
            if place is None:
                continue
            buf = self._buffers[sensor]
            t_read = t_lag + (int(self.lags.offset_s(sensor) * 1e9) if estimate else 0)
            sample = buf.sample(t_read, int(st.max_extrapolation_s * 1e9))
            if sample is None or not len(sample.ids):
                continue
            self._time_input(t_read, buf.newest_ns, st.max_extrapolation_s)
            samples.append(sample)
            places.append(place)
            sensors.append(sensor)
        stack = _Stack.build(samples, places, st.depth_bias_m)
        out = []
        k = 0
        for sensor, place, sample in zip(sensors, places, samples, strict=True):
            for tid in sample.ids:
                out.append(
                    Observation(
                        sensor,
                        int(tid),
                        stack.positions[k],
                        stack.errors[k],
                        stack.states[k],
                        stack.orientations[k],
                        place.T,
                        place.q,
                        k,
                    )
                )
                k += 1
        return out, stack

    def _time_input(self, t_read: int, newest_ns: int | None, cap_s: float) -> None:
        """Count one sensor read at ``t_read`` against its newest frame (see InputTiming)."""
        timing = self.input_timing
        timing.samples += 1
        ahead_ns = t_read - newest_ns if newest_ns is not None else 0
        if ahead_ns > 0:
            timing.extrapolated += 1
            timing.extrapolated_us += ahead_ns // 1000
            timing.past_cap += ahead_ns > cap_s * 1e9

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

    def _feed_lags(self, groups, P, X, valid, real, has_ref, t_ns: int) -> None:
        """The residuals (S, U, 25, 3) of this frame's observations against the fused users,
        along each user's velocity, to the lag estimator (users with a track only)."""
        keep = real & has_ref[None]
        s_idx, u_idx = np.nonzero(keep)
        if not len(s_idx):
            return
        sensors = [groups[u][1][i].sensor_id for i, u in zip(s_idx, u_idx, strict=True)]
        V = np.stack([tr.velocity for tr, _, _ in groups])  # (U, 25, 3)
        R = P[s_idx, u_idx] - X[u_idx]
        self.lags.add(t_ns, sensors, R, V[u_idx], valid[s_idx, u_idx])

    @staticmethod
    def _turn_round(track: Track, doubt: bool, t_ns: int) -> bool:
        """Whether the user's track is mirrored as a whole and is turned round now: its
        labelling has broken the SDK's rule (:func:`impossible_mirrors`) in every frame for
        ``_TURN_ROUND_S`` and ``_TURN_ROUND_FRAMES``. The track's state is mirrored with it, so
        the velocity limit and the output filter do not drag the user across."""
        if not doubt:
            track.mirror_doubt = None
            return False
        since, frames = track.mirror_doubt or (t_ns, 0)
        frames += 1
        if t_ns - since < _TURN_ROUND_S * 1e9 or frames < _TURN_ROUND_FRAMES:
            track.mirror_doubt = (since, frames)
            return False
        track.mirror_doubt = None
        track.positions = track.positions[MIRROR]
        track.velocity = track.velocity[MIRROR]
        track.kalman = None
        return True

    def _fuse_users(self, groups, stack: _Stack, t_ns: int) -> list[FusedUser]:
        """Every user of this frame at once: arrays (S, U, 25, ...) over the users' up to S
        observations (padded)."""
        st = self.settings
        f = st.filters
        U = len(groups)
        S = max(len(obs) for _, obs, _ in groups)
        idx = np.full((S, U), stack.pad, dtype=np.int64)
        for u, (_, obs, _) in enumerate(groups):
            idx[: len(obs), u] = [o.index for o in obs]
        real = idx != stack.pad
        P = stack.positions[idx]  # (S, U, 25, 3)
        E = stack.errors[idx]
        states = stack.states[idx]
        Q = stack.orientations[idx]
        has_ref = np.array(
            [
                not new and t_ns - tr.t_ns < 300_000_000 and bool(np.all(np.isfinite(tr.positions)))
                for tr, _, new in groups
            ]
        )
        ref = np.stack(
            [
                tr.predict(t_ns) if h else tr.positions
                for (tr, _, _), h in zip(groups, has_ref, strict=True)
            ]
        )
        if f.unmirror:
            keys = [[o.key for o in obs] for _, obs, _ in groups]
            prior = np.full((S, U), -1, dtype=np.int8)  # -1 unknown, 0 plain, 1 mirrored
            for u, ks in enumerate(keys):
                for i, key in enumerate(ks):
                    if key in self._mirror_states:
                        prior[i, u] = self._mirror_states[key][0]
            swap = mirrored(P, E, real, ref, has_ref, prior)
            broken = impossible_mirrors(P, real, stack.sensor_positions[idx], swap)
            for u, (track, _, _) in enumerate(groups):
                if self._turn_round(track, bool(broken[0, u] > broken[1, u]), t_ns):
                    swap[:, u] = real[:, u] & ~swap[:, u]
            for u, ks in enumerate(keys):
                for i, key in enumerate(ks):
                    self._mirror_states[key] = (bool(swap[i, u]), t_ns)
            if swap.any():
                m = swap[:, :, None]
                P = np.where(m[..., None], P[:, :, MIRROR], P)
                E = np.where(m, E[:, :, MIRROR], E)
                states = np.where(m, states[:, :, MIRROR], states)
                Q = np.where(m[..., None], Q[:, :, MIRROR], Q)
        valid = real[:, :, None] & (states > 0) & np.all(np.isfinite(P), axis=-1)
        if f.drop_back_facing:
            back = back_facing(
                P, real, ref, has_ref, stack.sensor_positions[idx], f.back_facing_deg
            )
            front = real & ~back
            valid &= ~(back & front.any(0, keepdims=True))[:, :, None]
        kw = dict(
            power=st.weight_power,
            error_factor=st.outlier_error_factor,
            min_distance_m=st.outlier_min_distance_m,
        )
        bones = [tr.bone_lengths for tr, _, _ in groups]
        lengths = None
        if f.bone_lengths:
            lengths = np.stack(
                [b.lengths() if b.frames >= _MIN_BONE_FRAMES else _NO_LENGTHS for b in bones]
            )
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
        if f.lag_estimate and has_ref.any():
            self._feed_lags(groups, P, X, valid, real, has_ref, t_ns)
        L, w = BoneLengths.samples(X, fe)
        for u in range(U):
            bones[u].add_sample(L[u], w[u])
        if f.shoulders:
            X = align_shoulders(X)
        if st.data_model == "joint" and lengths is not None:
            X = np.stack([_hold_lengths(X[u], lengths[u]) for u in range(U)])
        dt = np.array(
            [
                (t_ns - tr.t_ns) / 1e9 if h else 0.0
                for (tr, _, _), h in zip(groups, has_ref, strict=True)
            ]
        )
        prev = np.stack([tr.positions for tr, _, _ in groups])
        if f.velocity_limit and has_ref.any():
            limited = limit_velocity(X, prev, dt[:, None, None], f.max_speed_m_s)
            X = np.where(has_ref[:, None, None], limited, X)
        # orientation: the best-rated sensor's bone orientation, rotated into the world
        best = np.argmin(np.where(valid, E, np.inf), axis=0)  # (U, 25)
        cols = np.arange(U)[:, None]
        orient = quat_multiply(
            stack.sensor_rotations[idx[best, cols]], Q[best, cols, np.arange(JOINT_COUNT)]
        )
        if f.kalman_output:
            kfs = []
            for (track, _, _), h in zip(groups, has_ref, strict=True):
                if track.kalman is None or not h:
                    track.kalman = ConstantVelocityKalman(q=_OUTPUT_Q)
                kfs.append(track.kalman)
            X = ConstantVelocityKalman.update_many(
                kfs, X, np.where(np.isnan(fe), 50.0, fe) / 100.0, dt
            )
        users = []
        for u, (track, obs, _) in enumerate(groups):
            Xu = X[u]
            if has_ref[u] and dt[u] > 0:
                track.velocity = 0.5 * track.velocity + 0.5 * (Xu - track.positions) / dt[u]
            elif not has_ref[u]:
                track.velocity = np.zeros_like(Xu)
            track.positions, track.t_ns = Xu, t_ns
            # continuity is by the sensors' own tracking ids, whether or not a filter dropped them
            track.members = {o.key for o in obs}
            users.append(
                FusedUser(
                    track.user_id,
                    Xu,
                    orient[u],
                    fe[u],
                    n[u].astype(np.int64),
                    tuple(sorted({o.sensor_id for o in obs})),
                )
            )
        return users


_IDENTITY = _Placement(np.eye(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
_NO_LENGTHS = np.full(JOINT_COUNT, np.nan)
_NO_LENGTHS.setflags(write=False)


@dataclass(frozen=True)
class _Stack:
    """The frame's observations as arrays, one row each plus a padding row (index ``pad``):
    positions (N+1, 25, 3) world; errors (N+1, 25); states (N+1, 25); orientations
    (N+1, 25, 4) camera frame; sensor_positions (N+1, 3); sensor_rotations (N+1, 4)."""

    positions: np.ndarray
    errors: np.ndarray
    states: np.ndarray
    orientations: np.ndarray
    sensor_positions: np.ndarray
    sensor_rotations: np.ndarray

    @property
    def pad(self) -> int:
        return len(self.positions) - 1

    @classmethod
    def build(cls, samples, places, depth_bias_m) -> _Stack:
        """The samples' bodies moved to the world: the depth bias (trunk, girdle, limbs; m)
        corrected as the registration corrects it (the camera sees the body's surface, in
        front of the joint centres), then each sensor's placement applied."""
        n = [len(s.ids) for s in samples]
        pad_p = np.full((1, JOINT_COUNT, 3), np.nan)
        if samples:
            P = np.concatenate([s.positions for s in samples])
            joints = np.tile(np.arange(JOINT_COUNT), len(P))
            P = correct_depth(P.reshape(-1, 3), joints, depth_bias_m).reshape(P.shape)
            R = np.repeat(np.stack([p.R for p in places]), n, axis=0)  # (N, 3, 3)
            T = np.repeat(np.stack([p.T for p in places]), n, axis=0)  # (N, 3)
            q = np.repeat(np.stack([p.q for p in places]), n, axis=0)  # (N, 4)
            W = P @ R.transpose(0, 2, 1) + T[:, None]
        else:
            W, T, q = pad_p[:0], np.zeros((0, 3)), np.zeros((0, 4))
        return cls(
            np.concatenate([W, pad_p]),
            np.concatenate([*(s.errors_cm for s in samples), np.full((1, JOINT_COUNT), np.inf)]),
            np.concatenate([*(s.states for s in samples), np.zeros((1, JOINT_COUNT), np.int8)]),
            np.concatenate([*(s.orientations for s in samples), np.zeros((1, JOINT_COUNT, 4))]),
            np.concatenate([T, np.zeros((1, 3))]),
            np.concatenate([q, np.array([[1.0, 0, 0, 0]])]),
        )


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
