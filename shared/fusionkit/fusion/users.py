"""User handling (paper, "User and Marker Handling"): which sensors' skeletons are one person.

Registered state: every skeleton is in the world frame and compared by position. A skeleton
keeps the user it had in the last frame while its sensor keeps its tracking id and it stays
near; the others are assigned to the users' predicted positions per sensor as an assignment
problem (Hungarian, scipy), and what is left is grouped across sensors by position within
``match_threshold_m`` (paper: 10 cm), each group a new user. A user unseen for longer than
``user_timeout_s`` is forgotten; shorter occlusions keep its id.

Two users whose skeletons come together (ours, :func:`merge_duplicates`) are one person seen
twice, never two people: their sensors' skeletons lie within the match threshold of each other
(the torso medians of two bodies, even touching, are 0.3 m apart), but each sensor's skeleton
kept the user it had. That happens when a sensor's skeleton started a user of its own (a
capture restarted, its registration not yet settled, a partition healed) and its later frames
stay with it by continuity: the person keeps two ids until one is lost. The younger user is
merged into the older (the lower id) once they agree for ``MERGE_TICKS`` ticks in a row.

Unregistered state (fewer than two sensors placed in the world): a single-user scenario, as in
the paper: a sensor that sees more than one skeleton is ignored, the others are the one user.

Distances between skeletons are the median over the spine joints, which mirroring and limbs
do not move. Every gate is widened by twice the skeleton's predicted spine error: a body the
error model rates as poor (at the edge of the view, far away) may lie further off and still be
the same person, while a well-rated body that far off is somebody else.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from fusionkit.fusion.filters import BoneLengths, ConstantVelocityKalman
from fusionkit.skeleton import JointType as J

__all__ = ["MERGE_TICKS", "Observation", "Track", "assign", "merge_duplicates", "torso_distances"]

_SPINE = np.array([J.SpineBase, J.SpineMid, J.SpineShoulder, J.Neck])
_FAR = 1e6
#: Ticks in a row two users must agree before they are merged (0.1 s at 30 Hz): a single
#: frame of two skeletons near each other (one of them a ghost, a passing mismatch) does not.
MERGE_TICKS = 3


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
    index: int = -1  # its row in the frame's stacked arrays (the fuser's)

    @property
    def key(self) -> tuple[str, int]:
        """(sensor id, tracking id): the skeleton's identity across frames."""
        return (self.sensor_id, self.tracking_id)


@dataclass
class Track:
    """A user over time: the last fused skeleton and what the filters keep per user."""

    user_id: int
    t_ns: int
    positions: np.ndarray  # (25, 3) last fused output
    velocity: np.ndarray  # (25, 3) m/s
    members: set[tuple[str, int]] = field(default_factory=set)
    bone_lengths: BoneLengths = field(default_factory=BoneLengths)  # the user's bones
    kalman: ConstantVelocityKalman | None = None  # the output filter, while one runs
    #: (since ns, frames) while the track's left/right labelling looks turned round
    mirror_doubt: tuple[int, int] | None = None
    #: (user id of the older track, ticks seen in a row) while this one looks like its duplicate
    duplicate_of: tuple[int, int] | None = None

    def predict(self, t_ns: int, horizon_s: float = 0.3) -> np.ndarray:
        """The user's positions (25, 3) m at ``t_ns`` (mesh ns), at constant velocity:
        X + v dt, dt = t - t_last clamped to [0, horizon_s] s."""
        dt = min(max((t_ns - self.t_ns) / 1e9, 0.0), horizon_s)
        return self.positions + self.velocity * dt


def torso_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(N, M) median distances (m) of the spine joints between skeletons A (N, 25, 3) and
    B (M, 25, 3); far where they share no finite spine joint."""
    if not len(A) or not len(B):
        return np.full((len(A), len(B)), _FAR)
    d = np.sqrt(((A[:, None, _SPINE] - B[None, :, _SPINE]) ** 2).sum(-1))  # (N, M, 4)
    if np.all(np.isfinite(d)):
        d.sort(axis=-1)
        return 0.5 * (d[..., 1] + d[..., 2])  # the median of the four spine joints
    with np.errstate(all="ignore"):
        med = np.nanmedian(np.where(np.isfinite(d), d, np.nan), axis=-1)
    return np.where(np.isfinite(med), med, _FAR)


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
    taken: list[list[Observation]] = [[] for _ in tracks]
    if observations and tracks:
        xyz = np.stack([o.positions for o in observations])
        D = torso_distances(xyz, np.stack([t.predict(t_ns) for t in tracks]))  # (N, T)
    else:
        D = np.full((len(observations), len(tracks)), _FAR)
    gates = np.array([_track_gate(t, t_ns, match_threshold_m) for t in tracks])
    # a skeleton rated as poor at the spine may lie further off: widen by 2 x its prediction
    slack = spine_errors_m(observations)
    owner_of = {key: k for k, t in enumerate(tracks) for key in t.members}
    free: list[int] = []
    # 1) continuity: the same sensor's same tracking id, still near the user's prediction
    for i, o in enumerate(observations):
        k = owner_of.get(o.key)
        if (
            k is not None
            and D[i, k] <= gates[k] + slack[i]
            and all(m.sensor_id != o.sensor_id for m in taken[k])
        ):
            taken[k].append(o)
        else:
            free.append(i)
    # 2) the rest, per sensor, to the predicted users (an assignment)
    rest: list[int] = []
    for sensor in sorted({observations[i].sensor_id for i in free}):
        rows_i = [i for i in free if observations[i].sensor_id == sensor]
        cands = [k for k in range(len(tracks)) if all(m.sensor_id != sensor for m in taken[k])]
        if not cands:
            rest.extend(rows_i)
            continue
        C = D[np.ix_(rows_i, cands)]
        C = np.where(gates[cands][None] + slack[rows_i][:, None] >= C, C, _FAR)
        matched = set()
        for r, c in zip(*linear_sum_assignment(C), strict=True):
            if C[r, c] < _FAR:
                taken[cands[c]].append(observations[rows_i[r]])
                matched.add(r)
        rest.extend(i for r, i in enumerate(rows_i) if r not in matched)
    # 3) what is left: grouped across sensors within the threshold (new users)
    groups: list[list[Observation]] = []
    if rest:
        R = np.stack([observations[i].positions for i in rest])
        DR = torso_distances(R, R)
        firsts: list[int] = []  # each group's first observation, as a row of R
        for sensor in sorted({observations[i].sensor_id for i in rest}):
            rows_r = [r for r, i in enumerate(rest) if observations[i].sensor_id == sensor]
            left = rows_r
            if groups:
                C = DR[np.ix_(rows_r, firsts)]
                limit = match_threshold_m + slack[rest][rows_r][:, None] + slack[rest][firsts][None]
                C = np.where(limit >= C, C, _FAR)
                matched = set()
                for r, c in zip(*linear_sum_assignment(C), strict=True):
                    if C[r, c] < _FAR:
                        groups[c].append(observations[rest[rows_r[r]]])
                        matched.add(r)
                left = [row for r, row in enumerate(rows_r) if r not in matched]
            for row in left:
                groups.append([observations[rest[row]]])
                firsts.append(row)
    seen = [(tracks[k], v) for k, v in enumerate(taken) if v]
    return seen, groups


def merge_duplicates(
    seen: list[tuple[Track, list[Observation]]], match_threshold_m: float
) -> tuple[list[tuple[Track, list[Observation]]], list[Track]]:
    """Merge users that are one person seen twice (see the module doc); returns the seen
    users after the merge and the tracks merged away (to forget).

    A pair of users is a duplicate at this tick when they share no sensor and the torso
    distance of every pair of their skeletons is under ``match_threshold_m``; after
    :data:`MERGE_TICKS` such ticks in a row the younger (higher id) gives its skeletons to the
    older. No slack for poorly rated skeletons here, unlike the gates: two people are never
    this close, and a merge of two people would be worse than a duplicate.
    """
    before = {id(track): track.duplicate_of for track, _ in seen}
    for track, _ in seen:
        track.duplicate_of = None  # set again below while it still agrees
    if len(seen) < 2:
        return seen, []
    # a cheap screen first (the common case: nobody together): users whose spine centres are
    # farther apart than the threshold + _PREFILTER_M are not checked (a pair of skeletons that
    # far apart is within it only through a broken spine, and a missed merge costs less)
    centre = _spine_centres(seen)  # (U, 3)
    apart = np.linalg.norm(centre[:, None] - centre[None], axis=-1)
    close = np.isfinite(apart) & (apart < match_threshold_m + _PREFILTER_M)
    np.fill_diagonal(close, False)
    if not close.any():
        return seen, []
    order = sorted(range(len(seen)), key=lambda i: seen[i][0].user_id)
    gone: set[int] = set()
    for a_pos, a in enumerate(order):
        if a in gone:
            continue
        older, older_obs = seen[a]
        for b in order[a_pos + 1 :]:
            if b in gone:
                continue
            younger, younger_obs = seen[b]
            shares = {o.sensor_id for o in older_obs} & {o.sensor_id for o in younger_obs}
            if shares or not close[a, b]:
                continue
            X_a = np.stack([o.positions for o in older_obs])
            X_b = np.stack([o.positions for o in younger_obs])
            if not (torso_distances(X_a, X_b) < match_threshold_m).all():
                continue
            was = before[id(younger)]
            ticks = was[1] + 1 if was and was[0] == older.user_id else 1
            younger.duplicate_of = (older.user_id, ticks)
            if ticks >= MERGE_TICKS:
                older_obs.extend(younger_obs)
                gone.add(b)
    merged = [seen[i][0] for i in sorted(gone)]
    return [pair for i, pair in enumerate(seen) if i not in gone], merged


#: How much farther apart than the match threshold two users' spine centres may be and still
#: be checked for a merge (the torso distance is a median of four spine joints, the screen
#: their mean).
_PREFILTER_M = 0.3


def _spine_centres(seen: list[tuple[Track, list[Observation]]]) -> np.ndarray:
    """Per user, the mean (3,) of its skeletons' finite spine joints, (U, 3) (NaN: none)."""
    sizes = [len(obs) for _, obs in seen]
    spines = np.stack([o.positions for _, obs in seen for o in obs])[:, _SPINE]  # (N, 4, 3)
    ok = np.isfinite(spines).all(axis=-1)  # (N, 4)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    sums = np.add.reduceat(np.where(ok[..., None], spines, 0.0).sum(axis=1), starts)
    counts = np.add.reduceat(ok.sum(axis=1), starts)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / counts[:, None]


def spine_errors_m(observations: list[Observation]) -> np.ndarray:
    """(N,) twice the median predicted error (m) of each observation's spine joints: how much
    further off than a good one it may be and still be the same person; 0 for one with no
    rated spine joint. One pass over all observations (a median per observation cost 27 us
    each: a third of a fuse at 8 sensors x 6 people)."""
    if not observations:
        return np.zeros(0)
    E = np.stack([o.errors_cm for o in observations])[:, _SPINE]  # (N, 4) cm
    if np.isfinite(E).all():
        E.sort(axis=-1)
        median = 0.5 * (E[:, 1] + E[:, 2])  # the median of four
    else:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: 0 below
            median = np.nanmedian(np.where(np.isfinite(E), E, np.nan), axis=-1)
        median = np.where(np.isfinite(median), median, 0.0)
    return 2.0 * median / 100.0


def _track_gate(track: Track, t_ns: int, threshold: float) -> float:
    """How far from its prediction a user may be found: the match threshold, plus a margin for
    the prediction, growing while the user is unseen (re-acquisition after an occlusion)."""
    unseen_s = max((t_ns - track.t_ns) / 1e9, 0.0)
    return 2.0 * threshold + 0.1 + min(unseen_s, 1.0) * 0.5


def match_reference(
    tracks: list[Track],
    reference: list[tuple[int, np.ndarray]],
    t_ns: int,
    match_threshold_m: float,
) -> dict[int, int]:
    """Which of ``tracks`` are which users of another fuser's frame at ``t_ns``: {track index:
    the other's user id}, one to one (Hungarian on :func:`torso_distances` of the tracks
    predicted to ``t_ns``), pairs under ``match_threshold_m`` only. reference: (user id,
    positions (25, 3) m, NaN where not fused), in the same world frame."""
    if not tracks or not reference:
        return {}
    P = np.stack([t.predict(t_ns) for t in tracks])
    R = np.stack([np.asarray(p, dtype=np.float64) for _, p in reference])
    C = torso_distances(P, R)
    return {
        int(r): int(reference[c][0])
        for r, c in zip(*linear_sum_assignment(C), strict=True)
        if C[r, c] < match_threshold_m
    }
