"""A simulated Kinect v2 body tracker: what one sensor reports for the people in front of it.

Every error has a physical cause (docs/simulator.md lists each with its default):

* **distance**: noise grows away from the sweet spot near 2.5 m (less depth detail far away,
  parts out of view up close);
* **field-of-view edges**: noise grows towards the image border; joints outside the 70.6 x 60
  degree frustum are inferred and placed on its border;
* **self-occlusion**: a joint hidden behind the user's own torso is inferred and pulled towards
  its visible mirror partner (both arms merged when the user stands sideways);
* **mirroring**: past a per-episode angle (150-172 degrees by default) from facing the sensor,
  the SDK fits a frontal body to the user's back: left and right swap, and the joints stay
  *tracked*;
* **occlusion between people**: joints behind another person are inferred; a body mostly hidden
  is lost;
* **persistent tracker error**: per-joint offsets that drift over about half a second (an
  Ornstein-Uhlenbeck process), larger for distal joints and for inferred ones;
* **foreshortening**: a bone pointing along the viewing ray (an arm pointing at the sensor)
  is tracked worse than one across it;
* **jitter**: white noise per frame;
* **fast motion**: the tracker's smoothing trails a fast joint (lag) and motion blur adds noise
  in proportion to its speed;
* **bone lengths** that vary over time (a slow process per bone);
* **tracking states** that tell good from bad only loosely;
* **bodies lost** outside 0.5-4.5 m or the field of view, re-acquired after a delay with a new
  tracking id; at most 6 bodies.

All of it is vectorised over the frames of a chunk and the people in the scene; the state that
must carry over (drift processes, mirroring, acquisition) is kept between chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionkit.frames import Body
from fusionkit.geometry import RigidTransform, matrix_to_quat
from fusionkit.sim.intrinsics import HFOV_DEG, VFOV_DEG
from fusionkit.skeleton import (
    BONES,
    JOINT_COUNT,
    MIRROR,
    PARENTS,
    ROOT,
    TrackingState,
    to_absolute,
    to_relative,
)
from fusionkit.skeleton import JointType as J

__all__ = ["TrackerParams", "KinectTrackerSim", "TrackerOutput"]

T_, I_ = int(TrackingState.Tracked), int(TrackingState.Inferred)

# Body half-thickness at each joint relative to the torso's (surface bias, TrackerParams).
_SURFACE_DEPTH = np.full(JOINT_COUNT, 0.6)
for _j in (J.SpineBase, J.SpineMid, J.SpineShoulder, J.Neck, J.Head):
    _SURFACE_DEPTH[_j] = 1.0
for _j in (J.ShoulderLeft, J.ShoulderRight, J.HipLeft, J.HipRight):
    _SURFACE_DEPTH[_j] = 0.8
_SURFACE_DEPTH.setflags(write=False)

# Base persistent error per joint (m, 1 sigma per axis) at the sweet spot, facing the sensor.
_BASE_SIGMA = np.full(JOINT_COUNT, 0.012)
for _j, _s in {
    J.SpineBase: 0.011,
    J.SpineMid: 0.010,
    J.SpineShoulder: 0.010,
    J.Neck: 0.011,
    J.Head: 0.013,
    J.ShoulderLeft: 0.014,
    J.ShoulderRight: 0.014,
    J.ElbowLeft: 0.020,
    J.ElbowRight: 0.020,
    J.WristLeft: 0.026,
    J.WristRight: 0.026,
    J.HandLeft: 0.030,
    J.HandRight: 0.030,
    J.HandTipLeft: 0.036,
    J.HandTipRight: 0.036,
    J.ThumbLeft: 0.036,
    J.ThumbRight: 0.036,
    J.HipLeft: 0.024,
    J.HipRight: 0.024,
    J.KneeLeft: 0.028,
    J.KneeRight: 0.028,
    J.AnkleLeft: 0.032,
    J.AnkleRight: 0.032,
    J.FootLeft: 0.042,
    J.FootRight: 0.042,
}.items():
    _BASE_SIGMA[_j] = _s
# Halved in the error-model calibration (docs/simulator.md): with the table above as it was,
# random drift made up too much of the error for the paper's share of systematic,
# heuristic-explained error (31 % at the wrist to 80 % at the neck).
_BASE_SIGMA *= 0.5

# Joints at the end of a long limb bone, whose depth suffers when the bone is foreshortened.
_FORESHORTENS = np.isin(
    np.arange(JOINT_COUNT),
    [
        J.ElbowLeft,
        J.ElbowRight,
        J.WristLeft,
        J.WristRight,
        J.KneeLeft,
        J.KneeRight,
        J.AnkleLeft,
        J.AnkleRight,
    ],
)

# How strongly an occluded joint is drawn onto its visible partner: distal joints most.
_MERGE_WEIGHT = np.zeros(JOINT_COUNT)
for _j, _s in {
    J.ElbowLeft: 0.5,
    J.ElbowRight: 0.5,
    J.KneeLeft: 0.4,
    J.KneeRight: 0.4,
    J.AnkleLeft: 0.6,
    J.AnkleRight: 0.6,
    J.FootLeft: 0.7,
    J.FootRight: 0.7,
}.items():
    _MERGE_WEIGHT[_j] = _s
for _j in (
    J.WristLeft,
    J.WristRight,
    J.HandLeft,
    J.HandRight,
    J.HandTipLeft,
    J.HandTipRight,
    J.ThumbLeft,
    J.ThumbRight,
):
    _MERGE_WEIGHT[_j] = 1.0

_CHILDREN = np.array([c for _, c in BONES])  # bone b ends at joint _CHILDREN[b]
_TORSO = (J.SpineBase, J.SpineMid, J.SpineShoulder, J.Neck, J.Head)
_LIMBS = np.array(
    [
        j
        for j in range(JOINT_COUNT)
        if j not in _TORSO and j not in (J.ShoulderLeft, J.ShoulderRight, J.HipLeft, J.HipRight)
    ]
)


@dataclass(frozen=True)
class TrackerParams:
    """Parameters of the simulated tracker (defaults calibrated against the paper, see docs)."""

    hfov_deg: float = HFOV_DEG
    vfov_deg: float = VFOV_DEG
    min_range_m: float = 0.5
    max_range_m: float = 4.5
    sweet_spot_m: float = 2.5
    far_gain: float = 1.6  # noise factor added at max range (quadratic in distance)
    near_gain: float = 1.2  # noise factor added at 1.0 m
    fov_gain: float = 2.5  # noise factor added at the border of the field of view
    fov_power: float = 6.0
    bone_view_gain: float = 1.5  # noise factor added for a bone along the viewing ray
    drift_tau_s: float = 0.5  # correlation time of the persistent per-joint error
    jitter_m: float = 0.002  # white noise per axis and frame at the sweet spot
    jitter_distal_gain: float = 1.5  # extra jitter factor of limb joints
    inferred_sigma_m: float = 0.05  # extra persistent error of an occluded joint
    merge_mean: float = 0.6  # how far an occluded joint is pulled to its visible partner
    merge_spread: float = 0.05
    merge_tau_s: float = 2.0
    mirror_on_deg: tuple[float, float] = (160.0, 160.0)  # per-episode threshold range
    mirror_hysteresis_deg: float = 15.0
    mirror_noise_gain: float = 1.4
    #: the tracker's temporal smoothing trails fast motion by this much (s), drawn per sensor
    #: from this range: the fuser's prior (camera_model, 30 ms) is not told the value
    lag_s: tuple[float, float] = (0.02, 0.045)
    blur_sigma_s: float = 0.006  # extra noise per m/s of joint speed (motion blur), in seconds
    bone_sigma: float = 0.02  # relative bone-length variation
    #: joints pulled toward the camera (ToF sees the body's surface; m, at the torso), drawn
    #: per sensor and person from this range (builds differ): not the fuser's prior either
    surface_bias_m: tuple[float, float] = (0.016, 0.034)
    bone_tau_s: float = 1.5
    torso_occluder_radius_m: float = 0.16
    person_occluder_radius_m: float = 0.2
    occluded_still_tracked: float = 0.3  # P(an occluded joint is still reported Tracked)
    random_inferred: float = 0.02  # P(a visible joint is reported Inferred anyway)
    lost_occluded_fraction: float = 0.6
    acquire_frames: tuple[int, int] = (6, 18)
    max_bodies: int = 6

    def __post_init__(self) -> None:
        for name in (
            "hfov_deg",
            "vfov_deg",
            "min_range_m",
            "drift_tau_s",
            "merge_tau_s",
            "bone_tau_s",
            "jitter_m",
            "torso_occluder_radius_m",
            "max_bodies",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"tracker.{name}: must be positive, got {getattr(self, name)}")
        if not self.min_range_m < self.sweet_spot_m < self.max_range_m:
            raise ValueError(
                "tracker: need min_range_m < sweet_spot_m < max_range_m, got "
                f"{self.min_range_m}, {self.sweet_spot_m}, {self.max_range_m}"
            )
        for name in ("occluded_still_tracked", "random_inferred", "lost_occluded_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(
                    f"tracker.{name}: a probability in [0, 1], got {getattr(self, name)}"
                )
        for name in ("lag_s", "surface_bias_m"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"tracker.{name}: need a range 0 <= lo <= hi, got {lo}, {hi}")
        lo, hi = self.mirror_on_deg
        if not 0 <= lo <= hi <= 180:
            raise ValueError(f"tracker.mirror_on_deg: need 0 <= lo <= hi <= 180, got {lo}, {hi}")
        if not 1 <= self.acquire_frames[0] < self.acquire_frames[1]:
            raise ValueError(
                f"tracker.acquire_frames: need 1 <= lo < hi, got {self.acquire_frames}"
            )


class _OU:
    """Ornstein-Uhlenbeck processes sampled at a fixed step, state kept across chunks."""

    def __init__(self, shape: tuple[int, ...], tau_s: float, dt_s: float, rng: np.random.Generator):
        self.a = float(np.exp(-dt_s / tau_s))
        self.rng = rng
        self.state = rng.standard_normal(shape)

    def step(self, n: int) -> np.ndarray:
        """(n, *shape) unit-variance samples."""
        e = self.rng.standard_normal((n, *self.state.shape)) * np.sqrt(1.0 - self.a * self.a)
        # the AR(1) recursion y_k = a y_(k-1) + e_k, y_(-1) = state: a loop over the n steps
        # (vectorised over the processes) rather than scipy.signal.lfilter, the same sums in
        # the same order, whose import alone costs 1.3 s of a capture process's start
        y = np.empty_like(e)
        prev = self.state
        for k in range(n):
            prev = y[k] = e[k] + self.a * prev
        if n:
            self.state = y[-1].copy()
        return y


@dataclass
class TrackerOutput:
    """One chunk of tracker output for one sensor.

    positions: (K, P, 25, 3) camera space (m); states: (K, P, 25) int8; tracked: (K, P) bool;
    tracking_ids: (K, P) uint64 (0 where not tracked); orientations: (K, P, 25, 4) (w, x, y, z);
    mirrored: (K, P) bool (truth: for evaluation only).
    """

    positions: np.ndarray
    states: np.ndarray
    tracked: np.ndarray
    tracking_ids: np.ndarray
    orientations: np.ndarray = field(repr=False)
    mirrored: np.ndarray

    def bodies(self, k: int) -> tuple[Body, ...]:
        """The SDK's view of frame k: the tracked bodies."""
        return tuple(
            Body(
                int(self.tracking_ids[k, p]),
                self.positions[k, p],
                self.states[k, p],
                self.orientations[k, p],
            )
            for p in np.flatnonzero(self.tracked[k])
        )


def _torso_samples(C: np.ndarray) -> np.ndarray:
    """(..., 25, 3) -> (..., 5, 3) points along the torso axis (pelvis to neck)."""
    a, b = C[..., J.SpineBase, :], C[..., J.SpineShoulder, :]
    w = np.array([0.0, 0.25, 0.5, 0.75, 1.0])[:, None]
    return a[..., None, :] * (1 - w) + b[..., None, :] * w


def _occluded_by(points: np.ndarray, occluders: np.ndarray, radius: float) -> np.ndarray:
    """Is each point hidden from the camera (origin) by a sphere around an occluder sample?

    points: (..., N, 3), occluders: (..., S, 3) -> (..., N) bool.
    """
    d_p = np.linalg.norm(points, axis=-1)  # (..., N)
    ray = points / np.maximum(d_p, 1e-9)[..., None]
    t = np.einsum("...nk,...sk->...ns", ray, occluders)  # projection of occluders on rays
    perp = np.linalg.norm(occluders[..., None, :, :] - t[..., None] * ray[..., :, None, :], axis=-1)
    return np.any((perp < radius) & (t < d_p[..., None] - radius) & (t > 0), axis=-1)


def _bone_frames(X: np.ndarray) -> np.ndarray:
    """Orientation quaternions (..., 25, 4): y along the bone into each joint, x to the left."""
    left = X[..., J.ShoulderLeft, :] - X[..., J.ShoulderRight, :]
    y = X - X[..., np.maximum(PARENTS, 0), :]
    y[..., ROOT, :] = X[..., J.SpineMid, :] - X[..., ROOT, :]
    y /= np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), 1e-9)
    x = left[..., None, :] - np.sum(left[..., None, :] * y, -1, keepdims=True) * y
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    z = np.cross(x, y)
    R = np.stack([x, y, z], axis=-1)
    bad = ~np.isfinite(R).all(axis=(-1, -2)) | (np.abs(np.linalg.det(R) - 1) > 1e-3)
    R[bad] = np.eye(3)
    return matrix_to_quat(R)


class KinectTrackerSim:
    """The tracker of one sensor. ``observe`` takes true world joints, returns what it reports.

    cam2world: the sensor's true pose. n_people: people in the scene (fixed). fps: frame rate.
    """

    def __init__(
        self,
        cam2world: RigidTransform,
        n_people: int,
        rng: np.random.Generator,
        params: TrackerParams | None = None,
        fps: float = 30.0,
    ):
        self.cam2world, self.world2cam = cam2world, cam2world.inverse()
        self.p = params or TrackerParams()
        self.rng, self.P, self.dt = rng, n_people, 1.0 / fps
        P = n_people
        self._drift = _OU((P, JOINT_COUNT, 3), self.p.drift_tau_s, self.dt, rng)
        self._inferred_drift = _OU((P, JOINT_COUNT, 3), self.p.drift_tau_s * 1.5, self.dt, rng)
        self._merge = _OU((P, JOINT_COUNT), self.p.merge_tau_s, self.dt, rng)
        self._bones = _OU((P, len(BONES)), self.p.bone_tau_s, self.dt, rng)
        self._mirrored = np.zeros(P, bool)
        self._mirror_on = rng.uniform(*self.p.mirror_on_deg, P)
        #: this sensor's smoothing lag (s) and each person's surface bias here (P,) m: truth
        self.lag_s = float(rng.uniform(*self.p.lag_s))
        self.surface_bias_m = rng.uniform(*self.p.surface_bias_m, P)
        self._tracked = np.zeros(P, bool)
        self._visible_run = np.zeros(P, int)
        self._acquire_after = rng.integers(*self.p.acquire_frames, P)
        self._ids = np.zeros(P, np.uint64)
        self._sensor_pos = cam2world.translation
        self._prev_C = None  # last true camera-space joints seen, for velocities
        self._half_h = np.radians(self.p.hfov_deg / 2)  # half field of view (rad)
        self._half_v = np.radians(self.p.vfov_deg / 2)

    # -- geometry helpers ---------------------------------------------------------------------
    def _view(self, C: np.ndarray):
        """Normalised view angles (|u| = 1 on the frustum border) of camera points (..., 3)."""
        z = np.maximum(C[..., 2], 1e-6)
        return np.arctan2(C[..., 0], z) / self._half_h, np.arctan2(C[..., 1], z) / self._half_v

    def _noise_gain(self, C: np.ndarray, uh: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Distance and view-edge gain of camera points C (..., 3) with view angles uh, uv."""
        p = self.p
        z = C[..., 2]
        far = np.clip((z - p.sweet_spot_m) / (p.max_range_m - p.sweet_spot_m), 0, None) ** 2
        near = np.clip((p.sweet_spot_m - z) / (p.sweet_spot_m - 1.0), 0, None) ** 2
        edge = np.minimum(np.maximum(np.abs(uh), np.abs(uv)), 1.0) ** p.fov_power
        return (1 + p.far_gain * far + p.near_gain * near) * (1 + p.fov_gain * edge)

    def _clamp_to_frustum(self, C: np.ndarray) -> np.ndarray:
        hx, hy = self._half_h, self._half_v
        z = np.clip(C[..., 2], self.p.min_range_m, None)
        ax = np.clip(np.arctan2(C[..., 0], np.maximum(C[..., 2], 1e-6)), -0.97 * hx, 0.97 * hx)
        ay = np.clip(np.arctan2(C[..., 1], np.maximum(C[..., 2], 1e-6)), -0.97 * hy, 0.97 * hy)
        return np.stack([z * np.tan(ax), z * np.tan(ay), z], axis=-1)

    # -- the tracker --------------------------------------------------------------------------
    def observe(self, world_joints: np.ndarray) -> TrackerOutput:
        """world_joints: (K, P, 25, 3) true joints (m) at this sensor's K capture times."""
        p, rng = self.p, self.rng
        K, P = world_joints.shape[:2]
        if P != self.P:
            raise ValueError(f"world_joints: expected {self.P} people, got {P}")
        C = self.world2cam.apply(world_joints)  # (K, P, 25, 3)

        # Which way each user faces, relative to the sensor (from the true shoulders and hips).
        left_w = (
            world_joints[..., J.ShoulderLeft, :]
            - world_joints[..., J.ShoulderRight, :]
            + world_joints[..., J.HipLeft, :]
            - world_joints[..., J.HipRight, :]
        )
        left_w[..., 1] = 0.0
        forward = np.cross(left_w, np.array([0.0, 1.0, 0.0]))
        forward /= np.maximum(np.linalg.norm(forward, axis=-1, keepdims=True), 1e-9)
        to_sensor = self._sensor_pos - world_joints[..., J.SpineMid, :]
        to_sensor[..., 1] = 0.0
        to_sensor /= np.maximum(np.linalg.norm(to_sensor, axis=-1, keepdims=True), 1e-9)
        user_angle = np.degrees(np.arccos(np.clip(np.sum(forward * to_sensor, -1), -1, 1)))

        # Visibility: frustum and range, own torso, other people.
        uh, uv = self._view(C)
        in_view = (
            (np.abs(uh) <= 1)
            & (np.abs(uv) <= 1)
            & (C[..., 2] >= p.min_range_m)
            & (C[..., 2] <= p.max_range_m + 0.3)
        )
        self_occ = _occluded_by(C, _torso_samples(C), p.torso_occluder_radius_m)
        self_occ[..., list(_TORSO)] = False
        other_occ = np.zeros_like(self_occ)
        if P > 1:
            torsos = np.concatenate([_torso_samples(C), C[..., [J.Head], :]], axis=-2)
            for person in range(P):
                others = [o for o in range(P) if o != person]
                occ = torsos[:, others].reshape(K, -1, 3)
                other_occ[:, person] = _occluded_by(C[:, person], occ, p.person_occluder_radius_m)
        occluded = self_occ | other_occ
        core = C[..., J.SpineMid, :]
        trackable = (
            in_view[..., J.SpineMid]
            & (core[..., 2] <= p.max_range_m)
            & (np.mean(other_occ | ~in_view, axis=-1) < p.lost_occluded_fraction)
        )
        # At most max_bodies: the nearest ones.
        if p.max_bodies < P:
            rank = np.argsort(np.argsort(np.where(trackable, core[..., 2], np.inf), axis=1), 1)
            trackable &= rank < p.max_bodies

        # Sequential state: acquisition, loss, tracking ids, mirroring with hysteresis.
        tracked = np.zeros((K, P), bool)
        ids = np.zeros((K, P), np.uint64)
        mirrored = np.zeros((K, P), bool)
        for k in range(K):
            vis = trackable[k]
            self._visible_run = np.where(vis, self._visible_run + 1, 0)
            start = ~self._tracked & (self._visible_run >= self._acquire_after)
            for q in np.flatnonzero(start):
                self._ids[q] = np.uint64(rng.integers(1, 2**63))
                self._acquire_after[q] = rng.integers(*p.acquire_frames)
                self._mirrored[q] = user_angle[k, q] > self._mirror_on[q]
            self._tracked = (self._tracked & vis) | start
            on = ~self._mirrored & (user_angle[k] > self._mirror_on)
            off = self._mirrored & (user_angle[k] < self._mirror_on - p.mirror_hysteresis_deg)
            if on.any() or off.any():
                self._mirrored = (self._mirrored | on) & ~off
                self._mirror_on = np.where(
                    on | off, rng.uniform(*p.mirror_on_deg, P), self._mirror_on
                )
            tracked[k], ids[k], mirrored[k] = (
                self._tracked,
                self._ids * self._tracked,
                self._mirrored,
            )

        # What the tracker perceives, in true labels: occluded limbs merged onto their partner,
        # out-of-view joints on the frustum border.
        perceived = C.copy()
        merge = np.clip(p.merge_mean + p.merge_spread * self._merge.step(K), 0.0, 1.0)
        merge *= _MERGE_WEIGHT
        pull = occluded & ~occluded[..., MIRROR]  # the partner is visible
        perceived += (pull * merge)[..., None] * (C[..., MIRROR, :] - C)
        perceived = np.where(in_view[..., None], perceived, self._clamp_to_frustum(perceived))

        # Bone lengths that vary over time, applied along the kinematic chain.
        scale = 1.0 + p.bone_sigma * self._bones.step(K)  # (K, P, 24)
        rel = to_relative(perceived)
        rel[..., _CHILDREN, :] *= scale[..., None]
        perceived = to_absolute(rel)

        # Persistent drift and jitter, scaled by distance, view angle and foreshortening.
        bone = C - C[..., np.maximum(PARENTS, 0), :]
        along = np.abs(np.sum(bone * C, -1)) / np.maximum(
            np.linalg.norm(bone, axis=-1) * np.linalg.norm(C, axis=-1), 1e-9
        )
        along *= _FORESHORTENS
        gain = self._noise_gain(C, uh, uv) * (1 + p.bone_view_gain * along**2)
        hidden = occluded | ~in_view
        drift = _BASE_SIGMA[:, None] * self._drift.step(K) + p.inferred_sigma_m * hidden[
            ..., None
        ] * self._inferred_drift.step(K)
        limb = np.isin(np.arange(JOINT_COUNT), _LIMBS)
        jit = (
            p.jitter_m
            * (1 + (p.jitter_distal_gain - 1) * limb)[:, None]
            * rng.standard_normal((K, P, JOINT_COUNT, 3))
        )
        noise_gain = np.where(mirrored, p.mirror_noise_gain, 1.0)[..., None, None]
        reported = perceived + (drift + jit) * gain[..., None] * noise_gain
        # The depth camera sees the body's surface, so the fitted joints sit in front of the
        # true joint centres, by about the body's half-thickness there (torso more than limbs).
        ray = C / np.maximum(np.linalg.norm(C, axis=-1, keepdims=True), 1e-9)
        reported -= self.surface_bias_m[:, None, None] * _SURFACE_DEPTH[:, None] * ray
        # Fast joints: the tracker's smoothing trails them and motion blur blurs them.
        # Backward differences, continued from the previous call, so that how frames are
        # batched (a 10 s chunk or one frame at a time) does not change the result.
        prev = C[:1] if self._prev_C is None else self._prev_C[None]
        velocity = np.diff(np.concatenate([prev, C]), axis=0) / self.dt
        self._prev_C = C[-1].copy()
        speed = np.linalg.norm(velocity, axis=-1, keepdims=True)
        reported += -self.lag_s * velocity + p.blur_sigma_s * speed * rng.standard_normal(C.shape)

        # Tracking states: inferred where hidden, but only loosely.
        still = rng.random((K, P, JOINT_COUNT)) < p.occluded_still_tracked
        flip = rng.random((K, P, JOINT_COUNT)) < p.random_inferred * gain
        states = np.where((hidden & ~still) | flip, I_, T_).astype(np.int8)

        # Facing away: the SDK fits a frontal body to the back -> left and right swap labels.
        m = mirrored[..., None]
        reported = np.where(m[..., None], reported[..., MIRROR, :], reported)
        states = np.where(m, states[..., MIRROR], states)
        return TrackerOutput(reported, states, tracked, ids, _bone_frames(reported), mirrored)
