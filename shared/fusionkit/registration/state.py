"""The registrar's vocabulary and state: settings, statuses, a sensor's registration, a pair.

Declared once here and re-exported by :mod:`fusionkit.registration.registrar` (the public
surface: import from there). :class:`RegistrarState` is what the registrar's parts share: the
pairs with their clouds and solutions, the transforms not derived from clouds (fixed by hand
or frozen, restored from disk) and the current registration of every sensor; the parts are
functions over it (``sampling``, ``solving``, ``graph``, ``status``, ``commands``,
``persistence``).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from fusionkit.camera_model import KINECT_V2_DEPTH_BIAS_M
from fusionkit.geometry import RigidTransform, rotation_angle_deg
from fusionkit.registration.cloud import PairCloud
from fusionkit.registration.pairing import Observation
from fusionkit.registration.schedule import SolveSchedule
from fusionkit.registration.solve import Diversity, PairSolution
from fusionkit.registration.vocabulary import STATUSES, USER_MODES
from fusionkit.skeleton import JOINT_COUNT

__all__ = [
    "MAX_SENSOR_DISTANCE_M",
    "STATUSES",
    "too_far",
    "USER_MODES",
    "DEPTH_BIAS_MODES",
    "MARKER_JOINT",
    "POOR_DIVERSITY_NOTE",
    "STALE_NOTE",
    "CommandError",
    "RegistrarSettings",
    "SensorRegistration",
    "PairStats",
    "PairState",
    "RegistrarState",
    "quat_delta",
]

#: No sensor of one mesh stands farther than this from the main sensor (m): a transform that
#: says so (a command, a state file) is refused, not applied (issue 17: a restored 10^9 m).
MAX_SENSOR_DISTANCE_M = 100.0


def too_far(transform: RigidTransform) -> str | None:
    """Why ``transform``'s translation (a sensor to the main sensor) cannot be one mesh's,
    or None: ``"<d> m from the main sensor, over the 100 m ..."`` beyond
    ``MAX_SENSOR_DISTANCE_M``; the caller names the field."""
    far = float(np.linalg.norm(transform.translation))
    if far <= MAX_SENSOR_DISTANCE_M:
        return None
    return (
        f"{far:.4g} m from the main sensor, over the {MAX_SENSOR_DISTANCE_M:g} m a sensor of "
        "one mesh can be (translations are in metres)"
    )


#: How the joints' depth bias is handled (see solve.solve_pair): corrected by the camera
#: model's prior; estimated per pair and pooled with the prior by inverse variance (all
#: sensors are the same camera model); estimated per pair; or not corrected.
DEPTH_BIAS_MODES = ("prior", "pooled", "per-pair", "off")
# The depth-bias prior is the camera model's (fusionkit.camera_model); 30 s of one user rarely
# determine it to better than 1-2 cm (docs/registration.md), so the data refine it only when
# they are informative.
#: Joint id under which marker observations enter a pair cloud.
MARKER_JOINT = JOINT_COUNT
NO_DIVERSITY = Diversity((0.0, 0.0, 0.0), 0, True)
MAIN_DIVERSITY = Diversity((0.0, 0.0, 0.0), 0, False)  # the world itself: nothing to constrain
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
    user_mode: how the skeletons of an unregistered pair are matched. "single": one user in
    the area (a frame in which a sensor sees several skeletons is ignored); "pose": by bone
    lengths and pose (several users); "auto" (default): per frame, "single" while both
    sensors see one skeleton each, "pose" when either sees several (counted per pair in
    ``pose_matched``), so a crowd registers without a flag and one user keeps the simpler rule.
    max_translation_m, min_bones, max_bone_residual_m: the relative-skeleton filter.
    solve_interval_s: how often clouds are solved (solve_interval_max_s: up to how far apart
    while nothing changes, see SolveSchedule). min_samples: pairs before a first solve.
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
    cloud_capacity, cloud_cell_m, cloud_per_cell: each pair's cloud (registration.cloud).
    solve_samples: a solve fits a uniform sample of this many of a fuller cloud's pairs
    (issue 17's soak: at the full 40,000 the solve's copies and arrays grew the service by 60
    MB over its first 30 minutes, and a solve of 6 full pairs took 0.73 s against 0.27 s at
    20,000, docs/benchmarks.md; 20,000 pairs leave a fit's random error far below the
    sensors' systematic ones).
    joint_refinement: after chaining, refine every registered sensor over all registered
    pairs at once (solve.refine_jointly) rather than along its one path. registered_every: a
    registered pair compares one of every N frames that could be compared (counted in
    ``PairStats.thinned``): its solution has settled, the stale watch and the slow refinement
    need no more, and the comparisons are most of the registrar's work (0.4 core for 4
    sensors at 30 fps, docs/registration.md); 1 compares every frame.
    """

    main_sensor: str | None = None
    user_mode: str = "auto"
    max_translation_m: float = 0.02
    min_bones: int = 8
    max_bone_residual_m: float | None = 0.08
    solve_interval_s: float = 1.0
    #: The solve interval's back-off (SolveSchedule): None keeps it at ``solve_interval_s``;
    #: the registrar service sets 8 s.
    solve_interval_max_s: float | None = None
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
    solve_samples: int = 20_000
    marker_error_cm: float = 0.5
    depth_bias: str = "prior"
    depth_bias_prior_m: tuple[float, float, float] = KINECT_V2_DEPTH_BIAS_M
    depth_bias_prior_sd_m: tuple[float, float, float] = (0.005, 0.005, 0.005)
    joint_refinement: bool = True
    registered_every: int = 3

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
        top = self.solve_interval_max_s
        if top is not None and not (math.isfinite(top) and top >= self.solve_interval_s):
            raise ValueError(
                f"solve_interval_max_s: must be at least solve_interval_s "
                f"({self.solve_interval_s} s), got {top!r}"
            )
        if self.min_bones < 3:
            raise ValueError(f"min_bones: must be >= 3, got {self.min_bones}")
        if self.min_samples < 3 or self.registered_samples < self.min_samples:
            raise ValueError("min_samples must be >= 3 and registered_samples >= min_samples")
        if self.solve_samples < self.registered_samples:
            raise ValueError(
                f"solve_samples: must be >= registered_samples ({self.registered_samples}), "
                f"got {self.solve_samples}"
            )
        every = self.registered_every
        if isinstance(every, bool) or not isinstance(every, int):
            raise ValueError(f"registered_every: expected an integer, got {every!r}")
        if not 1 <= every <= 30:
            raise ValueError(f"registered_every: expected 1..30, got {every}")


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
    diversity: Diversity = NO_DIVERSITY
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
    ghosts_skipped: int = 0  # frames of several skeletons, the clearly best tracked one used
    pose_matched: int = 0  # frames of several skeletons matched by pose (auto mode)
    mirrored: int = 0  # matches left out: one skeleton mirrored relative to the other
    solves: int = 0
    thinned: int = 0  # frames not compared while registered (RegistrarSettings.registered_every)


@dataclass
class PairState:
    """Sensor pair ``(a, b)``, a < b: the cloud maps b's camera (source) to a's (target).

    generation (unique in its registrar) and epoch (the restarts of its cloud, a stale
    pair's) tell whether a solve begun earlier was of this pair's present data (see
    :mod:`fusionkit.registration.solving`).
    """

    a: str
    b: str
    cloud: PairCloud
    solution: PairSolution | None = None
    settled: bool = False
    stale: bool = False
    recent: deque = field(default_factory=deque)  # (t_ns, median residual m) when registered
    stats: PairStats = field(default_factory=PairStats)
    markers: int = 0  # marker pairs in the cloud (approximate: those added)
    # (P, Q, w): the last solve's depth-corrected inliers
    link: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    generation: int = 0
    epoch: int = 0
    tick: int = 0  # frames that could be compared while registered (registered_every)

    @property
    def registered(self) -> bool:
        return self.solution is not None and self.settled and not self.stale


def quat_delta(a: RigidTransform, b: RigidTransform) -> tuple[float, float]:
    return rotation_angle_deg(a.rotation, b.rotation), float(
        np.linalg.norm(a.translation - b.translation)
    )


class RegistrarState:
    """Everything the registrar knows (see the module doc). No I/O, no clock."""

    def __init__(self, settings: RegistrarSettings | None = None):
        self.settings = settings or RegistrarSettings()
        self.main_sensor: str | None = self.settings.main_sensor
        self.user_mode = self.settings.user_mode
        self.frozen = False
        self.history: dict[str, deque[Observation]] = {}
        self.marker_history: dict[str, deque[Observation]] = {}
        self.pairs: dict[tuple[str, str], PairState] = {}
        # Transforms not derived from pair clouds: set by hand, frozen, or restored from disk.
        self.fixed: dict[str, SensorRegistration] = {}
        self.restored: dict[str, SensorRegistration] = {}
        self.current: dict[str, SensorRegistration] = {}
        #: When to solve: fed every frame taken, on the frames' (mesh) clock.
        self.schedule = SolveSchedule(
            self.settings.solve_interval_s, self.settings.solve_interval_max_s
        )
        #: The depth bias (m) of trunk, girdle and limb joints in use (see RegistrarSettings).
        self.depth_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.frames = 0
        self.out_of_order = 0
        self._generations = itertools.count(1)

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(sorted(self.current))

    def pair(self, s: str, o: str) -> tuple[PairState, bool]:
        """The pair of s and o (made when new), and whether s is its source (b)."""
        a, b = (s, o) if s < o else (o, s)
        pair = self.pairs.get((a, b))
        if pair is None:
            st = self.settings
            cloud = PairCloud(st.cloud_capacity, st.cloud_cell_m, st.cloud_per_cell)
            pair = self.pairs[(a, b)] = PairState(a, b, cloud, generation=next(self._generations))
        return pair, s == b

    def pair_transform(self, pair: PairState) -> RigidTransform | None:
        """b2a for matching and stale checks: the pair's own settled solution, else one derived
        from restored or fixed transforms of both ends."""
        if pair.registered:
            assert pair.solution is not None  # registered implies solved
            return pair.solution.transform
        if pair.stale:
            return None
        ta, tb = self.anchor(pair.a), self.anchor(pair.b)
        if ta is None or tb is None:
            return None
        return replace(ta.inverse().compose(tb), source=pair.b, target=pair.a)

    def anchor(self, sensor: str) -> RigidTransform | None:
        """sensor2main when it does not come from the clouds (main, fixed or restored)."""
        if sensor == self.main_sensor:
            return RigidTransform.identity(sensor, "main")
        reg = self.fixed.get(sensor) or self.restored.get(sensor)
        if reg is None or reg.transform is None:
            return None
        return replace(reg.transform, source=sensor, target="main")
