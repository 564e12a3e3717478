"""The fuser's settings: one frozen, validated object, changeable at run time as a whole.

``FuserSettings.updated({"approach": "best", "filters": {"kalman_output": False}})`` returns a
new object with those fields changed; an unknown field or a bad value raises ``ValueError``
naming it, so a config put can be refused with a message a user can act on.

Each field is declared once, here, with what a service shows of it in its metadata
(:func:`setting`: a one-line ``help`` and the ``unit`` its name ends with): the fuser service
derives its config-file keys, ``FUSIONKIT_<NAME>`` variables, flags and ``fusionkit fuser
config`` from these dataclasses, so a setting added here is configurable everywhere.
"""

from __future__ import annotations

import math
from dataclasses import Field, asdict, dataclass, field, fields, replace
from typing import Any

from fusionkit.camera_model import KINECT_V2_DEPTH_BIAS_M, KINECT_V2_SENSOR_LAG_S

__all__ = [
    "APPROACHES",
    "BONE_ANCHORS",
    "DATA_MODELS",
    "FilterSettings",
    "FuserSettings",
    "setting",
    "setting_help",
    "setting_unit",
]

DATA_MODELS = ("joint", "bone")
APPROACHES = ("best", "weighted", "outlier")
BONE_ANCHORS = ("all", "root")


def setting(default: Any, help: str, unit: str = "", **kw: Any) -> Any:
    """A settings field with its ``help`` (one line, for flags and docs) and its ``unit``, the
    suffix of its name (``rate_hz``: "hz"; a flag drops it: ``--rate``); ``kw`` as for
    :func:`dataclasses.field` (e.g. ``default_factory`` instead of ``default``)."""
    if "default_factory" not in kw:
        kw["default"] = default
    return field(metadata={"help": help, "unit": unit}, **kw)


def setting_help(f: Field) -> str:
    """The one-line help of a settings field ("" when it has none)."""
    return f.metadata.get("help", "")


def setting_unit(f: Field) -> str:
    """The unit a settings field's name ends with ("" when none), e.g. "s" for ``delay_s``."""
    return f.metadata.get("unit", "")


def _one_of(options: tuple[str, ...]) -> str:
    return ", ".join(options[:-1]) + " or " + options[-1]


def _check_range(name: str, v: Any, lo: float, hi: float) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{name}: expected {lo} <= {name} <= {hi}, got {v!r}")


@dataclass(frozen=True)
class FilterSettings:
    """Switches of the paper's filters ("Filtering and Optimization"), and ours.

    drop_back_facing: leave out skeletons seen from behind (angle between the user's facing and
        the direction to the sensor above ``back_facing_deg``) when another sensor sees the user.
    unmirror: swap back the left/right labels of a skeleton the SDK mirrored (it assumes a frontal
        user), judged against the user's track or, for a new user, the other sensors (ours).
    kalman_input / kalman_errors / kalman_output: Kalman filters on each sensor's skeletons, on
        the predicted errors used as weights, and on the fused skeleton; kalman_markers: on
        each fused marker.
    bone_lengths: hold bones to the user's robust running lengths (Yeung et al.).
    shoulders: align the shoulders through the spine-shoulder joint.
    velocity_limit: no joint moves faster than ``max_speed_m_s``.
    lag_estimate: read each sensor at its own lag, estimated against the others from the
        residuals along the users' motion (:mod:`.lag`; ours): ``sensor_lag_s`` is a prior.
    """

    drop_back_facing: bool = setting(False, "leave out skeletons seen from behind")
    unmirror: bool = setting(True, "swap back the labels of a skeleton the SDK mirrored")
    kalman_input: bool = setting(False, "Kalman filter on each sensor's skeletons")
    kalman_errors: bool = setting(True, "Kalman filter on the predicted errors")
    kalman_output: bool = setting(True, "Kalman filter on the fused skeleton")
    kalman_markers: bool = setting(True, "Kalman filter on the fused markers")
    bone_lengths: bool = setting(True, "hold bones to the user's running lengths")
    shoulders: bool = setting(False, "align the shoulders through the spine-shoulder joint")
    velocity_limit: bool = setting(True, "no joint faster than max_speed_m_s")
    lag_estimate: bool = setting(False, "estimate each sensor's lag against the others (ours)")
    back_facing_deg: float = setting(150.0, "facing angle from which a skeleton is from behind")
    max_speed_m_s: float = setting(10.0, "the velocity limit")

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "bool" and not isinstance(v, bool):
                raise ValueError(f"filters.{f.name}: expected true or false, got {v!r}")
        _check_range("filters.back_facing_deg", self.back_facing_deg, 90.0, 180.0)
        _check_range("filters.max_speed_m_s", self.max_speed_m_s, 0.1, 100.0)


@dataclass(frozen=True)
class FuserSettings:
    """Everything the fuser does, with the paper's defaults where it gives one.

    rate_hz: output frames per second (paper: variable, default 30). delay_s: the output is
    fused at t - delay (paper: 35 ms). delay_max_s: in the fuser service the delay follows
    inputs that arrive later than delay_s allows, up to this (ours; a value at or below
    delay_s keeps it fixed; :class:`fusionkit.pipeline.schedule.AdaptiveDelay`).
    sensor_timeout_s: a sensor silent this long drops out.
    max_extrapolation_s: how far past its newest frame a sensor is extrapolated.
    sensor_lag_s: how much older than its capture stamp a sensor's skeleton is (the Kinect SDK's
    temporal smoothing trails motion); frames are read that much later. data_model, approach:
    the paper's data models and fusion approaches. bone_anchor: how the bone model places the
    fused relative skeleton: "root" (rebuilt from the fused root, the paper's) or "all" (least
    squares over every fused joint, see :func:`~.fuse.fuse_bone_model`); bone_weight: the
    bones' weight against the joints there. weight_power: weights are the normalised
    predicted errors inverted, to this power (1: the paper's equation 2 literally; 2: inverse
    variance). outlier_error_factor: the outlier approach leaves out joints predicted worse
    than this times the median; outlier_min_distance_m: and then those farther from the
    weighted middle than the average distance, but never nearer than this. match_threshold_m:
    correspondence between sensors' users (paper: 10 cm). user_timeout_s: a user unseen this
    long is forgotten (its id is kept through shorter occlusions). new_user_min_tracked: a
    skeleton that matches no user and is seen by one sensor only starts a user only with at
    least this many tracked joints (ours: the SDK's "ghost" bodies, a reflection or a chair
    far off with half its joints inferred, seen by one camera in every frame, would otherwise
    be a second user for the whole take; a person entering sideways or half occluded starts
    once tracked better or seen by a second sensor; 0 turns the rule off). depth_bias_m: the depth
    camera's bias toward itself (trunk, girdle, limbs), corrected before fusing.
    marker_match_threshold_m, marker_timeout_s: the marker fusion's (paper,
    "User and Marker Handling"; :mod:`fusionkit.markers.fusion`), which shares the approach,
    weights and outlier settings with the skeletons'; rigid_threshold_m: how close a fused
    markers' distance must be to a rigid body's connection (:mod:`fusionkit.markers.rigid`).
    """

    rate_hz: float = setting(30.0, "output rate", "hz")
    delay_s: float = setting(0.035, "fuse at tick time - delay", "s")
    delay_max_s: float = setting(
        0.5, "the delay follows late inputs up to this (<= delay_s: fixed)", "s"
    )
    sensor_timeout_s: float = setting(0.5, "a sensor silent this long drops out", "s")
    max_extrapolation_s: float = setting(
        0.1, "how far past its newest frame a sensor is extrapolated", "s"
    )
    sensor_lag_s: float = setting(
        KINECT_V2_SENSOR_LAG_S, "how much older than its stamp a skeleton is", "s"
    )
    data_model: str = setting("bone", _one_of(DATA_MODELS))
    bone_anchor: str = setting("all", f"how the bone model is placed: {_one_of(BONE_ANCHORS)}")
    bone_weight: float = setting(4.0, "the bones' weight against the joints (bone_anchor all)")
    approach: str = setting("weighted", _one_of(APPROACHES))
    weight_power: float = setting(2.0, "power of the inverted normalised errors (weights)")
    outlier_error_factor: float = setting(
        2.0, "outliers: joints predicted worse than this times the median"
    )
    outlier_min_distance_m: float = setting(
        0.03, "outliers: never nearer the weighted middle than this", "m"
    )
    match_threshold_m: float = setting(0.10, "correspondence of users between sensors", "m")
    user_timeout_s: float = setting(1.0, "a user unseen this long is forgotten", "s")
    new_user_min_tracked: int = setting(
        13, "a new user seen by one sensor only needs this many tracked joints (0: any)", "joints"
    )
    depth_bias_m: tuple[float, float, float] = setting(
        KINECT_V2_DEPTH_BIAS_M, "depth bias toward the camera: trunk, girdle, limbs", "m"
    )
    marker_match_threshold_m: float = setting(
        0.04, "markers: the same marker across sensors and frames", "m"
    )
    marker_timeout_s: float = setting(0.5, "markers: an unseen marker keeps its id this long", "s")
    rigid_threshold_m: float = setting(0.015, "rigid bodies: a connection matches within this", "m")
    filters: FilterSettings = setting(
        None, "the filters' switches (FilterSettings)", default_factory=FilterSettings
    )

    def __post_init__(self) -> None:
        _check_range("rate_hz", self.rate_hz, 1.0, 240.0)
        _check_range("delay_s", self.delay_s, 0.0, 1.0)
        _check_range("delay_max_s", self.delay_max_s, 0.0, 2.0)
        _check_range("sensor_timeout_s", self.sensor_timeout_s, 0.05, 10.0)
        _check_range("max_extrapolation_s", self.max_extrapolation_s, 0.0, 1.0)
        _check_range("sensor_lag_s", self.sensor_lag_s, 0.0, 0.5)
        _check_range("weight_power", self.weight_power, 0.0, 4.0)
        _check_range("outlier_error_factor", self.outlier_error_factor, 1.0, 100.0)
        _check_range("outlier_min_distance_m", self.outlier_min_distance_m, 0.0, 1.0)
        _check_range("match_threshold_m", self.match_threshold_m, 0.01, 2.0)
        _check_range("user_timeout_s", self.user_timeout_s, 0.0, 60.0)
        n = self.new_user_min_tracked
        if type(n) is not int or not 0 <= n <= 25:
            raise ValueError(f"new_user_min_tracked: expected an integer 0..25, got {n!r}")
        if self.data_model not in DATA_MODELS:
            raise ValueError(
                f"data_model: expected one of {', '.join(DATA_MODELS)}, got {self.data_model!r}"
            )
        if self.bone_anchor not in BONE_ANCHORS:
            raise ValueError(
                f"bone_anchor: expected one of {', '.join(BONE_ANCHORS)}, got {self.bone_anchor!r}"
            )
        _check_range("bone_weight", self.bone_weight, 0.0, 1000.0)
        _check_range("marker_match_threshold_m", self.marker_match_threshold_m, 0.001, 1.0)
        _check_range("marker_timeout_s", self.marker_timeout_s, 0.0, 60.0)
        _check_range("rigid_threshold_m", self.rigid_threshold_m, 0.001, 0.1)
        if self.approach not in APPROACHES:
            raise ValueError(
                f"approach: expected one of {', '.join(APPROACHES)}, got {self.approach!r}"
            )
        bias = tuple(self.depth_bias_m) if isinstance(self.depth_bias_m, (list, tuple)) else ()
        if len(bias) != 3:
            raise ValueError(f"depth_bias_m: expected 3 numbers, got {self.depth_bias_m!r}")
        for k, v in enumerate(bias):
            _check_range(f"depth_bias_m[{k}]", v, 0.0, 0.2)
        object.__setattr__(self, "depth_bias_m", tuple(float(v) for v in bias))
        if not isinstance(self.filters, FilterSettings):
            raise ValueError(f"filters: expected an object, got {self.filters!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["depth_bias_m"] = list(self.depth_bias_m)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FuserSettings:
        return cls().updated(d)

    def updated(self, d: dict) -> FuserSettings:
        """A copy with the fields in ``d`` changed (``filters`` may be a partial dict)."""
        if not isinstance(d, dict):
            raise ValueError(f"fuser config: expected an object, got {d!r}")
        known = {f.name for f in fields(self)}
        changes = {}
        for k, v in d.items():
            if k not in known:
                raise ValueError(
                    f"fuser config: unknown field {k!r}; known: {', '.join(sorted(known))}"
                )
            if k == "filters":
                v = _updated_filters(self.filters, v)
            elif (
                isinstance(v, int)
                and not isinstance(v, bool)
                and isinstance(getattr(self, k), float)
            ):
                v = float(v)
            changes[k] = v
        return replace(self, **changes)


def _updated_filters(current: FilterSettings, d: Any) -> FilterSettings:
    if isinstance(d, FilterSettings):
        return d
    if not isinstance(d, dict):
        raise ValueError(f"filters: expected an object, got {d!r}")
    known = {f.name for f in fields(current)}
    for k in d:
        if k not in known:
            raise ValueError(f"filters: unknown field {k!r}; known: {', '.join(sorted(known))}")
    return replace(current, **d)
