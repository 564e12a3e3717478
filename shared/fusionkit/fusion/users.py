"""User handling (paper, "User and Marker Handling"): which sensors' skeletons are one person.

Registered state: every skeleton is in the world frame and compared by position. A skeleton
keeps the user it had in the last frame while its sensor keeps its tracking id and it stays
near; the others are assigned to the users' predicted positions per sensor as an assignment
problem (Hungarian, scipy), and what is left is grouped across sensors by position within
``match_threshold_m`` (paper: 10 cm), each group a new user. A user unseen for longer than
``user_timeout_s`` is forgotten; shorter occlusions keep its id.

Unregistered state (fewer than two sensors placed in the world): a single-user scenario, as in
the paper: a sensor that sees more than one skeleton is ignored, the others are the one user.

Distances between skeletons are the median over the spine joints, which mirroring and limbs
do not move.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from fusionkit.skeleton import JointType as J

__all__ = ["Observation", "Track", "assign", "torso_distance"]

_SPINE = np.array([J.SpineBase, J.SpineMid, J.SpineShoulder, J.Neck])
_FAR = 1e6


@dataclass
class Observation:
    """One sensor's skeleton at the fused time, in the world frame.

    positions (25, 3) m; errors_cm (25,); states (25,); orientations (25, 4) wxyz in the
    *camera* frame (rotated into the world only for the output, by ``sensor_rotation`` (4,)
    wxyz); sensor_position (3,): the sensor's place in the world (for the back-facing test).
    """

    sensor_id: str
    tracking_id: int
    positions: np.ndarray
    errors_cm: np.ndarray
    states: np.ndarray
    orientations: np.ndarray
    sensor_position: np.ndarray
    sensor_rotation: np.ndarray
    mirrored: bool = False  # set when the unmirror filter swapped its labels
    back_facing: bool = False

    @property
    def key(self) -> tuple[str, int]:
        return (self.sensor_id, self.tracking_id)


@dataclass
class Track:
    """A user over time: the last fused skeleton and what the filters keep per user."""

    user_id: int
    t_ns: int
    positions: np.ndarray  # (25, 3) last fused output
    velocity: np.ndarray  # (25, 3) m/s
    members: set[tuple[str, int]] = field(default_factory=set)
    state: dict = field(default_factory=dict)  # per-user filter state (fuser's)

    def predict(self, t_ns: int, horizon_s: float = 0.3) -> np.ndarray:
        dt = min(max((t_ns - self.t_ns) / 1e9, 0.0), horizon_s)
        return self.positions + self.velocity * dt


def torso_distance(A: np.ndarray, B: np.ndarray) -> float:
    """Median distance (m) of the spine joints of two skeletons (25, 3)."""
    d = np.sqrt(((A[_SPINE] - B[_SPINE]) ** 2).sum(-1))
    if not np.all(np.isfinite(d)):
        d = d[np.isfinite(d)]
        return float(np.median(d)) if len(d) else _FAR
    d.sort()
    return float(0.5 * (d[1] + d[2]))  # the median of the four spine joints


def assign(
    observations: list[Observation],
    tracks: list[Track],
    t_ns: int,
    match_threshold_m: float,
) -> tuple[list[tuple[Track, list[Observation]]], list[list[Observation]]]:
    """Registered-state correspondence.

    Returns ([(track, its observations)] for tracks seen now, [groups of observations that are
    new users]). Each track gets at most one observation per sensor.
    """
    taken: dict[int, list[Observation]] = {id(t): [] for t in tracks}
    by_id = {id(t): t for t in tracks}
    preds = {id(t): t.predict(t_ns) for t in tracks}
    free: list[Observation] = []
    # 1) continuity: the same sensor's same tracking id, still near the user's prediction
    for o in observations:
        owner = next((t for t in tracks if o.key in t.members), None)
        gate = _track_gate(owner, t_ns, match_threshold_m) if owner else 0.0
        if (
            owner is not None
            and torso_distance(o.positions, preds[id(owner)]) <= gate
            and all(m.sensor_id != o.sensor_id for m in taken[id(owner)])
        ):
            taken[id(owner)].append(o)
            continue
        free.append(o)
    # 2) the rest, per sensor, to the predicted users (an assignment)
    rest: list[Observation] = []
    for sensor in sorted({o.sensor_id for o in free}):
        obs = [o for o in free if o.sensor_id == sensor]
        cands = [t for t in tracks if all(m.sensor_id != sensor for m in taken[id(t)])]
        if not cands:
            rest.extend(obs)
            continue
        C = np.array([[torso_distance(o.positions, preds[id(t)]) for t in cands] for o in obs])
        gates = np.array([_track_gate(t, t_ns, match_threshold_m) for t in cands])
        C = np.where(gates[None] >= C, C, _FAR)
        rows, cols = linear_sum_assignment(C)
        matched = set()
        for r, c in zip(rows, cols, strict=True):
            if C[r, c] < _FAR:
                taken[id(cands[c])].append(obs[r])
                matched.add(r)
        rest.extend(o for k, o in enumerate(obs) if k not in matched)
    # 3) what is left: grouped across sensors within the threshold (new users)
    groups: list[list[Observation]] = []
    for sensor in sorted({o.sensor_id for o in rest}):
        obs = [o for o in rest if o.sensor_id == sensor]
        if groups:
            C = np.array(
                [[torso_distance(o.positions, g[0].positions) for g in groups] for o in obs]
            )
            C = np.where(match_threshold_m >= C, C, _FAR)
            rows, cols = linear_sum_assignment(C)
            matched = set()
            for r, c in zip(rows, cols, strict=True):
                if C[r, c] < _FAR:
                    groups[c].append(obs[r])
                    matched.add(r)
            obs = [o for k, o in enumerate(obs) if k not in matched]
        groups.extend([o] for o in obs)
    seen = [(by_id[k], v) for k, v in taken.items() if v]
    return seen, groups


def _track_gate(track: Track, t_ns: int, threshold: float) -> float:
    """How far from its prediction a user may be found: the match threshold, plus a margin for
    the prediction, growing while the user is unseen (re-acquisition after an occlusion)."""
    unseen_s = max((t_ns - track.t_ns) / 1e9, 0.0)
    return 2.0 * threshold + 0.1 + min(unseen_s, 1.0) * 0.5
