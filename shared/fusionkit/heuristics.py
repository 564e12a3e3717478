"""The paper's error-influencing factors ("Heuristics"): one feature row per joint per body.

Eight heuristics (paper, "Heuristics: Error Influencing Factors") plus the joint id, in the order
of :data:`FEATURES`. Everything is in the sensor's Kinect camera space (metres, +Z along the
optical axis, +Y up, +X to the sensor's left) and uses only what the sensor reports: ground truth
never enters. The pure functions are vectorised over any leading axes (frames, bodies);
:class:`HeuristicsTracker` adds the two heuristics that need history (jitter, bone lengths) and
keeps a small, bounded state per (sensor_id, tracking_id) body.

Conventions decided here (docs/conventions.md holds the axes):

* rotation: the user's left is ``(ShoulderLeft - ShoulderRight) + (HipLeft - HipRight)`` and the
  facing direction is ``left x up`` (body frame: x left, y up, z forward, and x x y = z), both
  taken in the horizontal plane. A user facing the sensor has their left on camera -X and faces
  camera -Z: 0 degrees. ``up`` is camera +Y: a frame does not tell the floor, and the sensors'
  tilt of a few degrees changes the angle by less than that.
* jitter: the parabola through the joint's three previous observations (its velocity and
  acceleration, at their real times) predicts the current one. 0 until the joint was observed in
  three consecutive frames of its body (not NotTracked); the history restarts after a gap longer
  than ``jitter_max_gap_s`` or a time that does not advance, since an extrapolation over a long
  gap measures the gap, not the tracker.
* bone lengths: the deviation is measured against the estimate from earlier frames, so a sudden
  stretch shows in full. The estimate is the median of the bone's last 90 lengths from frames
  where both of its ends were Tracked, first after 5 such frames and then refreshed every 8
  frames of the body (:class:`RunningMedian`: a sort per frame would double the cost).
* an undefined direction (a zero-length bone, a joint at the camera's origin, collapsed
  shoulders and hips, a user right above or below the sensor) gives 90 degrees for both angles.
* non-finite input: a joint with a non-finite coordinate is treated as the SDK treats an
  untracked one (state NotTracked, position 0); coordinates are clipped to
  +-:data:`POSITION_LIMIT_M`. Every feature is then finite.
"""

from __future__ import annotations

import numpy as np

from fusionkit.camera_model import KINECT_V2_HALF_FOV_DEG
from fusionkit.frames import BodyFrame
from fusionkit.skeleton import JOINT_COUNT, MIRROR, PARENTS, ROOT, TrackingState
from fusionkit.skeleton import JointType as J

__all__ = [
    "FEATURES",
    "FEATURE_COUNT",
    "KINECT_V2_HALF_FOV_DEG",
    "POSITION_LIMIT_M",
    "distance_m",
    "fov_position",
    "user_rotation_deg",
    "bone_vectors",
    "bone_view_angle_deg",
    "partner_distance_cm",
    "lagrange_weights",
    "predict_next",
    "RunningMedian",
    "HeuristicsTracker",
]

FEATURES: tuple[str, ...] = (
    "joint",
    "state",
    "distance_m",
    "fov_x",
    "fov_y",
    "rotation_deg",
    "jitter_cm",
    "bone_length_dev_cm",
    "bone_view_angle_deg",
    "partner_distance_cm",
)
FEATURE_COUNT = len(FEATURES)
(_F_JOINT, _F_STATE, _F_DIST, _F_FOVX, _F_FOVY, _F_ROT, _F_JIT, _F_BONE, _F_VIEW, _F_PART) = range(
    FEATURE_COUNT
)


#: Coordinates are clipped to +- this many metres (the Kinect sees to ~8 m): keeps squares finite.
POSITION_LIMIT_M = 100.0

#: The joint at the other end of each joint's bone: its parent; the root's is SpineMid.
_OTHER_END = PARENTS.copy()
_OTHER_END[ROOT] = int(J.SpineMid)
_OTHER_END.setflags(write=False)
#: Bone k (skeleton.BONES order, which is child-id order) ends at joint k + 1.
_BONE_PARENTS = PARENTS[1:]
_ONES3 = np.ones(3)
_TINY = 1e-200  # added to denominators: 0 / tiny = 0 -> 90 degrees where a direction is undefined
_TRACKED = int(TrackingState.Tracked)
_NOT_TRACKED = int(TrackingState.NotTracked)
_EYE3, _OFF3 = np.eye(3), 1.0 - np.eye(3)


def _check_points(positions, name: str = "positions") -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got {p.shape}")
    return p


def _check_skeletons(positions, name: str = "positions") -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim < 2 or p.shape[-2:] != (JOINT_COUNT, 3):
        raise ValueError(f"{name}: expected shape (..., {JOINT_COUNT}, 3), got {p.shape}")
    return p


def _half_fov_rad(half_fov_deg) -> np.ndarray:
    h = np.asarray(half_fov_deg, dtype=np.float64).reshape(-1)
    if h.shape != (2,) or not np.all((h > 0) & (h < 90)):
        raise ValueError(
            "half_fov_deg: expected (horizontal, vertical) half angles in (0, 90) degrees, "
            f"got {half_fov_deg!r}"
        )
    return np.radians(h)


# --- stateless heuristics --------------------------------------------------------------------


def distance_m(positions) -> np.ndarray:
    """Distance of each point (..., 3) from the sensor (the camera origin), metres: (...)."""
    p = _check_points(positions)
    return np.sqrt((p * p) @ _ONES3)


def _fov(p: np.ndarray, half_rad: np.ndarray) -> np.ndarray:
    # atan2(|x|, z): 0 on the axis, the half FOV on the border, > 90 degrees behind the sensor.
    return np.arctan2(np.abs(p[..., :2]), p[..., 2:3]) / half_rad


def fov_position(positions, half_fov_deg=KINECT_V2_HALF_FOV_DEG) -> np.ndarray:
    """Where each point sits in the field of view: (..., 3) -> (..., 2) = (fov_x, fov_y).

    fov_x = |atan2(x, z)| / half horizontal FOV, fov_y = |atan2(y, z)| / half vertical FOV:
    0 on the optical axis, 1.0 on the border of the frustum, > 1 outside it.
    half_fov_deg: (horizontal, vertical) half angles in degrees (Kinect v2: 35.3, 30.0).
    """
    return _fov(_check_points(positions), _half_fov_rad(half_fov_deg))


def _rotation_map(up) -> np.ndarray:
    """(75, 4) real: flat joints (..., 75) @ map = the conjugate of the facing direction and the
    direction to the sensor, as complex numbers (e1 part + i e2 part in a right-handed basis
    (e1, e2, up) of the horizontal plane) laid out (re, im, re, im) to be viewed as complex128."""
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(u) if u.shape == (3,) else 0.0
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {up!r}")
    u = u / n
    e1 = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 -= (e1 @ u) * u
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)  # e1 x e2 = up
    # facing = left x up has components (left . e2, -left . e1) in (e1, e2); its conjugate:
    conj_facing_of_left = e2 + 1j * e1
    m: np.ndarray = np.zeros((JOINT_COUNT, 3, 2), dtype=np.complex128)  # flattened below
    for joint, sign in (
        (J.ShoulderLeft, 1.0),
        (J.ShoulderRight, -1.0),
        (J.HipLeft, 1.0),
        (J.HipRight, -1.0),
    ):
        m[joint, :, 0] = sign * conj_facing_of_left
    m[J.SpineMid, :, 1] = -(e1 + 1j * e2)  # from SpineMid to the sensor at the origin
    m = m.reshape(JOINT_COUNT * 3, 2)
    return np.stack([m.real, m.imag], axis=-1).reshape(JOINT_COUNT * 3, 4)


_ROTATION_MAP_Y_UP = _rotation_map((0.0, 1.0, 0.0))


def _rotation(p: np.ndarray, rotation_map: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    # One matrix product gives both plane vectors (a real product, then viewed as complex).
    fs = (p.reshape(*p.shape[:-2], JOINT_COUNT * 3) @ rotation_map).view(np.complex128)
    # The angle between plane vectors a, b is |arg(b conj(a))|; a zero vector leaves z = 0 and
    # arctan2(tiny, 0) = 90 degrees (the tiny changes no other angle).
    z = fs[..., 1] * fs[..., 0]
    deg = np.degrees(np.arctan2(np.abs(z.imag) + _TINY, z.real))
    # The SDK fits a frontal body to a user seen from behind: left and right swap labels and
    # the torso normal then points at the sensor. The feet still point where the user faces
    # (mirroring swaps which foot is which, not where the toes are), so a torso normal that
    # disagrees with the feet is reversed: the user is turned the other way.
    return np.where(_feet_disagree(p, up), 180.0 - deg, deg)


def _feet_disagree(p: np.ndarray, up) -> np.ndarray:
    """(..., 25, 3) -> (...) bool: the feet point against the torso's facing direction."""
    left = (p[..., J.ShoulderLeft, :] - p[..., J.ShoulderRight, :]) + (
        p[..., J.HipLeft, :] - p[..., J.HipRight, :]
    )
    facing = np.cross(left, np.asarray(up, dtype=np.float64))
    feet = (p[..., J.FootLeft, :] - p[..., J.AnkleLeft, :]) + (
        p[..., J.FootRight, :] - p[..., J.AnkleRight, :]
    )
    return np.einsum("...i,...i->...", facing, feet) < 0.0


def user_rotation_deg(positions, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """The user's rotation towards the sensor, degrees in [0, 180]: (..., 25, 3) -> (...).

    The angle, in the horizontal plane (orthogonal to ``up``, camera +Y by default), between the
    user's facing direction (the normal of the torso: ((left shoulder - right shoulder) +
    (left hip - right hip)) x up) and the direction from SpineMid to the sensor.
    0 = facing the sensor, 90 = side on, 180 = back to the sensor; 90 when undefined.
    """
    return _rotation(_check_skeletons(positions), _rotation_map(up), up)


def _partner_distance_cm(p: np.ndarray) -> np.ndarray:
    return 100.0 * np.sqrt(((p - p[..., MIRROR, :]) ** 2) @ _ONES3)


def partner_distance_cm(positions) -> np.ndarray:
    """Distance (cm) of each joint to its left/right partner, (..., 25, 3) -> (..., 25).

    Not one of the paper's eight: it is how far the joint moves if the SDK swaps left and
    right (a mirrored skeleton puts every joint at its partner's place) or merges an occluded
    limb onto the visible one — the size of the two largest errors of the tracker, which the
    other heuristics only say are likely, not how large. 0 for the spine and head (their own
    partners). Symmetric, so a mirrored skeleton gives the same values.
    """
    return _partner_distance_cm(_check_skeletons(positions))


def _bones(p: np.ndarray) -> np.ndarray:
    return p - p[..., _OTHER_END, :]


def bone_vectors(positions) -> np.ndarray:
    """The bone ending at each joint, (..., 25, 3) -> (..., 25, 3): ``P_j - P_parent(j)``.

    The root (SpineBase) has no parent: its row is its bone to SpineMid, ``P_root - P_SpineMid``.
    """
    return _bones(_check_skeletons(positions))


def _view_angle(bp: np.ndarray, bb: np.ndarray, pp: np.ndarray) -> np.ndarray:
    """The angle from the dot products bone.ray, bone.bone and ray.ray (a zero length makes
    bone.ray 0 too: cos^2 = 0 / tiny = 0, 90 degrees)."""
    cos2 = np.minimum(bp * bp / (bb * pp + _TINY), 1.0)
    return np.degrees(np.arccos(np.sqrt(cos2)))


def bone_view_angle_deg(positions) -> np.ndarray:
    """Angle between each joint's bone and the camera's viewing ray to the joint, degrees in
    [0, 90]: (..., 25, 3) -> (..., 25). 90 = the bone lies across the ray (seen at full length),
    0 = along the ray (fully foreshortened). The root uses its bone to SpineMid (see
    :func:`bone_vectors`). 90 when undefined (a zero-length bone, a joint at the origin)."""
    p = _check_skeletons(positions)
    b = _bones(p)
    return _view_angle((b * p) @ _ONES3, (b * b) @ _ONES3, (p * p) @ _ONES3)


def lagrange_weights(ages) -> np.ndarray:
    """Weights that extrapolate three samples to now along the parabola through them.

    ages: (..., 3) seconds before now of the samples, distinct and non-zero (any order).
    Returns (..., 3) w with ``prediction = sum_i w_i p_i``: ``w_i = prod_{k != i} a_k / (a_k -
    a_i)``, exact for constant acceleration; (1, -3, 3) for ages (3h, 2h, h).
    """
    a = np.asarray(ages, dtype=np.float64)
    # ratio[..., i, k] = a_k / (a_k - a_i) off the diagonal, 1 on it.
    num = a[..., None, :] * _OFF3 + _EYE3
    den = a[..., None, :] - a[..., :, None] + _EYE3
    return np.prod(num / den, axis=-1)


def predict_next(p0, p1, p2, t0, t1, t2, t) -> np.ndarray:
    """Position at time ``t`` predicted from the three previous observations of a point.

    p0, p1, p2: (..., 3) positions observed at times t0 < t1 < t2 < t (seconds, any origin; scalars
    or arrays of the positions' leading shape). The prediction continues the previous position,
    velocity and acceleration at their real times (the parabola through the three samples): exact
    for constant velocity and for constant acceleration; ``p0 - 3 p1 + 3 p2`` for equal steps.
    Raises ValueError unless the times strictly increase.
    """
    ps = np.stack(np.broadcast_arrays(*(_check_points(p, "p") for p in (p0, p1, p2))), axis=-2)
    ts = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (t0, t1, t2))))
    ages = np.moveaxis(np.asarray(t, dtype=np.float64) - ts, 0, -1)
    steps = np.concatenate([ages[..., :2] - ages[..., 1:], ages[..., 2:]], axis=-1)
    if not np.all(steps > 0):
        raise ValueError("predict_next: the times must strictly increase: t0 < t1 < t2 < t")
    w = lagrange_weights(ages)
    return np.sum(w[..., None] * ps, axis=-2)


# --- the robust running bone lengths ---------------------------------------------------------


class RunningMedian:
    """Bounded running medians of ``rows x series`` independent series (body slots x bones).

    Each series keeps its last ``window`` samples in a ring buffer. Sorting every window every
    frame would cost more than all the other heuristics together, so a row's medians are
    recomputed every ``refresh_every`` pushes to that row, the first time after ``min_samples``
    pushes; in between the last medians stand (``refresh_every=1``: exact every time). A series
    with fewer than ``min_samples`` samples at a refresh has no median (NaN). Memory:
    rows x series x window float32.
    """

    def __init__(
        self, rows: int, series: int, window: int = 90, min_samples: int = 5, refresh_every: int = 1
    ):
        if rows < 1 or series < 1:
            raise ValueError(f"running median: rows and series must be >= 1, got {rows}, {series}")
        if not 1 <= min_samples <= window:
            raise ValueError(
                f"running median: need 1 <= min_samples <= window, got {min_samples}, {window}"
            )
        if refresh_every < 1:
            raise ValueError(f"running median: refresh_every must be >= 1, got {refresh_every}")
        self.window, self.min_samples, self.refresh_every = window, min_samples, refresh_every
        # +inf marks an empty place: it sorts after every sample.
        self._ring = np.full((rows, series, window), np.inf, dtype=np.float32)
        self._pushed = np.zeros((rows, series), dtype=np.int64)  # samples ever pushed
        self._median = np.full((rows, series), np.nan)
        # pushes to each row until its next refresh (a list: cheaper than numpy for a few rows)
        self._until_refresh = [min_samples] * rows
        self._series = np.arange(series)

    def clear(self, row: int) -> None:
        """Forget every sample of one row (a new body in that slot)."""
        self._ring[row] = np.inf
        self._pushed[row] = 0
        self._median[row] = np.nan
        self._until_refresh[row] = self.min_samples

    def count(self, rows) -> np.ndarray:
        """Samples held, (len(rows), series)."""
        return np.minimum(self._pushed[np.asarray(rows)], self.window)

    def median(self, rows) -> np.ndarray:
        """The medians of ``rows``, (len(rows), series); NaN where a series has none yet."""
        return self._median[np.asarray(rows)]

    def push(self, rows, values, mask) -> None:
        """Append ``values[i, s]`` to series (rows[i], s) wherever ``mask[i, s]``.

        rows: (R,) distinct row ids. values, mask: (R, series).
        """
        rows = np.asarray(rows, dtype=np.int64)
        pushed = self._pushed[rows]
        at = (rows[:, None], self._series, pushed % self.window)  # each series' next place
        if mask.all():
            self._ring[at] = values
            self._pushed[rows] = pushed + 1
        else:
            self._ring[at] = np.where(mask, values, self._ring[at])
            self._pushed[rows] = pushed + mask
        stale = []
        for r in rows.tolist():
            self._until_refresh[r] -= 1
            if self._until_refresh[r] <= 0:
                stale.append(r)
        if stale:
            self._refresh(np.array(stale))

    def _refresh(self, rows: np.ndarray) -> None:
        ordered = np.sort(self._ring[rows], axis=-1)
        c = np.minimum(self._pushed[rows], self.window)
        i = np.arange(len(rows))[:, None]
        lo = ordered[i, self._series, np.maximum(c - 1, 0) // 2]
        hi = ordered[i, self._series, c // 2]
        med = 0.5 * (lo.astype(np.float64) + hi)
        self._median[rows] = np.where(c >= self.min_samples, med, np.nan)
        for r in rows.tolist():
            self._until_refresh[r] = self.refresh_every


# --- the tracker -----------------------------------------------------------------------------


def _weights3(a0: float, a1: float, a2: float) -> tuple[float, float, float]:
    """:func:`lagrange_weights` of one body's three sample ages, in plain floats (per body, a
    handful of scalar operations is cheaper than numpy calls)."""
    d01, d02, d12 = a1 - a0, a2 - a0, a2 - a1
    return a1 * a2 / (d01 * d02), -a0 * a2 / (d01 * d12), a0 * a1 / (d02 * d12)


class _BodyState:
    """The scalar part of one body's state; its arrays live in the tracker's pools at ``slot``."""

    __slots__ = ("key", "slot", "last_seen_ns", "recency", "times", "frames", "ring_pos")

    def __init__(self, key: tuple[str, int], slot: int):
        self.key, self.slot = key, slot
        self.last_seen_ns = 0
        self.recency = 0  # processing order, for eviction
        self.times = [0, 0, 0]  # capture times of the jitter ring's three places (ns)
        self.frames = 0  # consecutive frames in the jitter ring (0..3)
        self.ring_pos = 0  # the ring's next place


class HeuristicsTracker:
    """The feature rows of every body of every frame, with the per-body history they need.

    One instance serves any number of sensors. State per (sensor_id, tracking_id) body, in
    pooled arrays of ``max_bodies`` slots: the last three observations of the joints (jitter),
    a ring of the last ``bone_window`` lengths of each bone (robust running length; only frames
    where both ends of the bone are Tracked add to it) and when the body was last seen. A new
    tracking id starts a fresh state. A body not seen for ``forget_after_s`` is dropped when its
    sensor's next frame comes (measured on that sensor's ``t_capture_ns``: sensors' clocks may
    differ; a jump of the clock by more than forget_after_s either way drops too); beyond
    ``max_bodies`` the body seen least recently is evicted.

    half_fov_deg: (horizontal, vertical) half field of view, degrees. jitter_max_gap_s: a body's
    jitter history restarts after a longer gap between its frames. bone_min_samples,
    bone_refresh_every: see :class:`RunningMedian`.
    """

    def __init__(
        self,
        half_fov_deg=KINECT_V2_HALF_FOV_DEG,
        max_bodies: int = 64,
        forget_after_s: float = 2.0,
        *,
        jitter_max_gap_s: float = 0.2,
        bone_window: int = 90,
        bone_min_samples: int = 5,
        bone_refresh_every: int = 8,
    ):
        self._half_rad = _half_fov_rad(half_fov_deg)
        if int(max_bodies) != max_bodies or max_bodies < 1:
            raise ValueError(f"max_bodies: must be a positive integer, got {max_bodies!r}")
        if not forget_after_s > 0:
            raise ValueError(f"forget_after_s: must be positive, got {forget_after_s!r}")
        if not jitter_max_gap_s > 0:
            raise ValueError(f"jitter_max_gap_s: must be positive, got {jitter_max_gap_s!r}")
        self.half_fov_deg = (float(half_fov_deg[0]), float(half_fov_deg[1]))
        self.max_bodies = S = int(max_bodies)
        self.forget_after_s = float(forget_after_s)
        self._forget_ns = int(round(forget_after_s * 1e9))
        self._max_gap_ns = int(round(jitter_max_gap_s * 1e9))
        # Jitter: a ring of each body's last three frames (order-free: the prediction's weights
        # only need each sample's age) and per joint for how many consecutive frames it was seen.
        self._hist_p = np.zeros((S, 3, JOINT_COUNT, 3))
        self._run = np.zeros((S, JOINT_COUNT), dtype=np.int64)
        self._bones = RunningMedian(
            S, len(_BONE_PARENTS), bone_window, bone_min_samples, bone_refresh_every
        )
        self._tick = 0
        self._by_sensor: dict[str, dict[int, _BodyState]] = {}
        self._free = list(range(S - 1, -1, -1))
        self._template = np.zeros((1, JOINT_COUNT, FEATURE_COUNT), dtype=np.float32)
        self._template[..., _F_JOINT] = np.arange(JOINT_COUNT)

    # -- bookkeeping ---------------------------------------------------------------------------
    def __len__(self) -> int:
        """Bodies currently held."""
        return self.max_bodies - len(self._free)

    def __contains__(self, key) -> bool:
        """``(sensor_id, tracking_id) in tracker``: is that body's state held?"""
        sensor_id, tracking_id = key
        return int(tracking_id) in self._by_sensor.get(sensor_id, {})

    def reset(self) -> None:
        """Forget every body."""
        for bodies in list(self._by_sensor.values()):
            for b in list(bodies.values()):
                self._release(b)

    def _release(self, b: _BodyState) -> None:
        sensor_id, tracking_id = b.key
        bodies = self._by_sensor[sensor_id]
        del bodies[tracking_id]
        if not bodies:
            del self._by_sensor[sensor_id]
        self._free.append(b.slot)

    def _allocate(self, key: tuple[str, int]) -> _BodyState:
        if not self._free:  # evict the body seen least recently (never one of this frame)
            live = (b for bodies in self._by_sensor.values() for b in bodies.values())
            self._release(min(live, key=lambda b: b.recency))
        b = _BodyState(key, self._free.pop())
        self._by_sensor.setdefault(key[0], {})[key[1]] = b
        self._run[b.slot] = 0
        self._bones.clear(b.slot)
        return b

    def _states_for(self, frame: BodyFrame) -> list[_BodyState]:
        t, sensor_id = frame.t_capture_ns, frame.sensor_id
        known = self._by_sensor.get(sensor_id)
        if known:  # forget this sensor's bodies not seen for forget_after_s
            for b in list(known.values()):
                if abs(t - b.last_seen_ns) > self._forget_ns:
                    self._release(b)
            known = self._by_sensor.get(sensor_id)
        self._tick += 1
        ids = [int(b.tracking_id) for b in frame.bodies]
        if len(ids) > 1 and len(set(ids)) != len(ids):
            raise ValueError(f"frame {sensor_id}#{frame.seq}: repeated tracking ids {ids}")
        found: list[_BodyState | None] = [known.get(i) for i in ids] if known else [None] * len(ids)
        for f in found:  # mark this frame's known bodies first: eviction must spare them
            if f is not None:
                f.recency = self._tick
        states: list[_BodyState] = []
        for k, f in enumerate(found):
            b = self._allocate((sensor_id, ids[k])) if f is None else f
            b.recency, b.last_seen_ns = self._tick, t
            states.append(b)
        return states

    # -- features ------------------------------------------------------------------------------
    def features(self, frame: BodyFrame) -> np.ndarray:
        """Feature rows of a frame: (len(frame.bodies) * 25, 10) float32, body-major then joint
        order, columns as :data:`FEATURES`. Updates the bodies' history."""
        nb = len(frame.bodies)
        if nb > self.max_bodies:
            raise ValueError(
                f"frame {frame.sensor_id}#{frame.seq} has {nb} bodies, more than "
                f"max_bodies={self.max_bodies}"
            )
        states = self._states_for(frame)  # with no bodies, still forgets this sensor's old ones
        if nb == 0:
            return np.empty((0, FEATURE_COUNT), dtype=np.float32)
        if nb == 1:
            P, st = frame.bodies[0].positions[None], frame.bodies[0].states[None]
            out = self._template.copy()
        else:
            P = np.stack([b.positions for b in frame.bodies])
            st = np.stack([b.states for b in frame.bodies])
            out = np.repeat(self._template, nb, axis=0)
        # Guard: non-finite joints become untracked zeros, the rest is clipped (see module doc).
        if not np.abs(P).max() <= POSITION_LIMIT_M:  # also true when P holds a NaN
            finite = np.isfinite(P).all(axis=-1)
            P = np.clip(np.where(finite[..., None], P, 0.0), -POSITION_LIMIT_M, POSITION_LIMIT_M)
            st = np.where(finite, st, _NOT_TRACKED)
        out[..., _F_STATE] = st
        bones = _bones(P)
        pp, bb, bp = (P * P) @ _ONES3, (bones * bones) @ _ONES3, (bones * P) @ _ONES3
        out[..., _F_DIST] = np.sqrt(pp)
        out[..., _F_FOVX : _F_FOVY + 1] = _fov(P, self._half_rad)
        out[..., _F_ROT] = _rotation(P, _ROTATION_MAP_Y_UP)[:, None]
        out[..., _F_VIEW] = _view_angle(bp, bb, pp)
        out[..., _F_PART] = _partner_distance_cm(P)
        slots = np.array([b.slot for b in states])
        out[..., _F_JIT] = self._jitter_cm(states, slots, P, st != _NOT_TRACKED, frame.t_capture_ns)
        tracked = st == _TRACKED
        length = np.sqrt(bb[:, 1:])  # (B, 24) m, bone k ends at joint k + 1
        median = self._bones.median(slots)
        out[:, 1:, _F_BONE] = np.fmax(100.0 * np.abs(length - median), 0.0)  # no median: 0
        self._bones.push(slots, length, tracked[:, 1:] & tracked[:, _BONE_PARENTS])
        return out.reshape(nb * JOINT_COUNT, FEATURE_COUNT)

    def _jitter_cm(
        self, states: list[_BodyState], slots: np.ndarray, P: np.ndarray, seen, t: int
    ) -> np.ndarray:
        """(B, 25) |P - predicted| in cm; pushes this frame into the bodies' histories."""
        weights, restarted = [], False
        for b in states:
            gap = t - b.times[b.ring_pos - 1]
            if not 0 < gap <= self._max_gap_ns:  # the body's history restarts
                b.frames, restarted = 0, True
            ages = [(t - ti) * 1e-9 for ti in b.times]
            weights.append(_weights3(*ages) if b.frames == 3 else (0.0, 0.0, 0.0))
        run = self._run[slots]
        if restarted:
            run *= np.array([b.frames > 0 for b in states])[:, None]
        # run <= frames: a joint with three samples belongs to a body with real weights
        have = seen & (run >= 3)
        nb = len(states)
        hp = self._hist_p[slots].reshape(nb, 3, JOINT_COUNT * 3)
        e = P - (np.array(weights)[:, None, :] @ hp).reshape(nb, JOINT_COUNT, 3)
        jitter = np.sqrt((e * e) @ _ONES3) * (100.0 * have)
        for k, b in enumerate(states):
            self._hist_p[b.slot, b.ring_pos] = P[k]
            b.times[b.ring_pos] = t
            b.ring_pos = (b.ring_pos + 1) % 3
            b.frames = min(b.frames + 1, 3)
        self._run[slots] = (run + 1) * seen
        return jitter
