"""Pair sampling: from each frame to the point clouds of the sensor pairs.

Each frame is compared with the other sensors' frames captured since the sensor's previous
frame, interpolated to their instants (:mod:`fusionkit.registration.pairing`). Skeletons: users
are matched (one each, by pose, or by position once the pair is registered), put through the
relative-skeleton filter, mirrored pairs left out, and the joints both agree on feed the cloud
weighted by the inverse of their predicted error variance. Markers: one marker seen by both.
A registered pair whose new samples disagree with it for a whole window is flagged stale.
"""

from __future__ import annotations

import numpy as np

from fusionkit.geometry import RigidTransform
from fusionkit.registration.pairing import (
    Observation,
    interpolate,
    match_pose,
    match_position,
    match_single,
)
from fusionkit.registration.relative import bone_weights, relative_skeleton_filter
from fusionkit.registration.state import (
    MARKER_JOINT,
    PairState,
    RegistrarSettings,
    RegistrarState,
)
from fusionkit.skeleton import JOINT_COUNT, MIRROR, TrackingState

__all__ = [
    "skeleton_observation",
    "marker_observation",
    "ingest",
    "compare_skeletons",
    "compare_markers",
]


def skeleton_observation(t_ns, ids, positions, states, errors_cm) -> Observation:
    """A body frame as an observation: ids (B,), positions (B, 25, 3) m, states (B, 25),
    errors_cm (B, 25)."""
    return Observation(
        int(t_ns),
        np.asarray(ids, dtype=np.int64).reshape(-1),
        np.asarray(positions, dtype=np.float64).reshape(-1, JOINT_COUNT, 3),
        np.asarray(states, dtype=np.int8).reshape(-1, JOINT_COUNT),
        np.asarray(errors_cm, dtype=np.float64).reshape(-1, JOINT_COUNT),
    )


def marker_observation(t_ns, positions, marker_error_cm: float) -> Observation:
    """A marker frame (M, 3) m as an observation of one "joint"; only a frame with exactly one
    marker carries it (correspondence of several markers needs a registration)."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    one = len(p) == 1
    return Observation(
        int(t_ns),
        np.zeros(int(one), dtype=np.int64),
        p[:1].reshape(-1, 1, 3) if one else np.zeros((0, 1, 3)),
        np.full((int(one), 1), int(TrackingState.Tracked), dtype=np.int8),
        np.full((int(one), 1), marker_error_cm),
    )


def ingest(state: RegistrarState, sensor: str, obs: Observation, history: dict, compare) -> None:
    """Compare ``obs`` with what the other sensors saw between ``sensor``'s previous frame and
    it (``obs`` interpolated to each of their instants); out-of-order frames are counted and
    dropped. history: the state's skeleton or marker history; compare: :func:`compare_skeletons`
    or :func:`compare_markers`."""
    mine = history[sensor]
    if mine and obs.t_ns <= mine[-1].t_ns:
        state.out_of_order += 1
        return
    prev = mine[-1] if mine else None
    gap = state.settings.max_gap_s * 1e9
    if prev is not None and obs.t_ns - prev.t_ns <= gap:
        every = state.settings.registered_every
        for other, theirs in history.items():
            if other == sensor:
                continue
            pair = state.pairs.get((min(sensor, other), max(sensor, other)))
            if every > 1 and pair is not None and pair.registered:
                # a settled pair needs a sample of its frames, not all: one in `every`
                pair.tick += 1
                if pair.tick % every:
                    pair.stats.thinned += 1
                    continue
            for f in theirs:
                if prev.t_ns < f.t_ns <= obs.t_ns:
                    compare(state, sensor, interpolate(prev, obs, f.t_ns), other, f)
    mine.append(obs)


def _orient(state: RegistrarState, s: str, obs_s: Observation, o: str, obs_o: Observation):
    pair, s_is_source = state.pair(s, o)
    src, dst = (obs_s, obs_o) if s_is_source else (obs_o, obs_s)
    return pair, src, dst


def compare_skeletons(
    state: RegistrarState, s: str, obs_s: Observation, o: str, obs_o: Observation
):
    """Put matched users of two skeleton observations through the relative-skeleton filter
    and feed the joints that pass to the pair's cloud.

    A user who faces away from one sensor is reported left-right mirrored by it (the SDK
    assumes a frontal user). With one user each, such a frame is left out.
    When users are matched by pose (several people, no transform yet) the back views are what
    is missing most: a sensor behind the group sees everyone mirrored, so none would pass.
    There each candidate pair is tried with src's left and right labels swapped too; a
    swapped pair that fits clearly better names the same body points as dst's (left for right
    alike) and is fed at half weight (back views are the SDK's poorer estimates).
    """
    if not len(obs_s) or not len(obs_o):
        return
    pair, src, dst = _orient(state, s, obs_s, o, obs_o)
    st = state.settings
    known = state.pair_transform(pair)
    tracked = int(TrackingState.Tracked)
    results = {}

    def filtered(i: int, j: int, swap: bool = False):
        """The relative-skeleton filter of src user i against dst user j (swap: with src's
        left and right labels swapped), computed once."""
        if (i, j, swap) not in results:
            lab = MIRROR if swap else slice(None)
            usable = (src.states[i][lab] >= tracked) & (dst.states[j] >= tracked)
            results[(i, j, swap)] = relative_skeleton_filter(
                src.positions[i][lab],
                dst.positions[j],
                usable,
                bone_weights(src.errors_cm[i][lab], dst.errors_cm[j]),
                max_translation_m=st.max_translation_m,
                min_bones=st.min_bones,
                max_bone_residual_m=st.max_bone_residual_m,
            )
        return results[(i, j, swap)]

    def either_labelling(i: int, j: int) -> float:
        """The pose match's distance: the better of the two labellings."""
        return min(filtered(i, j).translation_m, filtered(i, j, True).translation_m)

    by_pose = False

    if known is not None:
        matches = match_position(src, dst, known, max_distance_m=st.match_distance_m)
        if not matches and pair.registered:
            # One user each, but not where the registration puts them: compare the poses
            # anyway, so that a sensor that was moved shows up (see _watch_stale).
            matches = match_single(src, dst)
    elif state.user_mode == "pose" or (
        state.user_mode == "auto" and (len(src) > 1 or len(dst) > 1)
    ):
        pair.stats.pose_matched += state.user_mode == "auto"
        by_pose = True
        matches = match_pose(
            src,
            dst,
            either_labelling,
            bone_tolerance_m=st.pose_bone_tolerance_m,
            max_translation_m=st.max_translation_m,
        )
    else:
        matches = match_single(src, dst)
        if not matches:
            pair.stats.ignored_multi_user += 1
        elif len(src) > 1 or len(dst) > 1:
            pair.stats.ghosts_skipped += 1  # a ghost beside the performer, left out
    for i, j in matches:
        pair.stats.compared += 1
        res, trust = filtered(i, j), 1.0
        lab: slice | np.ndarray = slice(None)  # src's labels as they are, or MIRROR
        # Mirrored: swapping src's left and right labels fits clearly better (the two disagree
        # on every lateral joint, and in a symmetric pose the filter alone can let that
        # through). One user each: the frame is left out; matched by pose: used swapped.
        if by_pose or res.passed:
            alt = filtered(i, j, True)
            if alt.passed and (not res.passed or _fits_better(alt, res)):
                pair.stats.mirrored += 1
                if not by_pose:
                    continue
                res, lab, trust = alt, MIRROR, 0.5
        if not res.passed:
            continue
        keep = res.joints
        e_s, e_d = src.errors_cm[i][lab][keep], dst.errors_cm[j][keep]
        w = trust / (np.maximum(e_s, 0.5) ** 2 + np.maximum(e_d, 0.5) ** 2)
        _feed(
            st,
            pair,
            src.positions[i][lab][keep],
            dst.positions[j][keep],
            w,
            np.flatnonzero(keep),
            obs_o.t_ns,
            known,
        )
        pair.stats.accepted += 1


def _fits_better(alt, res) -> bool:
    """One labelling fits clearly better than another: more than 2 more joints pass."""
    return int(alt.joints.sum()) > int(res.joints.sum()) + 2


def compare_markers(state: RegistrarState, s: str, obs_s: Observation, o: str, obs_o: Observation):
    """Feed one marker seen by both sensors at one instant to the pair's cloud."""
    if len(obs_s) != 1 or len(obs_o) != 1:
        return
    pair, src, dst = _orient(state, s, obs_s, o, obs_o)
    e = state.settings.marker_error_cm
    _feed(
        state.settings,
        pair,
        src.positions[0],
        dst.positions[0],
        np.array([1.0 / (2 * e * e)]),
        np.array([MARKER_JOINT]),
        obs_o.t_ns,
        state.pair_transform(pair),
    )
    pair.markers += 1


def _feed(
    settings: RegistrarSettings,
    pair: PairState,
    p,
    q,
    w,
    joints,
    t_ns: int,
    known: RigidTransform | None,
) -> None:
    if known is not None and pair.registered:
        _watch_stale(
            settings, pair, float(np.median(np.linalg.norm(known.apply(p) - q, axis=1))), t_ns
        )
    pair.cloud.add(p, q, w, joints, t_ns)


def _watch_stale(st: RegistrarSettings, pair: PairState, median_m: float, t_ns: int) -> None:
    """Flag a registered pair stale when its new samples disagree for a whole window; its
    cloud restarts (a new epoch: a solve begun before is not applied to it)."""
    pair.recent.append((t_ns, median_m))
    window = st.stale_window_s * 1e9
    while pair.recent and pair.recent[0][0] < t_ns - window:
        pair.recent.popleft()
    span = pair.recent[-1][0] - pair.recent[0][0]
    if span >= 0.8 * window and min(m for _, m in pair.recent) > st.stale_residual_m:
        pair.stale, pair.settled = True, False
        pair.cloud.clear()
        pair.recent.clear()
        pair.epoch += 1
