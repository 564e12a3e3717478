"""Marker fusion (paper, "User and Marker Handling", "Heuristic Models", "Fusion Approaches").

Each sensor reports marker candidates: positions (M_s, 3) m in its camera frame, each with a
predicted error in cm. Per fused frame (:meth:`MarkerFuser.fuse` at a mesh time t):

1. every placed, active sensor's candidate frame nearest to t (at most ``max_age_s`` away) is
   moved to the world with the sensor's registration (its camera -> world transform);
2. the candidates are matched to the fused markers of the last frames by registered position:
   per sensor an assignment (Hungarian, scipy) to each marker's position predicted at the
   frame's capture time, within ``match_threshold_m`` (widened by twice the candidate's
   predicted error, while the marker is unseen, and by half the way the marker moves between
   its last fused time and the frame's: a fast hand's path bends); what is left is grouped
   across sensors within the threshold, each group a new marker with a new id (but for a
   candidate that is a marker seen badly or a reflection beside one: :meth:`_assign`);
3. each sensor's observations are brought to t: interpolated between its frames before and
   after t where it has both (the sensors capture out of phase: at 1 m/s, 33 ms are 3 cm),
   else carried from the capture time along the marker's velocity, measured in this frame by
   the sensors that saw it twice (:meth:`MarkerFuser._velocity`); then fused by the
   skeletons' approaches over the one model markers have, the absolute position: best /
   weighted / outlier choose the observations (:func:`fusionkit.fusion.fuse.kept_vectors`);
   those kept are combined along the sensors' rays (:mod:`fusionkit.markers.rays`: a camera's
   marker errs less along its ray than across it, ``ray_ratio``), or with the paper's
   isotropic weights where ``ray_ratio`` is 1 (:func:`fusionkit.fusion.fuse.fuse_vectors`);
   Before that, of a marker seen by three sensors or more the observation farthest from the
   others, in its predicted errors, is left out beyond ``outlier_sigma`` (:func:`reject_outliers`),
   and the predicted errors weigh with a floor of 0.1 cm, not the skeletons' 0.5 cm;
4. where enabled, a constant-velocity Kalman filter per marker smooths the fused position
   (:class:`fusionkit.fusion.filters.ConstantVelocityKalman`);
5. two fused markers nearer than the match threshold are one under two ids: the one seen in
   more frames keeps it (:meth:`MarkerFuser._duplicates`).

A marker unseen for at most ``timeout_s`` keeps its id (a short occlusion); after that it is
forgotten. Only markers seen in this frame are output.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from fusionkit.fusion.filters import ConstantVelocityKalman
from fusionkit.fusion.fuse import ERROR_FLOOR_CM, fuse_vectors, kept_vectors
from fusionkit.fusion.settings import APPROACHES
from fusionkit.geometry import RigidTransform
from fusionkit.markers.rays import fuse_along_rays

__all__ = [
    "MARKER_ERROR_FLOOR_CM",
    "MAX_CANDIDATES",
    "MAX_MARKERS",
    "FusedMarkers",
    "MarkerFuser",
    "MarkerFusionSettings",
    "check_candidates",
    "reject_outliers",
]

#: At most this many candidates in one sensor frame (a frame with more is refused).
MAX_CANDIDATES = 256
#: At most this many markers are kept; candidates that would make more are dropped (counted in
#: ``MarkerFuser.dropped``): a flood of phantom candidates cannot grow the state without bound.
MAX_MARKERS = 256
#: Candidate frames kept per sensor (the one nearest the fused time is used).
_FRAMES_KEPT = 4
#: How far a marker's position is predicted along its velocity, at most (s).
_HORIZON_S = 0.3
#: How fast the match gate of an unseen marker widens (m per s unseen, for at most 1 s).
_REACQUIRE_M_S = 0.5
#: The share of a marker's way between its fused time and an observation's that widens the
#: gate: a fast hand's path bends away from the straight prediction (simulated rig, seeds
#: 0-4: 0.5 halved the phantoms and the wand's orientation error; 1.0 let strays in).
_SPEED_GATE = 0.5
_FAR = 1e6
#: Markers' predicted errors are floored here before they weight an observation (cm): the
#: simulated rig's near markers are predicted at 0.2-0.5 cm.
MARKER_ERROR_FLOOR_CM = 0.1
#: The weight of the newest step in a marker's velocity (0.25 lost fast hands on the
#: simulated rig: 1.5 cm fused error at the wand, 0.8 with 0.7).
_VELOCITY_GAIN = 0.7
#: The sd (m/s) of a track's velocity as a prior for the next frame (:meth:`MarkerFuser.
#: _velocity`): a swing at 30 m/s^2 turns it by 1 m/s in a frame.
_VELOCITY_PRIOR_M_S = 1.0


def _check_range(name: str, v: object, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{name}: expected {lo} <= {name} <= {hi}, got {v!r}")


@dataclass(frozen=True)
class MarkerFusionSettings:
    """The marker fusion's knobs (see the module docstring).

    approach: best, weighted or outlier (the skeletons' approaches); weight_power,
    outlier_error_factor, outlier_min_distance_m: as in ``FuserSettings``. match_threshold_m:
    the same marker across sensors and frames (m). timeout_s: an unseen marker keeps its id
    this long. max_age_s: a sensor's frame farther than this from the fused time is not used.
    sensor_timeout_s: a sensor silent this long drops out. kalman: the output filter;
    kalman_q: its white-acceleration density (m^2/s^3). confirm_frames: a new marker seen by
    one sensor is output from its confirm_frames-th frame on (one seen by two sensors at once):
    a stray candidate of one frame makes no phantom (simulated rig, seed 1: phantoms 205 -> 98,
    fused error 0.54 -> 0.49 cm, wrong rigid-body poses 41 -> 21 of 6 s). outlier_sigma: an
    observation of a marker seen by three sensors or more is left out when it lies farther than
    outlier_sigma x sqrt(e_i^2 + e_rest^2) from the others' weighted middle
    (:func:`reject_outliers`; every approach but best). ray_ratio: a sensor's marker error
    along its ray over the error across it (:mod:`fusionkit.markers.rays`; 1: isotropic, the
    paper's weighted mean). Measured on the simulated rig's detections, errors across the ray
    are about 3 times those along it; as a prior 0.6 did best on seeds 0-2 and held on 3-4
    (0.35 and below let the along-ray depth of a partly covered marker pull too hard).
    """

    approach: str = "weighted"
    weight_power: float = 2.0
    outlier_error_factor: float = 2.0
    outlier_min_distance_m: float = 0.03
    match_threshold_m: float = 0.04
    timeout_s: float = 0.5
    max_age_s: float = 0.1
    sensor_timeout_s: float = 0.5
    kalman: bool = True
    kalman_q: float = 50.0
    confirm_frames: int = 3
    outlier_sigma: float = 3.0
    ray_ratio: float = 0.6

    def __post_init__(self) -> None:
        if self.approach not in APPROACHES:
            raise ValueError(
                f"approach: expected one of {', '.join(APPROACHES)}, got {self.approach!r}"
            )
        _check_range("weight_power", self.weight_power, 0.0, 4.0)
        _check_range("outlier_error_factor", self.outlier_error_factor, 1.0, 100.0)
        _check_range("outlier_min_distance_m", self.outlier_min_distance_m, 0.0, 1.0)
        _check_range("match_threshold_m", self.match_threshold_m, 0.001, 1.0)
        _check_range("timeout_s", self.timeout_s, 0.0, 60.0)
        _check_range("max_age_s", self.max_age_s, 0.0, 1.0)
        _check_range("sensor_timeout_s", self.sensor_timeout_s, 0.05, 10.0)
        _check_range("kalman_q", self.kalman_q, 0.0, 1e6)
        _check_range("outlier_sigma", self.outlier_sigma, 1.0, 100.0)
        _check_range("ray_ratio", self.ray_ratio, 0.05, 1.0)
        if isinstance(self.confirm_frames, bool) or not isinstance(self.confirm_frames, int):
            raise ValueError(f"confirm_frames: expected an integer, got {self.confirm_frames!r}")
        if not 1 <= self.confirm_frames <= 30:
            raise ValueError(f"confirm_frames: expected 1..30, got {self.confirm_frames}")
        if not isinstance(self.kalman, bool):
            raise ValueError(f"kalman: expected true or false, got {self.kalman!r}")

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class FusedMarkers:
    """The fused markers at ``t_ns`` (mesh ns), K of them, sorted by id.

    ids (K,) int64 stable ids; positions (K, 3) m in the world (main sensor) frame;
    errors_cm (K,) fused predicted errors; contributors (K,) how many sensors were fused into
    each; sensors: the sensors that contributed to the frame.
    """

    t_ns: int
    ids: np.ndarray
    positions: np.ndarray
    errors_cm: np.ndarray
    contributors: np.ndarray
    sensors: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.ids)


def check_candidates(
    positions: npt.ArrayLike, errors_cm: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """One sensor frame's candidates as (positions (M, 3) float64 m, errors_cm (M,) float64);
    ValueError naming the field when the shapes disagree, a value is not finite, an error is
    negative or there are more than :data:`MAX_CANDIDATES`."""
    P = np.asarray(positions, dtype=np.float64)
    if P.size == 0:
        P = P.reshape(0, 3)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"positions: expected shape (M, 3), got {P.shape}")
    M = len(P)
    if M > MAX_CANDIDATES:
        raise ValueError(f"positions: at most {MAX_CANDIDATES} candidates, got {M}")
    e = np.asarray(errors_cm, dtype=np.float64).reshape(-1)
    if e.shape != (M,):
        raise ValueError(f"errors_cm: expected shape ({M},), got {e.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("positions: non-finite values")
    if not np.all(np.isfinite(e)) or np.any(e < 0):
        raise ValueError("errors_cm: expected finite values >= 0")
    return P, e


def reject_outliers(V: np.ndarray, E: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """The observations to keep (S, K) of K markers seen by up to S sensors: V (S, K, 3) m,
    E (S, K) predicted errors cm, valid (S, K). Where three or more are valid, the one farthest
    (in its own predicted errors) from the weighted middle of the others is left out when

        |V_i - M_-i| > sigma * sqrt(e_i^2 + e_-i^2),   M_-i = sum_j!=i w_j V_j / sum_j!=i w_j,

    with w_j = e_j^-2 and e_-i = (sum_j!=i w_j)^-1/2 (the rest's combined error): a sensor
    whose marker is off by more than its predicted error says (a covered blob, a corona on
    another surface, a reflection merged into the blob) no longer drags the fused marker.
    One observation per marker and frame at most, so two sensors always remain."""
    keep = valid.copy()
    if V.shape[0] < 3:
        return keep
    e = np.maximum(np.where(valid, E, 1.0), MARKER_ERROR_FLOOR_CM) / 100.0  # m
    w = np.where(valid, e**-2.0, 0.0)  # (S, K)
    Vz = np.where(valid[..., None], V, 0.0)
    total_w = w.sum(0)  # (K,)
    total = np.einsum("sk,skc->kc", w, Vz)  # (K, 3)
    rest_w = total_w[None] - w  # (S, K): the others' weight
    M = (total[None] - w[..., None] * Vz) / np.maximum(rest_w, 1e-300)[..., None]
    d = np.linalg.norm(Vz - M, axis=-1)
    # z = |V_i - M_-i| / sqrt(e_i^2 + e_-i^2)
    z = d / np.sqrt(e * e + 1.0 / np.maximum(rest_w, 1e-300))
    z = np.where(valid & (valid.sum(0) >= 3)[None], z, 0.0)
    worst = np.argmax(z, axis=0)
    cols = np.arange(V.shape[1])
    out = z[worst, cols] > sigma
    keep[worst[out], cols[out]] = False
    return keep


@dataclass
class _Track:
    """One fused marker over time."""

    marker_id: int
    t_ns: int
    position: np.ndarray  # (3,) m, the last output
    velocity: np.ndarray  # (3,) m/s
    kalman: ConstantVelocityKalman | None = None
    hits: int = 0  # fused frames it was seen in
    moving: bool = False  # whether velocity is an estimate yet (a new marker's is unknown)

    def predict(self, t_ns: int) -> np.ndarray:
        """Its position (3,) at t_ns: x + v dt, dt clamped to [-horizon, horizon] s."""
        dt = min(max((t_ns - self.t_ns) / 1e9, -_HORIZON_S), _HORIZON_S)
        return self.position + self.velocity * dt


@dataclass(frozen=True)
class _Frame:
    t_ns: int
    positions: np.ndarray  # (M, 3) camera frame
    errors_cm: np.ndarray  # (M,)


@dataclass
class _Observation:
    sensor_id: str
    t_ns: int
    position: np.ndarray  # (3,) world
    error_cm: float
    centre: np.ndarray  # (3,) world: the observing sensor's optical centre (its T)


@dataclass
class _Group:
    """The observations of one marker in this frame (at most one per sensor)."""

    track: _Track | None
    obs: list[_Observation] = field(default_factory=list)


class MarkerFuser:
    """See the module docstring. One instance per mesh; not thread-safe."""

    def __init__(self, settings: MarkerFusionSettings | None = None):
        self.settings = settings or MarkerFusionSettings()
        self._frames: dict[str, deque[_Frame]] = {}
        self._placements: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._tracks: list[_Track] = []
        self._next_id = 1
        #: candidates dropped near a marker that had one already (see ``_assign``)
        self.dropped = 0

    def configure(self, settings: MarkerFusionSettings) -> None:
        """New settings from the next frame on; markers and their ids stay."""
        if not settings.kalman:
            for t in self._tracks:
                t.kalman = None
        self.settings = settings

    def add_frame(
        self, sensor_id: str, t_ns: int, positions: npt.ArrayLike, errors_cm: npt.ArrayLike
    ) -> None:
        """One sensor's candidates at capture time t_ns (mesh ns): positions (M, 3) m in its
        camera frame, errors_cm (M,); ValueError naming the field when malformed."""
        P, e = check_candidates(positions, errors_cm)
        frames = self._frames.setdefault(sensor_id, deque(maxlen=_FRAMES_KEPT))
        frames.append(_Frame(int(t_ns), P, e))

    def set_registration(self, sensor_id: str, transform: RigidTransform | None) -> None:
        """The sensor's camera -> world transform, or None while it is not registered."""
        if transform is None:
            self._placements.pop(sensor_id, None)
        else:
            self._placements[sensor_id] = (
                np.asarray(transform.rotation, dtype=np.float64),
                np.asarray(transform.translation, dtype=np.float64),
            )

    @property
    def tracked(self) -> int:
        """How many markers are kept (seen now or within the timeout)."""
        return len(self._tracks)

    def fuse(self, t_ns: int) -> FusedMarkers:
        """The fused markers at t_ns (the caller passes its tick time minus the delay)."""
        st = self.settings
        t_ns = int(t_ns)
        keep_ns = int(st.timeout_s * 1e9)
        self._tracks = [t for t in self._tracks if t_ns - t.t_ns <= keep_ns]
        per_sensor = self._observe(t_ns)
        groups = self._assign(per_sensor, t_ns)
        if not groups:
            return self._none(t_ns)
        room = MAX_MARKERS - len(self._tracks)
        fresh = [g for g in groups if g.track is None]
        if len(fresh) > room:  # the nearest-rated candidates first; the rest dropped
            fresh.sort(key=lambda g: min(o.error_cm for o in g.obs))
            cut = {id(g) for g in fresh[max(room, 0) :]}
            self.dropped += sum(len(g.obs) for g in fresh[max(room, 0) :])
            groups = [g for g in groups if id(g) not in cut]
        if not groups:
            return self._none(t_ns)
        for g in groups:
            if g.track is None:
                g.track = _Track(self._next_id, t_ns, g.obs[0].position, np.zeros(3))
                self._next_id += 1
                self._tracks.append(g.track)
        K = len(groups)
        # each marker's velocity, corrected by this frame's own observations where it can be
        tracks = [g.track for g in groups if g.track is not None]  # every group has one now
        measured = [self._velocity(g) for g in groups]
        at_t = [
            self._at(g, t_ns, t.velocity if v is None else v)
            for g, t, v in zip(groups, tracks, measured, strict=True)
        ]
        S = max(len(a) for a in at_t)
        V = np.full((S, K, 3), np.nan)
        E = np.full((S, K), np.inf)
        C = np.zeros((S, K, 3))  # the observing sensor's optical centre in the world
        for k, rows in enumerate(at_t):
            for s, (x, e, centre) in enumerate(rows):
                V[s, k], E[s, k], C[s, k] = x, e, centre
        valid = np.isfinite(E)
        if st.approach != "best":
            valid = reject_outliers(V, E, valid, st.outlier_sigma)
        # the skeletons' error floor (ERROR_FLOOR_CM, 0.5 cm) would give a marker seen at
        # 0.2 cm the weight of one at 0.5: scaled so that markers are floored at 0.1 cm (a
        # common factor of every error cancels in the weights, w_i = e_i^-p / sum e_j^-p)
        scale = ERROR_FLOOR_CM / MARKER_ERROR_FLOOR_CM
        rule = {
            "power": st.weight_power,
            "error_factor": st.outlier_error_factor,
            "min_distance_m": st.outlier_min_distance_m,
        }
        if st.approach != "best" and st.ray_ratio < 1.0:
            keep = kept_vectors(V, E * scale, valid, st.approach, **rule)
            X, fe = fuse_along_rays(V, E, keep, C, st.ray_ratio, MARKER_ERROR_FLOOR_CM)
            n = keep.sum(0)
        else:
            X, fe, n = fuse_vectors(V, E * scale, valid, st.approach, **rule)
            fe = fe / scale
        dt_track = np.array([max((t_ns - t.t_ns) / 1e9, 0.0) for t in tracks])
        if st.kalman:
            kfs = []
            for t, dt in zip(tracks, dt_track, strict=True):
                if t.kalman is None or dt <= 0:
                    t.kalman = ConstantVelocityKalman(q=st.kalman_q)
                kfs.append(t.kalman)
            # r: the fused predicted error as the measurement's sd (m)
            X = ConstantVelocityKalman.update_many(kfs, X[:, None], fe[:, None] / 100.0, dt_track)
            X = X[:, 0]
        for k, t in enumerate(tracks):
            v = measured[k]
            if v is not None:
                # this frame's measurement (simulated rig, seed 2: rigid bodies' orientation
                # error 1.8 -> 1.1 deg, the wand's identification 95 -> 100 %)
                t.velocity, t.moving = v, True
            elif 0 < dt_track[k] <= _HORIZON_S:
                # v = (1 - a) v + a (x - x_last) / dt, a = 0.7: it predicts where the next
                # frames find the marker (a hand moves 6 cm between two frames at 2 m/s: a
                # velocity that lags loses it) and carries an observation only where the
                # sensor has no frame on the other side of t
                step = (X[k] - t.position) / dt_track[k]
                t.velocity = (1 - _VELOCITY_GAIN) * t.velocity + _VELOCITY_GAIN * step
                t.moving = True
            elif dt_track[k] > _HORIZON_S:
                t.velocity, t.moving = np.zeros(3), False
            t.position, t.t_ns = X[k].copy(), t_ns
        for t in tracks:
            t.hits += 1
        gone = self._duplicates(X, tracks)
        if gone.any():
            lost = {id(t) for t, g in zip(tracks, gone, strict=True) if g}
            self._tracks = [t for t in self._tracks if id(t) not in lost]
        ids = np.array([t.marker_id for t in tracks], dtype=np.int64)
        # a marker is output once seen in confirm_frames frames, or by two sensors at once
        shown = (np.array([t.hits >= st.confirm_frames for t in tracks]) | (n >= 2)) & ~gone
        order = np.argsort(ids)
        order = order[shown[order]]
        sensors = tuple(sorted({o.sensor_id for g in groups for o in g.obs}))
        return FusedMarkers(
            t_ns, ids[order], X[order], fe[order], n[order].astype(np.int64), sensors
        )

    # -- the steps --------------------------------------------------------------------------

    @staticmethod
    def _none(t_ns: int) -> FusedMarkers:
        empty = np.zeros(0, np.int64)
        return FusedMarkers(t_ns, empty, np.zeros((0, 3)), np.zeros(0), empty, ())

    @staticmethod
    def _velocity(g: _Group) -> np.ndarray | None:
        """The marker's velocity (3,) m/s in this frame: its track's, corrected by the sensors
        that saw it in two frames (None when none did).

        Each such sensor's own difference, v_s = (x_1 - x_0) / (t_1 - t_0), is free of that
        sensor's bias (a corona on another surface, a covered blob: both frames err alike),
        with variance var_s = (e_0^2 + e_1^2) / (t_1 - t_0)^2 (predicted errors, m). They
        and the track's velocity (a prior of sd ``_VELOCITY_PRIOR_M_S``: how far a swing's
        velocity turns in a frame; none for a new marker, whose velocity is unknown, not 0)
        are combined by inverse variance,

            v = (v_track / var_0 + sum_s v_s / var_s) / (1 / var_0 + sum_s 1 / var_s).

        It follows a fast swing (3-4 m/s at the wand's tip) that the fused positions'
        smoothed differences lag: on the simulated rig, seed 2, observations carried by the
        track's velocity alone were 2-3 cm off."""
        track = g.track
        assert track is not None
        by_sensor: dict[str, list[_Observation]] = {}
        for o in g.obs:
            by_sensor.setdefault(o.sensor_id, []).append(o)
        # a new marker's velocity is unknown, not zero: no prior until it has one
        prior = 1.0 / _VELOCITY_PRIOR_M_S**2 if track.moving else 0.0
        info, total = prior, track.velocity * prior
        for obs in by_sensor.values():
            if len(obs) == 2 and obs[0].t_ns != obs[1].t_ns:
                a, b = sorted(obs, key=lambda o: o.t_ns)
                dt = (b.t_ns - a.t_ns) / 1e9
                e0, e1 = (max(o.error_cm, MARKER_ERROR_FLOOR_CM) / 100.0 for o in (a, b))
                w = dt * dt / (e0 * e0 + e1 * e1)  # 1 / var_s
                total = total + w * (b.position - a.position) / dt
                info += w
        return total / info if info > prior else None

    @staticmethod
    def _at(
        g: _Group, t_ns: int, velocity: np.ndarray
    ) -> list[tuple[np.ndarray, float, np.ndarray]]:
        """Per sensor, the group's observation at t_ns: (position (3,) m, error cm, the
        sensor's optical centre (3,) m). A sensor seen in its frames before and after t_ns is
        interpolated between them, x = x0 + (x1 - x0) (t - t0) / (t1 - t0), rated by the
        worse of the two; one seen in one frame is carried along ``velocity`` (3,) m/s,
        x + v (t - t_capture)."""
        by_sensor: dict[str, list[_Observation]] = {}
        for o in g.obs:
            by_sensor.setdefault(o.sensor_id, []).append(o)
        out = []
        for obs in by_sensor.values():
            if len(obs) == 2 and obs[0].t_ns != obs[1].t_ns:
                a, b = sorted(obs, key=lambda o: o.t_ns)
                w = (t_ns - a.t_ns) / (b.t_ns - a.t_ns)
                x = a.position + (b.position - a.position) * w
                out.append((x, max(a.error_cm, b.error_cm), a.centre))
                continue
            o = min(obs, key=lambda o: abs(o.t_ns - t_ns))
            dt = min(max((t_ns - o.t_ns) / 1e9, -_HORIZON_S), _HORIZON_S)
            out.append((o.position + velocity * dt, o.error_cm, o.centre))
        return out

    def _duplicates(self, X: np.ndarray, tracks: list[_Track]) -> np.ndarray:
        """(K,) which fused markers X (K, 3) m are another's duplicate: two nearer than the
        match threshold are one marker under two ids (a new marker made while its track had
        lost it, both then fed by different sensors); the one seen in more frames (then the
        older id) keeps it, the other is forgotten. No new marker is made that near a kept
        one (:meth:`_assign`), so two real markers are never merged this way unless they
        come that close, where no sensor tells them apart either."""
        K = len(X)
        gone = np.zeros(K, dtype=bool)
        if K < 2:
            return gone
        D = np.linalg.norm(X[:, None] - X[None], axis=-1)
        near = self.settings.match_threshold_m > D
        a, b = np.nonzero(np.triu(near, 1))
        for i, j in sorted(zip(a.tolist(), b.tolist(), strict=True), key=lambda p: D[p]):
            if gone[i] or gone[j]:
                continue
            ti, tj = tracks[i], tracks[j]
            keep_i = (ti.hits, -ti.marker_id) >= (tj.hits, -tj.marker_id)
            gone[j if keep_i else i] = True
        return gone

    def _frames_around(self, sensor: str, t_ns: int) -> list[_Frame]:
        """The sensor's frames to read at t_ns: the newest at or before it and the oldest after
        it (both within ``max_age_s``), or the one of them there is."""
        max_age = int(self.settings.max_age_s * 1e9)
        frames = [f for f in self._frames[sensor] if abs(f.t_ns - t_ns) <= max_age]
        before = [f for f in frames if f.t_ns <= t_ns]
        after = [f for f in frames if f.t_ns > t_ns]
        out = []
        if before:
            out.append(max(before, key=lambda f: f.t_ns))
        if after:
            out.append(min(after, key=lambda f: f.t_ns))
        return out

    def _observe(self, t_ns: int) -> list[list[_Observation]]:
        """Per placed, active sensor, its frames around t_ns (see :meth:`_frames_around`), in
        the world: one list of observations per frame."""
        st = self.settings
        timeout = int(st.sensor_timeout_s * 1e9)
        active = sorted(s for s, fr in self._frames.items() if fr and t_ns - fr[-1].t_ns <= timeout)
        placements = self._placements
        if not placements and active:
            # nothing registered yet: the first active sensor's camera stands for the world
            placements = {active[0]: (np.eye(3), np.zeros(3))}
        out = []
        for sensor in active:
            place = placements.get(sensor)
            if place is None:
                continue
            R, T = place
            for frame in self._frames_around(sensor, t_ns):
                if not len(frame.positions):
                    continue
                # p_world = R p_cam + T
                W = frame.positions @ R.T + T
                out.append(
                    [
                        _Observation(sensor, frame.t_ns, W[m], float(frame.errors_cm[m]), T)
                        for m in range(len(W))
                    ]
                )
        return out

    def _gate(self, track: _Track, t_ns: int, t_obs_ns: int) -> float:
        """How far from its prediction a marker may be found: the threshold, widened while
        it is unseen (re-acquisition after an occlusion) and by a share of the way it moves
        between its last fused time and the observation's (a fast hand's path bends)."""
        unseen_s = min(max((t_ns - track.t_ns) / 1e9, 0.0), 1.0)
        ahead_s = min(abs(t_obs_ns - track.t_ns) / 1e9, _HORIZON_S)
        moving = _SPEED_GATE * float(np.linalg.norm(track.velocity)) * ahead_s
        return self.settings.match_threshold_m + unseen_s * _REACQUIRE_M_S + moving

    def _assign(self, per_sensor: list[list[_Observation]], t_ns: int) -> list[_Group]:
        """Observations to the markers kept (per sensor, an assignment), the rest grouped into
        new markers across sensors."""
        thr = self.settings.match_threshold_m
        by_track = [_Group(t) for t in self._tracks]
        new: list[_Group] = []
        for obs in per_sensor:
            # a candidate rated as poor may lie further off: widen by 2 x its error (m)
            slack = np.array([2.0 * o.error_cm / 100.0 for o in obs])
            P = np.stack([o.position for o in obs])
            left = list(range(len(obs)))
            if by_track:
                pred = np.stack([g.track.predict(obs[0].t_ns) for g in by_track if g.track])
                t_obs = obs[0].t_ns
                gate = np.array([self._gate(g.track, t_ns, t_obs) for g in by_track if g.track])
                D = np.linalg.norm(P[:, None] - pred[None], axis=-1)
                C = np.where(gate[None] + slack[:, None] >= D, D, _FAR)
                rows, cols = linear_sum_assignment(C)
                taken, found = set(), np.zeros(len(by_track), dtype=bool)
                for r, c in zip(rows, cols, strict=True):
                    if C[r, c] < _FAR:
                        by_track[c].obs.append(obs[r])
                        taken.add(int(r))
                        found[c] = True
                # a candidate left near a marker this frame did not find (within twice its
                # gate) is that marker seen badly, or a reflection beside it; one left within
                # the threshold of a candidate this frame gave a marker, a reflection or a
                # split blob beside it: dropped, never a new marker that would compete with
                # the real one for its id. Farther from a marker it found, it is another
                # marker (a frame sees a marker once): the sibling of a fast body's marker
                # lies within that marker's widened gate (simulated rig, seed 1: the tool at
                # 3 m/s, its other markers dropped for as long as one was tracked)
                near = ((2.0 * (gate[None] + slack[:, None]) >= D) & ~found[None]).any(1)
                mine = [int(r) for r in taken]
                if mine:
                    Dc = np.linalg.norm(P[:, None] - P[mine][None], axis=-1)
                    near |= (thr + slack[:, None] >= Dc).any(1)
                self.dropped += int(sum(1 for m in left if m not in taken and near[m]))
                left = [m for m in left if m not in taken and not near[m]]
            if left and new:
                # grouped with the new markers other sensors found this frame
                firsts = np.stack([g.obs[0].position for g in new])
                D = np.linalg.norm(P[left][:, None] - firsts[None], axis=-1)
                lim = thr + slack[left][:, None]
                C = np.where(lim >= D, D, _FAR)
                rows, cols = linear_sum_assignment(C)
                taken = set()
                for r, c in zip(rows, cols, strict=True):
                    if C[r, c] < _FAR:
                        new[c].obs.append(obs[left[r]])
                        taken.add(left[r])
                left = [m for m in left if m not in taken]
            new.extend(_Group(None, [obs[m]]) for m in left)
        return [g for g in by_track if g.obs] + new
