"""The registrar's core: every sensor's transform to the main sensor, from skeletons over time.

Per frame (paper, "Extrinsic Registration"): for each pair of sensors that see the same user at
the same instant, the relative-skeleton filter keeps the joints both agree on and adds their
absolute positions, weighted by the inverse of their predicted error variance, to the pair's
point cloud. Every ``solve_interval_s`` each pair's cloud is solved (a simplified ICP with
known correspondences) and every sensor's transform to the main sensor is composed along the
best path of solved pairs (chaining, so a sensor that shares no space with the main sensor is
registered through its neighbours).

No I/O and no clock: callers pass mesh times; the service and the offline evaluator drive the
same object. Commands (reset, set, main, freeze, unfreeze) and a JSON-able snapshot for
persistence are methods.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from fusionkit.camera_model import KINECT_V2_DEPTH_BIAS_M
from fusionkit.frames import BodyFrame, body_arrays
from fusionkit.geometry import RigidTransform, rotation_angle_deg
from fusionkit.registration.cloud import PairCloud
from fusionkit.registration.pairing import (
    Observation,
    interpolate,
    match_pose,
    match_position,
    match_single,
)
from fusionkit.registration.relative import bone_weights, relative_skeleton_filter
from fusionkit.registration.solve import (
    Diversity,
    PairSolution,
    correct_depth,
    inliers,
    refine_jointly,
    residuals,
    solve_pair,
)
from fusionkit.skeleton import JOINT_COUNT, MIRROR, TrackingState

__all__ = [
    "STATUSES",
    "USER_MODES",
    "MARKER_JOINT",
    "RegistrarSettings",
    "SensorRegistration",
    "PairStats",
    "Registrar",
    "CommandError",
]

STATUSES = ("unregistered", "converging", "registered", "stale")
USER_MODES = ("single", "pose")
#: How the joints' depth bias is handled (see solve.solve_pair): corrected by the camera
#: model's prior; estimated per pair and pooled with the prior by inverse variance (all
#: sensors are the same camera model); estimated per pair; or not corrected.
DEPTH_BIAS_MODES = ("prior", "pooled", "per-pair", "off")
# The depth-bias prior is the camera model's (fusionkit.camera_model); 30 s of one user rarely
# determine it to better than 1-2 cm (docs/registration.md), so the data refine it only when
# they are informative.
#: Joint id under which marker observations enter a pair cloud.
MARKER_JOINT = JOINT_COUNT
_NO_DIVERSITY = Diversity((0.0, 0.0, 0.0), 0, True)
_MAIN_DIVERSITY = Diversity((0.0, 0.0, 0.0), 0, False)  # the world itself: nothing to constrain
POOR_DIVERSITY_NOTE = (
    "poor pose diversity: the user stood still or stayed in one place, which constrains the "
    "rotation poorly; walk around the whole area"
)


STALE_NOTE = (
    "stale: new samples no longer fit this registration (was the sensor moved?); "
    "re-registering from new data"
)


class CommandError(ValueError):
    """A command the registrar refuses; the message says why."""


@dataclass(frozen=True)
class RegistrarSettings:
    """Tuning of the registrar (defaults from the paper where it gives them).

    main_sensor: the sensor defining the world frame (None: the first one heard).
    user_mode: "single" (a sensor seeing several skeletons is ignored while its pair is
    unregistered) or "pose" (skeletons matched by bone lengths and pose; multi-user).
    max_translation_m, min_bones, max_bone_residual_m: the relative-skeleton filter.
    solve_interval_s: how often clouds are solved. min_samples: pairs before a first solve.
    registered_samples, max_rms_m, stable_deg, stable_m: a pair counts as registered when its
    cloud has that many inliers, that RMS residual, a good diversity, and its last two solves
    differ by less than stable_deg and stable_m. publish_deg / publish_m: a change smaller
    than this is not published. max_gap_s: bracketing frames farther apart are not
    interpolated. match_distance_m: root distance for matching users of a registered pair.
    stale_residual_m, stale_window_s: a registered pair whose new samples lie farther apart
    than this (median) for the whole window is stale (a sensor was moved); its cloud restarts.
    depth_bias: one of DEPTH_BIAS_MODES; depth_bias_prior_m / _sd_m: the camera model's bias
    per joint group and its uncertainty. Estimating it from the data needs care: a pair of
    sensors facing each other cannot tell a depth bias from a translation, a pair at an
    angle can, but on 30 s of one user the estimate is poor (docs/registration.md), hence
    the default "prior".
    joint_refinement: after chaining, refine every registered sensor over all registered
    pairs at once (solve.refine_jointly) rather than along its one path.
    """

    main_sensor: str | None = None
    user_mode: str = "single"
    max_translation_m: float = 0.02
    min_bones: int = 8
    max_bone_residual_m: float | None = 0.08
    solve_interval_s: float = 1.0
    min_samples: int = 300
    registered_samples: int = 1500
    max_rms_m: float = 0.08
    stable_deg: float = 0.5
    stable_m: float = 0.01
    publish_deg: float = 0.05
    publish_m: float = 0.002
    max_gap_s: float = 0.07
    match_distance_m: float = 0.3
    pose_bone_tolerance_m: float = 0.03
    stale_residual_m: float = 0.15
    stale_window_s: float = 3.0
    hop_penalty_m: float = 0.01
    cloud_capacity: int = 40_000
    cloud_cell_m: float = 0.2
    cloud_per_cell: int = 6
    marker_error_cm: float = 0.5
    depth_bias: str = "prior"
    depth_bias_prior_m: tuple[float, float, float] = KINECT_V2_DEPTH_BIAS_M
    depth_bias_prior_sd_m: tuple[float, float, float] = (0.005, 0.005, 0.005)
    joint_refinement: bool = True

    def __post_init__(self) -> None:
        if self.user_mode not in USER_MODES:
            raise ValueError(f"user_mode: expected one of {USER_MODES}, got {self.user_mode!r}")
        if self.depth_bias not in DEPTH_BIAS_MODES:
            raise ValueError(
                f"depth_bias: expected one of {DEPTH_BIAS_MODES}, got {self.depth_bias!r}"
            )
        for name in ("max_translation_m", "solve_interval_s", "max_gap_s", "max_rms_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if self.min_bones < 3:
            raise ValueError(f"min_bones: must be >= 3, got {self.min_bones}")
        if self.min_samples < 3 or self.registered_samples < self.min_samples:
            raise ValueError("min_samples must be >= 3 and registered_samples >= min_samples")


@dataclass(frozen=True)
class SensorRegistration:
    """One sensor's registration: ``transform`` maps its camera frame to the main sensor's.

    status: unregistered | converging | registered | stale. source: main | skeleton | marker
    | manual | restored | none. path: sensor ids from this sensor to the main sensor.
    rms_cm / samples / diversity: of the pair that links it on its path (its first hop).
    revision: increments with every published change; t_updated_ns: mesh time of it.
    """

    sensor_id: str
    main_sensor: str
    status: str = "unregistered"
    transform: RigidTransform | None = None
    source: str = "none"
    path: tuple[str, ...] = ()
    rms_cm: float | None = None
    samples: int = 0
    diversity: Diversity = _NO_DIVERSITY
    frozen: bool = False
    revision: int = 0
    t_updated_ns: int | None = None
    notes: tuple[str, ...] = ()


@dataclass
class PairStats:
    """Counters of one sensor pair (for stats and tests)."""

    compared: int = 0  # user matches put through the relative-skeleton filter
    accepted: int = 0  # ... that passed and fed the cloud
    ignored_multi_user: int = 0  # frames ignored: single-user mode and several skeletons
    mirrored: int = 0  # matches left out: one skeleton mirrored relative to the other
    solves: int = 0


@dataclass
class _Pair:
    """Sensor pair ``(a, b)``, a < b: the cloud maps b's camera (source) to a's (target)."""

    a: str
    b: str
    cloud: PairCloud
    solution: PairSolution | None = None
    settled: bool = False
    stale: bool = False
    recent: deque = field(default_factory=deque)  # (t_ns, median residual m) when registered
    stats: PairStats = field(default_factory=PairStats)
    markers: int = 0  # marker pairs in the cloud (approximate: those added)
    link: tuple | None = None  # (P, Q, w): the last solve's depth-corrected inliers

    @property
    def registered(self) -> bool:
        return self.solution is not None and self.settled and not self.stale


def _quat_delta(a: RigidTransform, b: RigidTransform) -> tuple[float, float]:
    return rotation_angle_deg(a.rotation, b.rotation), float(
        np.linalg.norm(a.translation - b.translation)
    )


class Registrar:
    """Skeleton-based extrinsic registration of a set of sensors (see the module doc)."""

    def __init__(self, settings: RegistrarSettings | None = None):
        self.settings = settings or RegistrarSettings()
        self.main_sensor: str | None = self.settings.main_sensor
        self.user_mode = self.settings.user_mode
        self.frozen = False
        self._history: dict[str, deque[Observation]] = {}
        self._marker_history: dict[str, deque[Observation]] = {}
        self._pairs: dict[tuple[str, str], _Pair] = {}
        # Transforms not derived from pair clouds: set by hand, frozen, or restored from disk.
        self._fixed: dict[str, SensorRegistration] = {}
        self._restored: dict[str, SensorRegistration] = {}
        self._current: dict[str, SensorRegistration] = {}
        self._last_solve_ns: int | None = None
        if self.main_sensor is not None:
            self._see(self.main_sensor)
        #: The depth bias (m) of trunk, girdle and limb joints in use (see RegistrarSettings).
        self.depth_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.frames = 0
        self.out_of_order = 0

    # -- sensors and pairs ------------------------------------------------------------------

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(sorted(self._current))

    def _see(self, sensor: str) -> None:
        if sensor in self._current:
            return
        if self.main_sensor is None:
            self.main_sensor = sensor
        self._history[sensor] = deque(maxlen=8)
        self._marker_history[sensor] = deque(maxlen=8)
        self._current[sensor] = self._describe(sensor)

    def _pair(self, s: str, o: str) -> tuple[_Pair, bool]:
        """The pair of s and o, and whether s is its source (b)."""
        a, b = (s, o) if s < o else (o, s)
        pair = self._pairs.get((a, b))
        if pair is None:
            st = self.settings
            cloud = PairCloud(st.cloud_capacity, st.cloud_cell_m, st.cloud_per_cell)
            pair = self._pairs[(a, b)] = _Pair(a, b, cloud)
        return pair, s == b

    def pair_stats(self, s: str, o: str) -> PairStats:
        return self._pair(s, o)[0].stats

    def pair_solution(self, s: str, o: str) -> PairSolution | None:
        """The latest solution of a pair, mapping the larger id's camera to the smaller's."""
        return self._pair(s, o)[0].solution

    def _pair_transform(self, pair: _Pair) -> RigidTransform | None:
        """b2a for matching and stale checks: the pair's own settled solution, else one derived
        from restored or fixed transforms of both ends."""
        if pair.registered:
            return pair.solution.transform
        if pair.stale:
            return None
        ta, tb = self._anchor(pair.a), self._anchor(pair.b)
        if ta is None or tb is None:
            return None
        return replace(ta.inverse().compose(tb), source=pair.b, target=pair.a)

    def _anchor(self, sensor: str) -> RigidTransform | None:
        """sensor2main when it does not come from the clouds (main, fixed or restored)."""
        if sensor == self.main_sensor:
            return RigidTransform.identity(sensor, "main")
        reg = self._fixed.get(sensor) or self._restored.get(sensor)
        if reg is None or reg.transform is None:
            return None
        return replace(reg.transform, source=sensor, target="main")

    # -- input ------------------------------------------------------------------------------

    def add_frame(
        self,
        sensor: str,
        t_ns: int,
        ids: np.ndarray,
        positions: np.ndarray,
        states: np.ndarray,
        errors_cm: np.ndarray,
    ) -> None:
        """One rated body frame: ids (B,), positions (B, 25, 3) m camera frame, states (B, 25),
        errors_cm (B, 25) predicted errors; t_ns its capture time on the mesh clock."""
        obs = Observation(
            int(t_ns),
            np.asarray(ids, dtype=np.int64).reshape(-1),
            np.asarray(positions, dtype=np.float64).reshape(-1, JOINT_COUNT, 3),
            np.asarray(states, dtype=np.int8).reshape(-1, JOINT_COUNT),
            np.asarray(errors_cm, dtype=np.float64).reshape(-1, JOINT_COUNT),
        )
        self._see(sensor)
        self.frames += 1
        self._ingest(sensor, obs, self._history, self._compare_skeletons)

    def add_body_frame(
        self, frame: BodyFrame, errors_cm: np.ndarray, t_ns: int | None = None
    ) -> None:
        """A rated frame; ``t_ns`` its mesh capture time (default ``frame.t_capture_ns``)."""
        t = frame.t_capture_ns if t_ns is None else t_ns
        ids, positions, states, _ = body_arrays(frame)
        self.add_frame(frame.sensor_id, t, ids, positions, states, errors_cm)

    def add_markers(self, sensor: str, t_ns: int, positions: np.ndarray) -> None:
        """One marker frame: positions (M, 3) m camera frame. Only a frame with exactly one
        marker is used (correspondence of several markers needs a registration)."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        one = len(p) == 1
        obs = Observation(
            int(t_ns),
            np.zeros(int(one), dtype=np.int64),
            p[:1].reshape(-1, 1, 3) if one else np.zeros((0, 1, 3)),
            np.full((int(one), 1), int(TrackingState.Tracked), dtype=np.int8),
            np.full((int(one), 1), self.settings.marker_error_cm),
        )
        self._see(sensor)
        self._ingest(sensor, obs, self._marker_history, self._compare_markers)

    def _ingest(self, sensor, obs: Observation, history: dict, compare) -> None:
        mine = history[sensor]
        if mine and obs.t_ns <= mine[-1].t_ns:
            self.out_of_order += 1
            return
        prev = mine[-1] if mine else None
        gap = self.settings.max_gap_s * 1e9
        if prev is not None and obs.t_ns - prev.t_ns <= gap:
            for other, theirs in history.items():
                if other == sensor:
                    continue
                for f in theirs:
                    if prev.t_ns < f.t_ns <= obs.t_ns:
                        compare(sensor, interpolate(prev, obs, f.t_ns), other, f)
        mine.append(obs)

    def _orient(self, s: str, obs_s: Observation, o: str, obs_o: Observation):
        pair, s_is_source = self._pair(s, o)
        src, dst = (obs_s, obs_o) if s_is_source else (obs_o, obs_s)
        return pair, src, dst

    def _compare_skeletons(self, s: str, obs_s: Observation, o: str, obs_o: Observation):
        if not len(obs_s) or not len(obs_o):
            return
        pair, src, dst = self._orient(s, obs_s, o, obs_o)
        st = self.settings
        known = self._pair_transform(pair)
        tracked = int(TrackingState.Tracked)
        results = {}

        def filtered(i: int, j: int):
            if (i, j) not in results:
                usable = (src.states[i] >= tracked) & (dst.states[j] >= tracked)
                results[(i, j)] = relative_skeleton_filter(
                    src.positions[i],
                    dst.positions[j],
                    usable,
                    bone_weights(src.errors_cm[i], dst.errors_cm[j]),
                    max_translation_m=st.max_translation_m,
                    min_bones=st.min_bones,
                    max_bone_residual_m=st.max_bone_residual_m,
                )
            return results[(i, j)]

        if known is not None:
            matches = match_position(src, dst, known, max_distance_m=st.match_distance_m)
            if not matches and pair.registered:
                # One user each, but not where the registration puts them: compare the poses
                # anyway, so that a sensor that was moved shows up (see _watch_stale).
                matches = match_single(src, dst)
        elif self.user_mode == "pose":
            matches = match_pose(
                src,
                dst,
                lambda i, j: filtered(i, j).translation_m,
                bone_tolerance_m=st.pose_bone_tolerance_m,
                max_translation_m=st.max_translation_m,
            )
        else:
            matches = match_single(src, dst)
            if not matches:
                pair.stats.ignored_multi_user += 1
        for i, j in matches:
            pair.stats.compared += 1
            res = filtered(i, j)
            if not res.passed:
                continue
            if self._mirrored(src, dst, i, j, res):
                pair.stats.mirrored += 1
                continue
            keep = res.joints
            e_s, e_d = src.errors_cm[i][keep], dst.errors_cm[j][keep]
            w = 1.0 / (np.maximum(e_s, 0.5) ** 2 + np.maximum(e_d, 0.5) ** 2)
            self._feed(
                pair,
                src.positions[i][keep],
                dst.positions[j][keep],
                w,
                np.flatnonzero(keep),
                obs_o.t_ns,
                known,
            )
            pair.stats.accepted += 1

    def _mirrored(self, src: Observation, dst: Observation, i: int, j: int, res) -> bool:
        """Whether one of the two skeletons is left-right mirrored relative to the other.

        The SDK reports a user who faces away from a sensor mirrored (it assumes a frontal
        user); against a sensor that sees them frontally the two disagree on every lateral
        joint, and in a symmetric pose the relative-skeleton filter can let that through. When
        swapping one skeleton's left and right labels fits clearly better, the frame is not
        used.
        """
        st = self.settings
        tracked = int(TrackingState.Tracked)
        swapped = src.positions[i][MIRROR]
        usable = (src.states[i][MIRROR] >= tracked) & (dst.states[j] >= tracked)
        alt = relative_skeleton_filter(
            swapped,
            dst.positions[j],
            usable,
            bone_weights(src.errors_cm[i][MIRROR], dst.errors_cm[j]),
            max_translation_m=st.max_translation_m,
            min_bones=st.min_bones,
            max_bone_residual_m=st.max_bone_residual_m,
        )
        return alt.passed and int(alt.joints.sum()) > int(res.joints.sum()) + 2

    def _compare_markers(self, s: str, obs_s: Observation, o: str, obs_o: Observation):
        if len(obs_s) != 1 or len(obs_o) != 1:
            return
        pair, src, dst = self._orient(s, obs_s, o, obs_o)
        e = self.settings.marker_error_cm
        self._feed(
            pair,
            src.positions[0],
            dst.positions[0],
            np.array([1.0 / (2 * e * e)]),
            np.array([MARKER_JOINT]),
            obs_o.t_ns,
            self._pair_transform(pair),
        )
        pair.markers += 1

    def _feed(self, pair: _Pair, p, q, w, joints, t_ns: int, known: RigidTransform | None):
        if known is not None and pair.registered:
            self._watch_stale(
                pair, float(np.median(np.linalg.norm(known.apply(p) - q, axis=1))), t_ns
            )
        pair.cloud.add(p, q, w, joints, t_ns)

    def _watch_stale(self, pair: _Pair, median_m: float, t_ns: int) -> None:
        """Flag a registered pair stale when its new samples disagree for a whole window."""
        st = self.settings
        pair.recent.append((t_ns, median_m))
        window = st.stale_window_s * 1e9
        while pair.recent and pair.recent[0][0] < t_ns - window:
            pair.recent.popleft()
        span = pair.recent[-1][0] - pair.recent[0][0]
        if span >= 0.8 * window and min(m for _, m in pair.recent) > st.stale_residual_m:
            pair.stale, pair.settled = True, False
            pair.cloud.clear()
            pair.recent.clear()

    # -- the periodic solve -----------------------------------------------------------------

    def due(self, t_ns: int) -> bool:
        """Whether ``solve_interval_s`` has passed since the last solve."""
        last = self._last_solve_ns
        return last is None or t_ns - last >= self.settings.solve_interval_s * 1e9

    def solve(self, t_ns: int) -> list[str]:
        """Solve every pair with enough samples, recompose every sensor's registration, and
        return the sensors whose published registration changed."""
        self._last_solve_ns = int(t_ns)
        st = self.settings
        ready = [p for p in self._pairs.values() if len(p.cloud) >= st.min_samples]
        clouds = {id(p): p.cloud.arrays() for p in ready}
        times = {id(p): p.cloud.times() for p in ready}
        mode = {
            "prior": tuple(st.depth_bias_prior_m),
            "pooled": "estimate",
            "per-pair": "estimate",
            "off": "off",
        }[st.depth_bias]
        if st.depth_bias == "prior":
            self.depth_bias_m = tuple(st.depth_bias_prior_m)
        estimates = {}
        for pair in ready:
            initial = None if pair.stale else (pair.solution.transform if pair.solution else None)
            try:
                estimates[id(pair)] = solve_pair(
                    *clouds[id(pair)],
                    initial=initial,
                    source=pair.b,
                    target=pair.a,
                    depth_bias=mode,
                    t_ns=times[id(pair)],
                )
            except ValueError:
                continue
        if st.depth_bias == "pooled" and estimates:
            self.depth_bias_m = self._pool(estimates.values())
            for pair in ready:
                if id(pair) in estimates:
                    estimates[id(pair)] = solve_pair(
                        *clouds[id(pair)],
                        initial=estimates[id(pair)].transform,
                        source=pair.b,
                        target=pair.a,
                        depth_bias=self.depth_bias_m,
                    )
        for pair in ready:
            sol = estimates.get(id(pair))
            if sol is None:
                continue
            P, Q, w, joints = clouds[id(pair)]
            P, Q = (
                correct_depth(P, joints, sol.depth_bias_m),
                correct_depth(Q, joints, sol.depth_bias_m),
            )
            keep = inliers(residuals(sol.transform.rotation, sol.transform.translation, P, Q), w)
            pair.link = (P[keep], Q[keep], w[keep])
            pair.stats.solves += 1
            prev, pair.solution = pair.solution, sol
            if prev is None:
                pair.settled = False
            elif not pair.settled:  # once settled a pair stays so until stale or reset
                d_deg, d_m = _quat_delta(prev.transform, sol.transform)
                pair.settled = (
                    d_deg < st.stable_deg
                    and d_m < st.stable_m
                    and sol.inliers >= st.registered_samples
                    and sol.rms_m <= st.max_rms_m
                    and not sol.diversity.poor
                )
            if pair.settled:
                pair.stale = False
        return self._recompose(int(t_ns))

    def _pool(self, solutions) -> tuple[float, float, float]:
        """Inverse-variance mean of the pairs' depth-bias estimates and the prior, per group."""
        st = self.settings
        beta = np.array([st.depth_bias_prior_m, *[s.depth_bias_m for s in solutions]])
        var = np.array(
            [np.square(st.depth_bias_prior_sd_m), *[s.depth_bias_var for s in solutions]]
        )
        w = np.where(np.isfinite(var), 1.0 / var, 0.0)
        pooled = (w * beta).sum(axis=0) / w.sum(axis=0)
        return tuple(float(b) for b in pooled)

    def _edge_cost(self, pair: _Pair) -> float:
        sol = pair.solution
        cost = sol.rms_m + self.settings.hop_penalty_m
        return cost if pair.registered else cost + 1.0  # any registered path beats these

    def _recompose(self, t_ns: int) -> list[str]:
        """Each sensor's transform along the cheapest path of solved pairs to the main sensor."""
        changed = []
        names = self.sensors
        if self.main_sensor is None or self.main_sensor not in self._current:
            return changed
        index = {s: k for k, s in enumerate(names)}
        rows, cols, costs = [], [], []
        for pair in self._pairs.values():
            if pair.solution is None or pair.a not in index or pair.b not in index:
                continue
            c = self._edge_cost(pair)
            rows += [index[pair.a], index[pair.b]]
            cols += [index[pair.b], index[pair.a]]
            costs += [c, c]
        graph = csr_matrix((costs, (rows, cols)), shape=(len(names), len(names)))
        _, pred = dijkstra(graph, indices=index[self.main_sensor], return_predecessors=True)
        composed = {s: self._compose(s, names, index, pred) for s in names}
        if self.settings.joint_refinement:
            composed = self._refine(composed)
        for s in names:
            new = composed[s]
            old = self._current[s]
            if self._differs(old, new):
                new = replace(new, revision=old.revision + 1, t_updated_ns=t_ns)
                changed.append(s)
            else:
                new = replace(new, revision=old.revision, t_updated_ns=old.t_updated_ns)
                if old.transform is not None and new.transform is not None:
                    new = replace(new, transform=old.transform)  # unpublished drift stays out
            self._current[s] = new
        return changed

    def _refine(self, composed: dict[str, SensorRegistration]) -> dict[str, SensorRegistration]:
        """Refine the chained transforms of registered sensors over every registered pair."""
        links = [
            (p.a, p.b, *p.link) for p in self._pairs.values() if p.registered and p.link is not None
        ]
        movable = {
            s
            for s, r in composed.items()
            if r.status == "registered"
            and r.source != "main"
            and s not in self._fixed
            and r.source in ("skeleton", "marker")
        }
        if not links or not movable:
            return composed
        anchors = {
            s
            for s, r in composed.items()
            if r.transform is not None
            and s not in movable
            and (s == self.main_sensor or s in self._fixed)
        }
        initial = {s: composed[s].transform for s in movable | anchors}
        refined = refine_jointly(links, initial, anchors)
        out = dict(composed)
        for s in movable:
            out[s] = replace(
                composed[s], transform=replace(refined[s], source=s, target=self.main_sensor)
            )
        return out

    def _path(self, s: str, names, index, pred) -> list[str]:
        path, k = [s], index[s]
        while pred[k] >= 0:
            k = int(pred[k])
            path.append(names[k])
        return path if path[-1] == self.main_sensor else []

    def _compose(self, s: str, names, index, pred) -> SensorRegistration:
        main = self.main_sensor
        if s == main:
            return SensorRegistration(
                s,
                main,
                "registered",
                RigidTransform.identity(s, main),
                "main",
                (main,),
                diversity=_MAIN_DIVERSITY,
            )
        if s in self._fixed:
            return replace(self._fixed[s], main_sensor=main)
        path = self._path(s, names, index, pred)
        restored = self._restored.get(s)
        if not path:
            if restored is not None:
                return restored
            reg = self._describe(s)
            if any(p.stale for p in self._pairs.values() if s in (p.a, p.b)):
                reg = replace(reg, notes=(*reg.notes, STALE_NOTE))
            return reg
        # Walk from s towards the main sensor, stopping early at a fixed (manual/frozen) sensor.
        T = RigidTransform.identity(s, s)
        hops = list(zip(path[:-1], path[1:], strict=True))
        statuses, sources = [], []
        for here, there in hops:
            pair, here_is_source = self._pair(here, there)
            edge = pair.solution.transform
            edge = edge if here_is_source else edge.inverse()
            T = replace(edge, source=here, target=there).compose(T)
            statuses.append(
                "stale" if pair.stale else "registered" if pair.registered else "converging"
            )
            sources.append("marker" if pair.markers * 2 > pair.solution.inliers else "skeleton")
            if there in self._fixed:
                T = replace(self._fixed[there].transform, source=there, target=main).compose(T)
                break
        first, _ = self._pair(path[0], path[1])
        sol = first.solution
        if "stale" in statuses:
            status = "stale"
        elif all(x == "registered" for x in statuses):
            status = "registered"
        else:
            status = "converging"
        if status == "converging" and restored is not None:
            return restored  # a restored registration stands until the data confirm a new one
        notes = (POOR_DIVERSITY_NOTE,) if sol.diversity.poor else ()
        if status == "stale":
            notes = (*notes, STALE_NOTE)
        return SensorRegistration(
            sensor_id=s,
            main_sensor=main,
            status=status,
            transform=replace(T, source=s, target=main),
            source=sources[0],
            path=tuple(path),
            rms_cm=round(sol.rms_m * 100, 3),
            samples=sol.inliers,
            diversity=sol.diversity,
            frozen=False,
            notes=notes,
        )

    def _describe(self, s: str) -> SensorRegistration:
        main = self.main_sensor or s
        if s == main:
            return SensorRegistration(
                s,
                main,
                "registered",
                RigidTransform.identity(s, main),
                "main",
                (main,),
                diversity=_MAIN_DIVERSITY,
            )
        pairs = [p for p in self._pairs.values() if s in (p.a, p.b)]
        best = max(pairs, key=lambda p: len(p.cloud), default=None)
        notes = ()
        if best is not None and best.solution is not None and best.solution.diversity.poor:
            notes = (POOR_DIVERSITY_NOTE,)
        return SensorRegistration(
            s, main, "unregistered", samples=len(best.cloud) if best else 0, notes=notes
        )

    def _differs(self, old: SensorRegistration, new: SensorRegistration) -> bool:
        st = self.settings
        if (old.status, old.source, old.path, old.frozen, old.main_sensor, old.notes) != (
            new.status,
            new.source,
            new.path,
            new.frozen,
            new.main_sensor,
            new.notes,
        ):
            return True
        if (old.transform is None) != (new.transform is None):
            return True
        if old.transform is None:
            return False
        d_deg, d_m = _quat_delta(old.transform, new.transform)
        return d_deg >= st.publish_deg or d_m >= st.publish_m

    # -- output -----------------------------------------------------------------------------

    def registration(self, sensor: str) -> SensorRegistration:
        """The current registration of ``sensor`` (KeyError if never heard of)."""
        return self._current[sensor]

    def registrations(self) -> dict[str, SensorRegistration]:
        return dict(sorted(self._current.items()))

    # -- commands ---------------------------------------------------------------------------

    def _known(self, sensor: str) -> None:
        if sensor not in self._current:
            raise CommandError(
                f"sensor {sensor!r} is unknown to the registrar; known: {list(self.sensors)}"
            )

    def reset(self, sensor: str | None, t_ns: int) -> list[str]:
        """Forget the registration of ``sensor`` (None: of every sensor) and its clouds."""
        targets = list(self.sensors) if sensor is None else [sensor]
        if sensor is not None:
            self._known(sensor)
        for s in targets:
            self._fixed.pop(s, None)
            self._restored.pop(s, None)
            for key in [k for k in self._pairs if s in k]:
                del self._pairs[key]
        if sensor is None:
            self.frozen = False
        return self._recompose(t_ns)

    def set_transform(self, sensor: str, transform: RigidTransform, t_ns: int) -> list[str]:
        """Set ``sensor``'s transform to the main sensor by hand; it is frozen until unfrozen."""
        if self.main_sensor is None:
            raise CommandError(
                "no main sensor yet: configure one (--main-sensor) or wait for a sensor to be heard"
            )
        self._known(sensor)
        if sensor == self.main_sensor:
            raise CommandError(f"sensor {sensor!r} is the main sensor; its transform is identity")
        T = replace(transform, source=sensor, target=self.main_sensor)
        self._fixed[sensor] = SensorRegistration(
            sensor,
            self.main_sensor,
            "registered",
            T,
            "manual",
            (sensor, self.main_sensor),
            frozen=True,
            notes=("set by hand; unfreeze to let the registrar refine it",),
        )
        return self._recompose(t_ns)

    def freeze(self, sensor: str | None, t_ns: int) -> list[str]:
        """Stop refining ``sensor`` (None: every sensor): its transform stays as it is."""
        targets = [s for s in self.sensors if s != self.main_sensor]
        if sensor is not None:
            self._known(sensor)
            targets = [sensor] if sensor != self.main_sensor else []
        else:
            self.frozen = True
        for s in targets:
            cur = self._current[s]
            if s not in self._fixed and cur.transform is not None:
                self._fixed[s] = replace(cur, frozen=True)
        return self._recompose(t_ns)

    def unfreeze(self, sensor: str | None, t_ns: int) -> list[str]:
        """Let the registrar refine ``sensor`` (None: every sensor) again."""
        if sensor is not None:
            self._known(sensor)
        else:
            self.frozen = False
        for s in list(self._fixed) if sensor is None else [sensor]:
            fixed = self._fixed.pop(s, None)
            if fixed is not None and fixed.transform is not None:
                # Keep it as the starting point until the data confirm a registration.
                self._restored[s] = replace(fixed, frozen=False, source="restored", notes=())
        return self._recompose(t_ns)

    def set_main(self, sensor: str, t_ns: int) -> list[str]:
        """Make ``sensor`` the main sensor; fixed transforms are re-expressed in its frame."""
        self._known(sensor)
        if sensor == self.main_sensor:
            return []
        new_main = self._current[sensor].transform  # new_main -> old main
        if new_main is None:
            raise CommandError(
                f"sensor {sensor!r} is not registered yet, so the other sensors' transforms "
                "cannot be re-expressed in its frame; wait for it to register or reset all"
            )
        old2new = new_main.inverse()
        for store in (self._fixed, self._restored):
            for s, reg in list(store.items()):
                T = replace(old2new, source="old", target=sensor).compose(
                    replace(reg.transform, target="old")
                )
                store[s] = replace(reg, transform=replace(T, source=s), main_sensor=sensor)
        old_main = self.main_sensor
        self.main_sensor = sensor
        self._fixed.pop(sensor, None)
        self._restored.pop(sensor, None)
        if old_main is not None and old_main not in self._fixed:
            self._restored[old_main] = SensorRegistration(
                old_main,
                sensor,
                "registered",
                replace(old2new, source=old_main),
                "restored",
                (old_main, sensor),
            )
        return self._recompose(t_ns)

    # -- persistence ------------------------------------------------------------------------

    @staticmethod
    def _parse_saved(s: str, d, main: str | None) -> SensorRegistration:
        try:
            T = None if d["transform"] is None else RigidTransform.from_dict(d["transform"])
            div = d["diversity"]
            status = d["status"]
            if status not in STATUSES:
                raise ValueError(f"status {status!r} is not one of {STATUSES}")
            return SensorRegistration(
                sensor_id=str(s),
                main_sensor=main,
                status=status,
                transform=T,
                source=str(d["source"]),
                path=tuple(str(p) for p in d["path"]),
                rms_cm=None if d["rms_cm"] is None else float(d["rms_cm"]),
                samples=int(d["samples"]),
                diversity=Diversity(
                    tuple(float(v) for v in div["extent_m"]),
                    int(div["floor_cells"]),
                    bool(div["poor"]),
                ),
                frozen=bool(d["frozen"]),
                revision=int(d["revision"]),
                t_updated_ns=None if d["t_updated_ns"] is None else int(d["t_updated_ns"]),
                notes=tuple(str(n) for n in d["notes"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"registration state: sensors.{s}: {exc}") from None

    def snapshot(self) -> dict:
        """JSON-able state worth keeping across a restart (transforms, not clouds)."""
        out = {}
        for s, reg in self.registrations().items():
            out[s] = {
                "status": reg.status,
                "transform": None if reg.transform is None else reg.transform.to_dict(),
                "source": reg.source,
                "path": list(reg.path),
                "rms_cm": reg.rms_cm,
                "samples": reg.samples,
                "diversity": {
                    "extent_m": list(reg.diversity.extent_m),
                    "floor_cells": reg.diversity.floor_cells,
                    "poor": reg.diversity.poor,
                },
                "frozen": reg.frozen or s in self._fixed,
                "revision": reg.revision,
                "t_updated_ns": reg.t_updated_ns,
                "notes": list(reg.notes),
            }
        return {
            "format": "fusionkit-registration",
            "version": 1,
            "main_sensor": self.main_sensor,
            "user_mode": self.user_mode,
            "frozen": self.frozen,
            "sensors": out,
        }

    def restore(self, snap: dict, t_ns: int) -> list[str]:
        """Resume from a :meth:`snapshot`; ValueError naming the field if it is malformed."""
        if not isinstance(snap, dict) or snap.get("format") != "fusionkit-registration":
            raise ValueError("registration state: not a fusionkit-registration document")
        if snap.get("version") != 1:
            raise ValueError(f"registration state: unsupported version {snap.get('version')!r}")
        main = snap.get("main_sensor")
        if main is not None and not isinstance(main, str):
            raise ValueError(f"registration state: main_sensor: expected a sensor id, got {main!r}")
        # The file's main sensor wins over the configured one: it is the more recent choice
        # (a `fusionkit registration main` command); the caller may say so.
        sensors = snap.get("sensors", {})
        if not isinstance(sensors, dict):
            raise ValueError("registration state: sensors: expected an object of sensor ids")
        parsed = [self._parse_saved(s, d, main or self.main_sensor) for s, d in sensors.items()]
        # Everything parsed: only now change the state (a bad file changes nothing).
        if main is not None and main != self.main_sensor:
            if self.main_sensor is not None:
                self._current.pop(self.main_sensor, None)
                self._history.pop(self.main_sensor, None)
                self._marker_history.pop(self.main_sensor, None)
            self.main_sensor = main
            self._see(main)
        self.frozen = bool(snap.get("frozen", False))
        for reg in parsed:
            s = reg.sensor_id
            self._see(s)
            self._current[s] = replace(reg, status="unregistered", transform=None)
            if s == self.main_sensor or reg.transform is None:
                continue
            if reg.frozen:
                self._fixed[s] = reg
            else:
                self._restored[s] = replace(reg, source="restored")
        return self._recompose(t_ns)
